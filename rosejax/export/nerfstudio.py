"""nerfstudio's transforms.json for a run (also read by gsplat's and instant-ngp-style loaders)::

    OUT/transforms.json    OPENCV camera (no distortion), one frame per exported image:
                           file_path, transform_matrix (camera-to-world, OpenGL axes), mask_path
    OUT/sparse_pc.ply      the Gaussian centres and colours (``ply_file_path``: splatfacto's init)
    OUT/images/<stem>.png  the input frames (when the source sequence can be read)
    OUT/masks/<stem>.png   255 = static, 0 = moving (nerfstudio ignores 0)

nerfstudio's cameras are OpenGL-style (x right, y up, z backwards): transform_matrix is the
run's camera-to-world times diag(1, -1, -1, 1). Its rays go through pixel centres at
(i + 0.5, j + 0.5), so cx and cy gain 0.5 as for COLMAP.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rosejax.export.frames import PIXEL_CENTRE_SHIFT, ExportFrames

#: OpenCV camera axes (x right, y down, z forward) -> OpenGL (x right, y up, z back)
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])
PLY_FILE = "sparse_pc.ply"


def transforms_dict(ex: ExportFrames, with_masks: bool) -> dict:
    c = ex.run.calibration
    s = PIXEL_CENTRE_SHIFT
    frames = []
    for k, (r, c2w) in enumerate(zip(ex.rows, ex.c2w), start=1):
        f = {"file_path": f"images/{r.stem}.png", "transform_matrix": (c2w @ CV_TO_GL).tolist(), "colmap_im_id": k}
        if with_masks and ex.run.mask_path(r.stem) is not None:
            f["mask_path"] = f"masks/{r.stem}.png"
        frames.append(f)
    return {"camera_model": "OPENCV", "fl_x": c.fx, "fl_y": c.fy, "cx": c.cx + s, "cy": c.cy + s,
            "w": c.width, "h": c.height, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
            "ply_file_path": PLY_FILE, "frames": frames}


def write_points_ply(path: Path, points: np.ndarray, colors: np.ndarray) -> None:
    """Binary little-endian PLY: float x y z, uchar red green blue (what open3d reads)."""
    arr = np.zeros(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                       ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for i, k in enumerate("xyz"):
        arr[k] = points[:, i]
    for i, k in enumerate(("red", "green", "blue")):
        arr[k] = colors[:, i]
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(arr)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    path.write_bytes(header.encode("ascii") + arr.tobytes())


def write_nerfstudio(ex: ExportFrames, out: Path, seq=None) -> dict:
    from rosejax.export.frames import write_images, write_masks

    out.mkdir(parents=True, exist_ok=True)
    n_mask = write_masks(ex.run, ex.rows, out / "masks", lambda r: f"{r.stem}.png")
    (out / "transforms.json").write_text(json.dumps(transforms_dict(ex, n_mask > 0), indent=2) + "\n")
    write_points_ply(out / PLY_FILE, ex.points, ex.colors)
    n_img = write_images(seq, ex.rows, out / "images", lambda r: f"{r.stem}.png") if seq is not None else 0
    return {"images": len(ex.rows), "points": len(ex.points), "image_files": n_img, "masks": n_mask}
