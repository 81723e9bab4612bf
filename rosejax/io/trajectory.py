"""Poses, quaternions and TUM trajectory files (numpy only).

Conventions
-----------
- Poses are 4x4 float64 camera-to-world matrices ``c2w`` (a camera-frame point ``p_c`` maps to
  ``p_w = R @ p_c + t``); the camera frame is OpenCV's (x right, y down, z forward).
- Quaternions inside the code are ``(w, x, y, z)``; TUM files store ``(x, y, z, w)``. The two
  helpers :func:`quat_xyzw_to_wxyz` and :func:`quat_wxyz_to_xyzw` are the only places that
  reorder.

TUM trajectory format
---------------------
One pose per line, ``timestamp tx ty tz qx qy qz qw``, whitespace separated (commas are also
accepted on reading, as TUM's own ``associate.py`` does); blank lines and lines starting with
``#`` are comments. The timestamp is in seconds, the pose camera-to-world. On reading, every data
line must have exactly 8 finite numbers and a non-zero quaternion (it is normalised; a
quaternion's norm is not metric information). Lines keep the file's order (evo does not sort
either). :func:`write_tum_trajectory` writes ``# timestamp tx ty tz qx qy qz qw`` and one line per
pose to a temporary file in the same folder and then ``os.replace``-s it onto the target, so a
crash never leaves half a trajectory behind.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rosejax.errors import InputError

#: columns of a TUM trajectory line: timestamp tx ty tz qx qy qz qw
TUM_COLUMNS: int = 8
TUM_HEADER: str = "# timestamp tx ty tz qx qy qz qw"
#: a quaternion shorter than this cannot be normalised meaningfully
MIN_QUAT_NORM: float = 1e-6
#: largest |R^T R - I| entry accepted as a rotation when converting a pose to a quaternion;
#: float32 SLAM poses sit near 1e-6, a scaled or sheared block (e.g. raw Bonn GT) near 0.1
ROTATION_TOLERANCE: float = 1e-3
#: decimals written for timestamps and values (nanoseconds / nanometres: lossless for float64
#: epoch timestamps, whose resolution is ~2e-7 s)
TUM_DECIMALS: int = 9


# --- quaternions (w, x, y, z) ----------------------------------------------------------------


def quat_xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    """(..., 4) TUM order (x, y, z, w) -> (..., 4) code order (w, x, y, z)."""
    q = np.asarray(q, np.float64)
    return np.concatenate([q[..., 3:4], q[..., 0:3]], axis=-1)


def quat_wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """(..., 4) code order (w, x, y, z) -> (..., 4) TUM order (x, y, z, w)."""
    q = np.asarray(q, np.float64)
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """(..., 4) -> unit quaternions (same order). Raises ValueError on a zero quaternion."""
    q = np.asarray(q, np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < MIN_QUAT_NORM):
        raise ValueError("zero-length quaternion")
    return q / n


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z), normalised here -> (..., 3, 3) rotation matrices."""
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    r = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return r.reshape(r.shape[:-1] + (3, 3))


def rotmat_to_quat(r: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (w, x, y, z) with w >= 0.

    Shepperd's method: pick the largest of (trace, r00, r11, r22) as the pivot so that the
    division is always by a number >= 1/2 (numerically stable for every rotation).
    """
    r = np.asarray(r, np.float64)
    shape = r.shape[:-2]
    m = r.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    diag = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)  # (N, 3)
    pivot = np.argmax(np.concatenate([tr[:, None], diag], axis=1), axis=1)  # 0: w, 1..3: x..z
    q = np.empty((m.shape[0], 4))
    for k in range(4):
        sel = pivot == k
        if not np.any(sel):
            continue
        a = m[sel]
        if k == 0:
            s = 2.0 * np.sqrt(1.0 + tr[sel])  # s = 4 w
            q[sel] = np.stack([0.25 * s, (a[:, 2, 1] - a[:, 1, 2]) / s,
                               (a[:, 0, 2] - a[:, 2, 0]) / s, (a[:, 1, 0] - a[:, 0, 1]) / s], 1)
        elif k == 1:
            s = 2.0 * np.sqrt(1.0 + a[:, 0, 0] - a[:, 1, 1] - a[:, 2, 2])  # s = 4 x
            q[sel] = np.stack([(a[:, 2, 1] - a[:, 1, 2]) / s, 0.25 * s,
                               (a[:, 0, 1] + a[:, 1, 0]) / s, (a[:, 0, 2] + a[:, 2, 0]) / s], 1)
        elif k == 2:
            s = 2.0 * np.sqrt(1.0 + a[:, 1, 1] - a[:, 0, 0] - a[:, 2, 2])  # s = 4 y
            q[sel] = np.stack([(a[:, 0, 2] - a[:, 2, 0]) / s, (a[:, 0, 1] + a[:, 1, 0]) / s,
                               0.25 * s, (a[:, 1, 2] + a[:, 2, 1]) / s], 1)
        else:
            s = 2.0 * np.sqrt(1.0 + a[:, 2, 2] - a[:, 0, 0] - a[:, 1, 1])  # s = 4 z
            q[sel] = np.stack([(a[:, 1, 0] - a[:, 0, 1]) / s, (a[:, 0, 2] + a[:, 2, 0]) / s,
                               (a[:, 1, 2] + a[:, 2, 1]) / s, 0.25 * s], 1)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(q[:, :1] < 0, -q, q)  # canonical sign: w >= 0
    return q.reshape(shape + (4,))


# --- poses -----------------------------------------------------------------------------------


def pose_from_tq(t: np.ndarray, q_wxyz: np.ndarray) -> np.ndarray:
    """(..., 3) translations and (..., 4) quaternions (w, x, y, z) -> (..., 4, 4) poses."""
    t = np.asarray(t, np.float64)
    rot = quat_to_rotmat(q_wxyz)
    out = np.zeros(rot.shape[:-2] + (4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def tq_from_pose(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 4, 4) rigid poses -> (..., 3) translations, (..., 4) quaternions (w, x, y, z)."""
    pose = np.asarray(pose, np.float64)
    return pose[..., :3, 3].copy(), rotmat_to_quat(pose[..., :3, :3])


def invert_rigid(pose: np.ndarray) -> np.ndarray:
    """(..., 4, 4) rigid transforms -> their inverses (R^T, -R^T t), exact for rotations."""
    pose = np.asarray(pose, np.float64)
    rt = np.swapaxes(pose[..., :3, :3], -1, -2)
    out = np.zeros_like(pose)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, pose[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def rotation_error(rot: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (...) largest |R^T R - I| entry plus |det R - 1| (0 for a rotation)."""
    rot = np.asarray(rot, np.float64)
    eye = np.eye(3)
    ortho = np.abs(np.swapaxes(rot, -1, -2) @ rot - eye).max(axis=(-1, -2))
    return ortho + np.abs(np.linalg.det(rot) - 1.0)


def nearest_rotation(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 3, 3) matrices -> (nearest rotations (..., 3, 3), singular values (..., 3)).

    Polar decomposition through the SVD (m = U S V^T -> U V^T, with the sign of the last
    singular direction flipped when needed so that det = +1).
    """
    u, s, vt = np.linalg.svd(np.asarray(m, np.float64))
    d = np.sign(np.linalg.det(u @ vt))
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt, s


# --- trajectories ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Trajectory:
    """A timed camera path. timestamps: (N,) float64 seconds; c2w: (N, 4, 4) float64."""

    timestamps: np.ndarray
    c2w: np.ndarray

    def __post_init__(self):
        ts = np.asarray(self.timestamps, np.float64).reshape(-1)
        poses = np.asarray(self.c2w, np.float64).reshape(-1, 4, 4)
        if ts.shape[0] != poses.shape[0]:
            raise ValueError(f"{ts.shape[0]} timestamps but {poses.shape[0]} poses")
        object.__setattr__(self, "timestamps", ts)
        object.__setattr__(self, "c2w", poses)

    def __len__(self) -> int:
        return int(self.timestamps.shape[0])

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) camera centres in the world frame."""
        return self.c2w[:, :3, 3]

    @property
    def quats_wxyz(self) -> np.ndarray:
        """(N, 4) orientations (w, x, y, z)."""
        return rotmat_to_quat(self.c2w[:, :3, :3])

    def subset(self, index) -> "Trajectory":
        """The poses at ``index`` (an int array, a boolean mask or a slice)."""
        return Trajectory(self.timestamps[index], self.c2w[index])


def _data_lines(path: Path):
    """Yield (line_number, tokens) of the non-comment lines of a text list file."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: cannot read ({err.__class__.__name__})") from None
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        yield lineno, s.replace(",", " ").split()


def read_tum_trajectory(path: str | os.PathLike) -> Trajectory:
    """Read a TUM trajectory file (``timestamp tx ty tz qx qy qz qw``, camera-to-world).

    Raises InputError naming the file and line for a wrong column count, a non-number, a
    non-finite value or a zero quaternion, and for a file without poses.
    """
    path = Path(path)
    rows = []
    for lineno, tok in _data_lines(path):
        if len(tok) != TUM_COLUMNS:
            raise InputError(f"{path}:{lineno}: expected {TUM_COLUMNS} columns "
                             f"'timestamp tx ty tz qx qy qz qw', got {len(tok)}")
        try:
            vals = [float(v) for v in tok]
        except ValueError:
            raise InputError(f"{path}:{lineno}: expected 8 numbers "
                             f"'timestamp tx ty tz qx qy qz qw', got {' '.join(tok)!r}") from None
        if not all(np.isfinite(vals)):
            raise InputError(f"{path}:{lineno}: expected finite numbers, got NaN or inf")
        if np.linalg.norm(vals[4:8]) < MIN_QUAT_NORM:
            raise InputError(f"{path}:{lineno}: expected a non-zero quaternion qx qy qz qw")
        rows.append(vals)
    if not rows:
        raise InputError(f"{path}: expected TUM poses 'timestamp tx ty tz qx qy qz qw', "
                         f"found no data lines")
    mat = np.asarray(rows, np.float64)  # (N, 8)
    c2w = pose_from_tq(mat[:, 1:4], quat_xyzw_to_wxyz(mat[:, 4:8]))
    return Trajectory(mat[:, 0], c2w)


def format_tum_lines(traj: Trajectory) -> list[str]:
    """The data lines (no header) of ``traj`` in TUM format. Rotation blocks must be rigid."""
    err = rotation_error(traj.c2w[:, :3, :3]) if len(traj) else np.zeros(0)
    if np.any(~np.isfinite(traj.c2w)) or np.any(~np.isfinite(traj.timestamps)):
        raise InputError("trajectory to write has NaN or inf values")
    if np.any(err > ROTATION_TOLERANCE):
        i = int(np.argmax(err))
        raise InputError(f"pose {i} (t={traj.timestamps[i]:.6f}) has a rotation block that is "
                         f"not a rotation (error {err[i]:.2e} > {ROTATION_TOLERANCE})")
    t, q = tq_from_pose(traj.c2w)
    q = quat_wxyz_to_xyzw(q)
    f = f"%.{TUM_DECIMALS}f"
    return [" ".join(f % v for v in (ts, *ti, *qi)) for ts, ti, qi in zip(traj.timestamps, t, q)]


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder + os.replace."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent or ".")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_tum_trajectory(path: str | os.PathLike, traj: Trajectory) -> None:
    """Write ``traj`` (camera-to-world) as a TUM trajectory file, atomically."""
    path = Path(path)
    if not path.parent.exists():
        raise InputError(f"{path}: folder {path.parent} does not exist")
    lines = format_tum_lines(traj)
    atomic_write_text(path, "\n".join([TUM_HEADER, *lines]) + "\n")
