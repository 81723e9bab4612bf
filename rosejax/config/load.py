"""YAML configuration: package defaults, ``inherit_from`` chains, ``--set key=value`` overrides.

Every key a user writes must exist in the defaults (``rosejax/config/default.yaml``, written from
``rosejax/config/schema.py`` by ``python -m rosejax.config``) and keep
its type, so that a typo or a wrong value is an error naming the file and key instead of a
silently ignored setting. The resolved configuration is what a run saves as ``config.yaml``.
"""

from __future__ import annotations

import copy
import os
import tempfile
from importlib import resources
from pathlib import Path

import yaml

from rosejax.errors import InputError

DEFAULTS = "default.yaml"


def _read_yaml(path: Path) -> dict:
    try:
        text = path.read_text()
    except OSError as err:
        raise InputError(f"{path}: cannot read config ({err.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f":{mark.line + 1}" if mark is not None else ""
        raise InputError(f"{path}{where}: not valid YAML ({getattr(err, 'problem', err)})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a mapping of sections at the top level")
    return data


def defaults() -> dict:
    return yaml.safe_load(resources.files("rosejax.config").joinpath(DEFAULTS).read_text())


def _load_chain(path: Path, seen: tuple[Path, ...] = ()) -> list[tuple[Path, dict]]:
    path = path.resolve()
    if path in seen:
        raise InputError(f"{path}: inherit_from cycle ({' -> '.join(p.name for p in seen + (path,))})")
    data = _read_yaml(path)
    parent = data.pop("inherit_from", None)
    chain = []
    if parent is not None:
        if not isinstance(parent, str):
            raise InputError(f"{path}: inherit_from must be a file path, got {parent!r}")
        chain = _load_chain((path.parent / parent), seen + (path,))
    return chain + [(path, data)]


def _typed(value, default, where: str):
    if default is None or value is None:
        return value
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise InputError(f"{where} = {value!r}: expected true or false")
        return value
    if isinstance(default, (int, float)) and not isinstance(default, bool):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"{where} = {value!r}: expected a number")
        if isinstance(default, int) and not isinstance(value, int):
            raise InputError(f"{where} = {value!r}: expected an integer")
        return float(value) if isinstance(default, float) else value
    if isinstance(default, list):
        if not isinstance(value, list):
            raise InputError(f"{where} = {value!r}: expected a list like {default!r}")
        return value
    if isinstance(default, str) and not isinstance(value, str):
        raise InputError(f"{where} = {value!r}: expected text")
    return value


def _merge(base: dict, update: dict, where: str) -> None:
    for key, value in update.items():
        if key not in base:
            raise InputError(f"{where}: unknown key '{key}' (known: {', '.join(sorted(base))})")
        if isinstance(base[key], dict):
            if not isinstance(value, dict):
                raise InputError(f"{where}: '{key}' must be a section (mapping), got {value!r}")
            _merge(base[key], value, f"{where}.{key}" if ":" in where else f"{where}: {key}")
        else:
            base[key] = _typed(value, base[key], f"{where} {key}" if ":" not in where else f"{where}.{key}")


def parse_override(text: str) -> tuple[list[str], object]:
    if "=" not in text:
        raise InputError(f"--set '{text}': expected key=value, e.g. tracking.tau_sil=0.8")
    key, raw = text.split("=", 1)
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError:
        raise InputError(f"--set '{text}': value '{raw}' is not valid YAML") from None
    return key.strip().split("."), value


def load_config(path: str | os.PathLike | None = None, overrides: list[str] = ()) -> dict:
    """Defaults <- inherit_from chain of ``path`` <- ``--set`` overrides (in order)."""
    cfg = defaults()
    if path is not None:
        for file, data in _load_chain(Path(path)):
            _merge(cfg, data, str(file))
    for text in overrides:
        keys, value = parse_override(text)
        node = cfg
        for k in keys[:-1]:
            if not isinstance(node.get(k), dict):
                raise InputError(f"--set {text}: unknown section '{k}'")
            node = node[k]
        nested = value
        for k in reversed(keys[1:]):
            nested = {k: nested}
        _merge(cfg, {keys[0]: nested}, "--set")
    return cfg


def save_config(cfg: dict, path: str | os.PathLike) -> None:
    """Write the resolved config atomically."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".yaml.tmp")
    with os.fdopen(fd, "w") as f:
        yaml.safe_dump(copy.deepcopy(cfg), f, sort_keys=False)
    os.replace(tmp, path)
