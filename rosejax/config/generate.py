"""``default.yaml`` written from the schema (:mod:`rosejax.config.schema`), comments included:
``python -m rosejax.config`` rewrites the file, ``python -m rosejax.config --check`` only
compares (exit status 1 when the file differs from the schema)."""

from __future__ import annotations

import dataclasses
from importlib import resources
from pathlib import Path

import yaml

from rosejax.config.load import DEFAULTS
from rosejax.config.schema import HEADER, MASKS_DOC, Settings, doc_of

#: comments start at this column (or two spaces after a longer ``key: value``) ...
COMMENT_COLUMN: int = 26
#: ... and wrap onto lines of at most this many characters
LINE_WIDTH: int = 118


def _scalar(value) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        text = repr(value)
        if "e" in text:  # YAML 1.1 floats need a '.' in the mantissa and a signed exponent
            mantissa, exp = text.split("e")
            text = f"{mantissa if '.' in mantissa else mantissa + '.0'}e{int(exp):+d}"
        return text
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_scalar(v) for v in value) + "]"
    if isinstance(value, str):
        plain = value and yaml.safe_load(value) == value and not any(c in value for c in "#:{}[],&*!|>'\"%@`")
        return value if plain else yaml.safe_dump(value, default_style='"').strip()
    raise TypeError(f"no YAML for {value!r}")


def _wrap(words: list[str], width: int) -> tuple[str, list[str]]:
    line = ""
    while words and (not line or len(line) + 1 + len(words[0]) <= width):
        line = f"{line} {words.pop(0)}" if line else words.pop(0)
    return line, words


def _commented(left: str, doc: str) -> list[str]:
    """``left`` with ``doc`` as its comment, wrapped onto continuation lines at COMMENT_COLUMN."""
    if not doc:
        return [left]
    start = COMMENT_COLUMN if len(left) < COMMENT_COLUMN else len(left) + 2
    first, rest = _wrap(doc.split(), max(20, LINE_WIDTH - start - 2))
    lines = [f"{left.ljust(start)}# {first}"]
    while rest:
        line, rest = _wrap(rest, LINE_WIDTH - COMMENT_COLUMN - 2)
        lines.append(f"{' ' * COMMENT_COLUMN}# {line}")
    return lines


def _section_lines(section, indent: int) -> list[str]:
    names = [f.name for f in dataclasses.fields(section)]
    docs = {f.name: doc_of(f) for f in dataclasses.fields(section)}
    if type(section).__name__ == "MaskConfig":  # its comments are the schema's, in the YAML's order
        if set(MASKS_DOC) != set(names):
            raise ValueError(f"schema.MASKS_DOC and MaskConfig differ in {sorted(set(MASKS_DOC) ^ set(names))}")
        names, docs = list(MASKS_DOC), MASKS_DOC
    lines = []
    for name in names:
        value = getattr(section, name)
        if dataclasses.is_dataclass(value):
            lines += _commented(f"{' ' * indent}{name}:", docs[name].strip())
            lines += _section_lines(value, indent + 2)
        else:
            lines += _commented(f"{' ' * indent}{name}: {_scalar(value)}", docs[name])
    return lines


def render_defaults(settings: Settings | None = None) -> str:
    """The text of default.yaml for ``settings`` (the schema's defaults)."""
    lines = [f"# {line}" if line else "#" for line in HEADER.splitlines()]
    lines += _section_lines(settings if settings is not None else Settings(), 0)
    return "\n".join(lines) + "\n"


def defaults_path() -> Path:
    return Path(str(resources.files("rosejax.config").joinpath(DEFAULTS)))


def write_defaults(path: str | Path | None = None) -> Path:
    path = Path(path) if path is not None else defaults_path()
    path.write_text(render_defaults())
    return path
