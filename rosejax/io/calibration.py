"""Camera calibration: the calibration-file formats, and intrinsics at a working resolution.

Calibration file (``calibration.txt``)
--------------------------------------
Plain text, ``key value`` pairs separated by whitespace; several pairs may share a line
(``k1 0 k2 0 p1 0 p2 0``); everything after a ``#`` is a comment. Keys:

=================  ========  =====================================================================
key                required  meaning
=================  ========  =====================================================================
``width``          yes       image width in pixels (positive integer) the values below refer to
``height``         yes       image height in pixels (positive integer)
``fx`` ``fy``      yes       focal lengths in pixels (> 0)
``cx`` ``cy``      yes       principal point in pixels, pixel centres at integer coordinates
``k1 k2 p1 p2 k3`` no        OpenCV radial-tangential distortion (default 0: none)
``depth_png_scale`` no       depth PNG value per metre (TUM: 5000); only the readers use it
=================  ========  =====================================================================

An unknown key, a repeated key, a key without a value or a value that is not a number is an
error naming the file and line, so that a typo never silently drops a parameter. Example
(``shared/data/tum_fr3_teddy/calibration.txt``)::

    # TUM RGB-D freiburg3
    width 640
    height 480
    fx 535.4
    fy 539.2
    cx 320.1
    cy 247.6
    k1 0 k2 0 p1 0 p2 0 k3 0
    depth_png_scale 5000   # depth[m] = png_value / 5000 ; 0 = invalid

JSON form (``*.json``, e.g. the SLAM's ``intrinsics.json``): one object with the numbers
``fx fy cx cy width height`` and optionally ``k1 k2 p1 p2 k3`` or a 5-list ``distortion``.

Resolution changes keep pixel centres at integer coordinates: resizing by ``s`` maps a pixel
centre ``u`` to ``(u + 0.5) s - 0.5``, so ``fx' = fx s`` and ``cx' = (cx + 0.5) s - 0.5``
(the same rule as :meth:`rosejax.core.types.Camera.scaled`). Distortion coefficients act on
normalised coordinates and do not change with the resolution.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from rosejax.errors import InputError

#: OpenCV's 5-parameter distortion order
DISTORTION_KEYS: tuple[str, ...] = ("k1", "k2", "p1", "p2", "k3")
INTRINSIC_KEYS: tuple[str, ...] = ("fx", "fy", "cx", "cy")
SIZE_KEYS: tuple[str, ...] = ("width", "height")
DEPTH_SCALE_KEY: str = "depth_png_scale"
KNOWN_KEYS: frozenset[str] = frozenset((*INTRINSIC_KEYS, *SIZE_KEYS, *DISTORTION_KEYS,
                                        DEPTH_SCALE_KEY))
NO_DISTORTION: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Calibration:
    """Pinhole intrinsics of images of ``width`` x ``height`` pixels, plus OpenCV distortion
    ``dist = (k1, k2, p1, p2, k3)`` (all zero: none). Pixel centres at integer coordinates."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    dist: tuple[float, ...] = field(default=NO_DISTORTION)

    def __post_init__(self):
        for k in INTRINSIC_KEYS:
            object.__setattr__(self, k, float(getattr(self, k)))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        d = tuple(float(v) for v in self.dist)
        if len(d) != len(DISTORTION_KEYS):
            raise ValueError(f"dist must have {len(DISTORTION_KEYS)} values (k1 k2 p1 p2 k3)")
        object.__setattr__(self, "dist", d)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return self.width, self.height

    @property
    def has_distortion(self) -> bool:
        return any(v != 0.0 for v in self.dist)

    def without_distortion(self) -> "Calibration":
        """The same intrinsics with zero distortion (what undistorted images have)."""
        return replace(self, dist=NO_DISTORTION)

    def scaled(self, width: int, height: int) -> "Calibration":
        """The same camera at ``width`` x ``height`` (pixel centres stay at integer coords)."""
        sx, sy = width / self.width, height / self.height
        return replace(self, fx=self.fx * sx, fy=self.fy * sy, cx=(self.cx + 0.5) * sx - 0.5,
                       cy=(self.cy + 0.5) * sy - 0.5, width=int(width), height=int(height))

    def to_camera(self):
        """A :class:`rosejax.core.types.Camera` (distortion dropped: undistort the images first)."""
        from rosejax.core.types import Camera  # jax import only when a Camera is wanted

        return Camera(self.fx, self.fy, self.cx, self.cy, self.width, self.height)

    def to_dict(self) -> dict:
        """JSON-ready dict in the form :func:`read_calibration` accepts."""
        d = {k: getattr(self, k) for k in (*INTRINSIC_KEYS, *SIZE_KEYS)}
        d.update(dict(zip(DISTORTION_KEYS, self.dist)))
        return d


def _positive_int(path: Path, where: str, key: str, value: float) -> int:
    if value != math.floor(value) or value <= 0:
        raise InputError(f"{path}{where}: expected '{key}' to be a positive integer, got {value:g}")
    return int(value)


def _build(path: Path, values: dict[str, float], where: dict[str, str]) -> Calibration:
    missing = [k for k in (*SIZE_KEYS, *INTRINSIC_KEYS) if k not in values]
    if missing:
        raise InputError(f"{path}: expected keys {' '.join(missing)} (required: width height "
                         f"fx fy cx cy)")
    for k in ("fx", "fy"):
        if not values[k] > 0:
            raise InputError(f"{path}{where[k]}: expected '{k}' > 0, got {values[k]:g}")
    w = _positive_int(path, where["width"], "width", values["width"])
    h = _positive_int(path, where["height"], "height", values["height"])
    return Calibration(values["fx"], values["fy"], values["cx"], values["cy"], w, h,
                       tuple(values.get(k, 0.0) for k in DISTORTION_KEYS))


def _parse_text(path: Path, text: str) -> tuple[dict[str, float], dict[str, str]]:
    values: dict[str, float] = {}
    where: dict[str, str] = {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        tok = line.split("#", 1)[0].split()
        if len(tok) % 2:
            raise InputError(f"{path}:{lineno}: expected 'key value' pairs, got an odd number "
                             f"of fields {' '.join(tok)!r}")
        for key, raw in zip(tok[0::2], tok[1::2]):
            if key not in KNOWN_KEYS:
                raise InputError(f"{path}:{lineno}: unknown key {key!r} (expected one of "
                                 f"{' '.join(sorted(KNOWN_KEYS))})")
            if key in values:
                raise InputError(f"{path}:{lineno}: key {key!r} given twice")
            try:
                v = float(raw)
            except ValueError:
                raise InputError(f"{path}:{lineno}: expected a number for {key!r}, got {raw!r}") from None
            if not math.isfinite(v):
                raise InputError(f"{path}:{lineno}: expected a finite number for {key!r}, got {raw}")
            values[key], where[key] = v, f":{lineno}"
    return values, where


def _parse_json(path: Path, text: str) -> tuple[dict[str, float], dict[str, str]]:
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as err:
        raise InputError(f"{path}:{err.lineno}: expected a JSON object {{fx, fy, cx, cy, width, "
                         f"height}} ({err.msg})") from None
    if not isinstance(obj, dict):
        raise InputError(f"{path}: expected a JSON object {{fx, fy, cx, cy, width, height}}")
    obj = dict(obj)
    if "distortion" in obj:
        dist = obj.pop("distortion")
        if not (isinstance(dist, list) and len(dist) == len(DISTORTION_KEYS)):
            raise InputError(f"{path}: expected 'distortion' to be a list of 5 numbers "
                             f"[k1, k2, p1, p2, k3]")
        obj.update(dict(zip(DISTORTION_KEYS, dist)))
    values: dict[str, float] = {}
    for key in KNOWN_KEYS:
        if key not in obj or obj[key] is None:
            continue
        v = obj[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InputError(f"{path}: expected a finite number for {key!r}, got {v!r}")
        values[key] = float(v)
    return values, {k: "" for k in values}


def read_calibration_with_depth_scale(path: str | os.PathLike) -> tuple[Calibration, float | None]:
    """Read a calibration file (text or JSON, see the module docs) -> (calibration,
    depth_png_scale or None when the file does not give one)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: calibration file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: cannot read calibration ({err.__class__.__name__})") from None
    is_json = path.suffix.lower() == ".json" or text.lstrip().startswith("{")
    values, where = (_parse_json if is_json else _parse_text)(path, text)
    scale = values.get(DEPTH_SCALE_KEY)
    if scale is not None and not scale > 0:
        raise InputError(f"{path}{where[DEPTH_SCALE_KEY]}: expected depth_png_scale > 0")
    return _build(path, values, where), scale


def read_calibration(path: str | os.PathLike) -> Calibration:
    """Read a calibration file: ``key value`` text (calibration.txt) or JSON (intrinsics.json)."""
    return read_calibration_with_depth_scale(path)[0]


def write_calibration_json(path: str | os.PathLike, calib: Calibration) -> None:
    """Write ``calib`` as JSON (the form :func:`read_calibration` reads back), atomically."""
    from rosejax.io.trajectory import atomic_write_text

    atomic_write_text(path, json.dumps(calib.to_dict(), indent=1) + "\n")
