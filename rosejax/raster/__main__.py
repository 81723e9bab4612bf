"""Render a run's final map at the estimated pose of its frames.

    python -m rosejax.raster RUN_DIR --out DIR [--frames all|keyframes] [--size WxH]

Reads RUN_DIR/gaussians.ply, intrinsics.json, trajectory.txt and frames.txt (keyframes.txt for
``--frames keyframes``), as written by ``python -m rosejax.run``. Writes DIR/<stem>.png (colour,
named after the input frames) and DIR/depth/<stem>.png (16-bit, depth x 5000, 0 where the map
is transparent: alpha <= 0.5), at the input resolution unless --size is given. DIR is written
under a temporary name and renamed at the end.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from rosejax.errors import InputError, cli_main
from rosejax.io.atomic import atomic_directory
from rosejax.io.frames import FRAMES_FILE, KEYFRAMES_FILE, read_frame_rows, read_run_frames

DEPTH_PNG_SCALE = 5000.0
#: rendered depth is written where the rendered alpha exceeds this
MIN_ALPHA = 0.5


def _parse_size(text: str | None):
    if text is None:
        return None
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--size '{text}': expected WxH, e.g. 640x480") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise InputError(f"--size {text}: expected sides between 16 and 8192 pixels")
    return w, h


def render_run(run_dir: Path, out: Path, frames: str = "all", size=None, log=print) -> int:
    import jax.numpy as jnp

    from rosejax.io import read_calibration, read_tum_trajectory
    from rosejax.io.ply import read_gaussians_ply
    from rosejax.backend.views import pool_render
    from rosejax.raster import capacity_for, required_capacity
    from rosejax.core.state import GaussianPool

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError(f"{run_dir}: not a folder (expected the output folder of python -m rosejax.run)")
    for name in ("gaussians.ply", "intrinsics.json", "trajectory.txt"):
        if not (run_dir / name).is_file():
            raise InputError(f"{run_dir / name}: missing (expected the output folder of python -m rosejax.run)")
    g = read_gaussians_ply(run_dir / "gaussians.ply")
    calib = read_calibration(run_dir / "intrinsics.json")
    if size is not None:
        calib = calib.scaled(*size)
    camera = calib.to_camera()
    traj = read_tum_trajectory(run_dir / "trajectory.txt")
    all_rows = read_run_frames(run_dir, len(traj))
    rows_file = run_dir / (FRAMES_FILE if frames == "all" else KEYFRAMES_FILE)
    rows = all_rows if frames == "all" else read_frame_rows(rows_file)
    w2c = np.linalg.inv(traj.c2w)
    pool = GaussianPool(g, jnp.ones(g.count, bool), jnp.zeros(g.count, jnp.int32))
    out = Path(out)
    with atomic_directory(out) as tmp:
        (tmp / "depth").mkdir()
        cap = None
        for row in rows:
            idx, stem = row.index, row.stem
            if not 0 <= idx < len(traj):
                raise InputError(f"{rows_file}: frame index {idx} is outside the trajectory's {len(traj)} poses")
            T = jnp.asarray(w2c[idx], jnp.float32)
            gv = pool.renderable(T, camera)
            need = int(required_capacity(gv, T, camera))
            if cap is None or need > cap:
                cap = capacity_for(need)
            o = pool_render(pool, T, camera, cap)
            color = np.clip(np.asarray(o.color), 0.0, 1.0)
            alpha = np.asarray(o.alpha)
            depth = np.where(alpha > MIN_ALPHA, np.asarray(o.depth) / np.maximum(alpha, 1e-6), 0.0)
            cv2.imwrite(str(tmp / f"{stem}.png"),
                        cv2.cvtColor((color * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(tmp / "depth" / f"{stem}.png"),
                        np.clip(depth * DEPTH_PNG_SCALE + 0.5, 0, 65535).astype(np.uint16))
    log(f"rendered {len(rows)} frames at {camera.width}x{camera.height} to {out}/ (depth x{DEPTH_PNG_SCALE:g} in {out / 'depth'}/)")
    return len(rows)


@cli_main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rosejax.raster", description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", help="output folder of python -m rosejax.run")
    ap.add_argument("--out", required=True, help="folder for the renders")
    ap.add_argument("--frames", choices=("all", "keyframes"), default="all")
    ap.add_argument("--size", help="render size WxH (default: the input resolution)")
    args = ap.parse_args(argv)
    render_run(Path(args.run_dir), Path(args.out), args.frames, _parse_size(args.size))
    return 0


if __name__ == "__main__":
    sys.exit(main())
