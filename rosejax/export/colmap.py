"""A COLMAP text model (cameras.txt, images.txt, points3D.txt) of a run, in the layout 3DGS
trainers read (graphdeco's gaussian-splatting, gsplat's simple_trainer, nerfstudio's
colmap data parser)::

    OUT/sparse/0/cameras.txt   one PINHOLE camera: fx fy cx cy at the input resolution
    OUT/sparse/0/images.txt    one image per exported frame, world-to-camera (qw qx qy qz tx ty tz)
    OUT/sparse/0/points3D.txt  the Gaussian centres and colours
    OUT/images/<stem>.png      the input frames (when the source sequence can be read)
    OUT/masks/<stem>.png.png   COLMAP's mask naming (NAME.png): 0 = moving, ignore

COLMAP's image coordinates put the centre of pixel (0, 0) at (0.5, 0.5), rosejax's at (0, 0):
cx and cy gain 0.5. Each point's track is its observation in the keyframe that spawned it
(projected there, so ERROR is 0); points whose keyframe is not exported, or a run without
preview/anchor.npy, get empty tracks, which COLMAP and the trainers accept.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rosejax.export.frames import PIXEL_CENTRE_SHIFT, ExportFrames
from rosejax.io.trajectory import invert_rigid, rotmat_to_quat

CAMERA_ID = 1


def cameras_text(fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> str:
    """cameras.txt for one PINHOLE camera; (cx, cy) in rosejax's pixel-centre convention."""
    s = PIXEL_CENTRE_SHIFT
    return ("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
            f"# Number of cameras: 1\n{CAMERA_ID} PINHOLE {width} {height} {fx:.9g} {fy:.9g} {cx + s:.9g} {cy + s:.9g}\n")


def project(points: np.ndarray, w2c: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) world points -> ((P, 2) COLMAP pixel coordinates, (P,) depth)."""
    pc = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = pc[:, 2]
    uv = (pc[:, :2] / np.where(np.abs(z) > 1e-12, z, 1e-12)[:, None]) * K[[0, 1], [0, 1]] + K[:2, 2]
    return uv + PIXEL_CENTRE_SHIFT, z


def anchor_tracks(ex: ExportFrames, image_ids: dict[int, int]) -> tuple[dict[int, list], dict[int, tuple[int, int]]]:
    """Each point observed in its spawning keyframe, when that frame is exported and sees it.
    -> ({image_id: [(x, y, point3d_id), ...]}, {point3d_id: (image_id, point2d_idx)})."""
    obs: dict[int, list] = {i: [] for i in image_ids.values()}
    track: dict[int, tuple[int, int]] = {}
    if ex.anchor is None:
        return obs, track
    cal = ex.run.calibration
    w2c_of = {r.index: invert_rigid(c) for r, c in zip(ex.rows, ex.c2w)}
    for frame in np.unique(ex.anchor):
        if int(frame) not in image_ids:
            continue
        sel = np.flatnonzero(ex.anchor == frame)
        uv, z = project(ex.points[sel], w2c_of[int(frame)], cal.K)
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cal.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cal.height)
        img = image_ids[int(frame)]
        for p, (x, y) in zip(sel[inside], uv[inside]):
            track[int(p) + 1] = (img, len(obs[img]))
            obs[img].append((float(x), float(y), int(p) + 1))
    return obs, track


def images_text(ex: ExportFrames, names: list[str], obs: dict[int, list]) -> str:
    """images.txt: per image ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` (world-to-camera),
    then its 2D observations ``X Y POINT3D_ID ...``."""
    w2c = invert_rigid(ex.c2w)
    q = rotmat_to_quat(w2c[:, :3, :3])  # (F, 4) w, x, y, z
    n_obs = sum(len(v) for v in obs.values())
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "#   POINTS2D[] as (X, Y, POINT3D_ID)",
             f"# Number of images: {len(names)}, mean observations per image: {n_obs / max(len(names), 1):g}"]
    for k, (name, qk, tk) in enumerate(zip(names, q, w2c[:, :3, 3]), start=1):
        lines.append(" ".join([str(k), *(f"{v:.12g}" for v in (*qk, *tk)), str(CAMERA_ID), name]))
        lines.append(" ".join(f"{x:.6f} {y:.6f} {pid}" for x, y, pid in obs.get(k, [])))
    return "\n".join(lines) + "\n"


def points_text(points: np.ndarray, colors: np.ndarray, track: dict[int, tuple[int, int]]) -> str:
    """points3D.txt: ``POINT3D_ID X Y Z R G B ERROR TRACK[]`` with ids from 1."""
    lines = ["# 3D point list with one line of data per point:",
             "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
             f"# Number of points: {len(points)}"]
    for pid, (p, c) in enumerate(zip(points, colors), start=1):
        tr = track.get(pid)
        lines.append(f"{pid} {p[0]:.9g} {p[1]:.9g} {p[2]:.9g} {c[0]} {c[1]} {c[2]} 0"
                     + (f" {tr[0]} {tr[1]}" if tr else ""))
    return "\n".join(lines) + "\n"


def write_colmap(ex: ExportFrames, out: Path, seq=None) -> dict:
    """Write the model (and images, masks) into ``out``; -> counts for the CLI's summary."""
    from rosejax.export.frames import write_images, write_masks

    sparse = out / "sparse" / "0"
    sparse.mkdir(parents=True, exist_ok=True)
    names = [f"{r.stem}.png" for r in ex.rows]
    image_ids = {r.index: k for k, r in enumerate(ex.rows, start=1)}
    obs, track = anchor_tracks(ex, image_ids)
    c = ex.run.calibration
    (sparse / "cameras.txt").write_text(cameras_text(c.fx, c.fy, c.cx, c.cy, c.width, c.height))
    (sparse / "images.txt").write_text(images_text(ex, names, obs))
    (sparse / "points3D.txt").write_text(points_text(ex.points, ex.colors, track))
    n_img = write_images(seq, ex.rows, out / "images", lambda r: f"{r.stem}.png") if seq is not None else 0
    n_mask = write_masks(ex.run, ex.rows, out / "masks", lambda r: f"{r.stem}.png.png")
    return {"images": len(names), "points": len(ex.points), "observations": len(track),
            "image_files": n_img, "masks": n_mask}
