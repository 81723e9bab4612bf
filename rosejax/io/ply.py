"""Gaussians <-> 3DGS-standard PLY (binary little-endian), as the original Gaussian Splatting
code and common viewers read them.

Vertex properties, all float32, in this order:
``x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 opacity scale_0 scale_1 scale_2 rot_0 rot_1 rot_2 rot_3``
followed by ``sem_0 ... sem_{d-1}`` for the semantic features. ``f_dc = (color - 0.5) / SH_C0``
(degree-0 spherical harmonics), ``opacity`` is the logit, ``scale_*`` are log scales and
``rot_*`` the quaternion (w, x, y, z); normals are written as zeros. Means, log scales,
quaternions, opacity logits and features round-trip bit for bit; colours pass through the SH
constant in float64 and come back within 4e-8 (half a float32 step of f_dc times SH_C0), and a
file read and written again is byte-identical. Files with extra properties (e.g.
f_rest_* of higher SH degrees) are read; those properties are ignored. A file without sem_*
gives features of width 1, all zero.
"""

from __future__ import annotations

import os
import tempfile

import jax.numpy as jnp
import numpy as np

from rosejax.core.constants import SH_C0
from rosejax.errors import InputError
from rosejax.core.types import Gaussians

_BASE = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
         "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
_PLY_TYPES = {"float": "f4", "float32": "f4", "double": "f8", "float64": "f8", "uchar": "u1", "uint8": "u1",
              "char": "i1", "int8": "i1", "ushort": "u2", "uint16": "u2", "short": "i2", "int16": "i2",
              "uint": "u4", "uint32": "u4", "int": "i4", "int32": "i4"}


def gaussians_to_array(g: Gaussians) -> np.ndarray:
    """The structured vertex array (N,) of a PLY file."""
    n, d = g.means.shape[0], g.features.shape[1]
    names = _BASE + [f"sem_{i}" for i in range(d)]
    arr = np.zeros(n, dtype=[(k, "<f4") for k in names])
    cols = {
        "x": g.means[:, 0], "y": g.means[:, 1], "z": g.means[:, 2],
        "opacity": g.opacity_logits,
        **{f"scale_{i}": g.log_scales[:, i] for i in range(3)},
        **{f"rot_{i}": g.quats[:, i] for i in range(4)},
        **{f"sem_{i}": g.features[:, i] for i in range(d)},
    }
    for k, v in cols.items():
        arr[k] = np.asarray(v, np.float32)
    f_dc = (np.asarray(g.colors, np.float64) - 0.5) / SH_C0
    for i in range(3):
        arr[f"f_dc_{i}"] = f_dc[:, i].astype(np.float32)
    return arr


def write_gaussians_ply(path: str | os.PathLike, g: Gaussians) -> None:
    """Write atomically (temporary file in the same folder, then rename)."""
    arr = gaussians_to_array(g)
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {arr.shape[0]}"]
    header += [f"property float {k}" for k in arr.dtype.names] + ["end_header"]
    path = os.fspath(path)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(path)), suffix=".ply.tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(("\n".join(header) + "\n").encode("ascii"))
            f.write(arr.tobytes())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _parse_header(f, path: str):
    if f.readline().strip() != b"ply":
        raise InputError(f"{path}: not a PLY file (expected 'ply' on the first line)")
    fmt, n, props, element = None, None, [], None
    while True:
        line = f.readline()
        if not line:
            raise InputError(f"{path}: PLY header has no end_header")
        tok = line.decode("ascii", "replace").split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "end_header":
            break
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            element = tok[1]
            if element == "vertex":
                n = int(tok[2])
            elif n is None:
                raise InputError(f"{path}: expected the vertex element first, found '{element}'")
        elif tok[0] == "property" and element == "vertex":
            if tok[1] == "list" or tok[1] not in _PLY_TYPES:
                raise InputError(f"{path}: unsupported vertex property type '{' '.join(tok[1:-1])}'")
            props.append((tok[-1], _PLY_TYPES[tok[1]]))
    if fmt not in ("binary_little_endian", "binary_big_endian"):
        raise InputError(f"{path}: PLY format '{fmt}' not supported (expected binary_little_endian)")
    if n is None:
        raise InputError(f"{path}: PLY has no vertex element")
    endian = "<" if fmt == "binary_little_endian" else ">"
    return n, np.dtype([(k, endian + t) for k, t in props])


def read_gaussians_ply(path: str | os.PathLike) -> Gaussians:
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            n, dtype = _parse_header(f, path)
            data = f.read(n * dtype.itemsize)
    except OSError as err:
        raise InputError(f"{path}: cannot read ({err.strerror})") from None
    if len(data) < n * dtype.itemsize:
        raise InputError(f"{path}: truncated, expected {n} vertices of {dtype.itemsize} bytes")
    arr = np.frombuffer(data, dtype=dtype, count=n)
    missing = [k for k in _BASE if k not in dtype.names and k not in ("nx", "ny", "nz")]
    if missing:
        raise InputError(f"{path}: missing Gaussian properties {', '.join(missing)}")
    col = lambda k: np.asarray(arr[k], np.float32)  # noqa: E731
    sem = sorted((k for k in dtype.names if k.startswith("sem_")), key=lambda k: int(k[4:]))
    feats = np.stack([col(k) for k in sem], 1) if sem else np.zeros((n, 1), np.float32)
    f_dc = np.stack([arr[f"f_dc_{i}"].astype(np.float64) for i in range(3)], 1)
    return Gaussians(
        means=jnp.asarray(np.stack([col("x"), col("y"), col("z")], 1)),
        log_scales=jnp.asarray(np.stack([col(f"scale_{i}") for i in range(3)], 1)),
        quats=jnp.asarray(np.stack([col(f"rot_{i}") for i in range(4)], 1)),
        opacity_logits=jnp.asarray(col("opacity")),
        colors=jnp.asarray((f_dc * SH_C0 + 0.5).astype(np.float32)),
        features=jnp.asarray(feats.reshape(n, -1)),
    )
