"""Motion masks alone, fed an ideal static map: fast iteration on rosejax.frontend.masks without SLAM.

    python benchmarks/bench_masks.py DYN_SEQ STATIC_SEQ RUN_DIR RENDER_DIR [--frames N]
                                     [--keyframe-every K] [--render] [key=value ...]

The masker runs over DYN_SEQ (with GT masks) using, for each frame, the pose and the rendered
depth of the same-timestamp frame of STATIC_SEQ from a finished run on it: RUN_DIR is
``python -m rosejax.run STATIC_SEQ --out RUN_DIR``, RENDER_DIR is
``python -m rosejax.raster RUN_DIR --out RENDER_DIR --frames all``. Example (teddy_walker_dev
against a clean teddy run): the map contains no walker, the poses are self-consistent. Every
K-th frame becomes a long-term keyframe candidate. key=value pairs override MaskConfig fields.
Prints mean / pooled IoU, precision, recall and the median mask milliseconds per frame.

``--render``: the mask step as the pipeline runs it. The map (RUN_DIR/gaussians.ply) is rendered
at each pose for its depth and colour (``rosejax.backend.views.map_views``, at masks.map_scale of the
working size: override it as ``map_scale=1``), and the time per frame
includes the render; the render alone is reported too. RENDER_DIR is not read then.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from rosejax.eval.masks import sequence_mask_metrics
from rosejax.io import open_sequence, read_calibration, read_tum_trajectory
from rosejax.frontend.masks import MaskConfig, MotionMasker


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dyn")
    ap.add_argument("static")
    ap.add_argument("run")
    ap.add_argument("renders")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--keyframe-every", type=int, default=6)
    ap.add_argument("--render", action="store_true", help="render the run's map per frame (see above)")
    ap.add_argument("overrides", nargs="*", help="MaskConfig field=value")
    args = ap.parse_args()
    kw = {}
    defaults = MaskConfig()
    for item in args.overrides:
        key, value = item.split("=", 1)
        d = getattr(defaults, key)
        kw[key] = value in ("1", "true", "True") if isinstance(d, bool) else type(d)(value)
    cfg = dataclasses.replace(defaults, **kw)
    size = (320, 240)
    seq = open_sequence(args.dyn, size=size)
    clean = open_sequence(args.static, size=size)
    traj = read_tum_trajectory(Path(args.run) / "trajectory.txt")
    cts = np.asarray(clean.timestamps)
    c = seq.calibration
    K = np.array([[c.fx, 0, c.cx], [0, c.fy, c.cy], [0, 0, 1.0]])
    if args.render:
        return _with_render(args, cfg, seq, clean, traj, cts, K, size)
    masker = MotionMasker(K, size, cfg)
    n = min(len(seq), args.frames)
    ms = []
    for t in range(n):
        j = int(np.argmin(np.abs(cts - seq.timestamps[t])))
        k = int(np.argmin(np.abs(traj.timestamps - cts[j])))
        w2c = np.linalg.inv(traj.c2w[k])
        d = cv2.imread(str(Path(args.renders) / "depth" / f"{clean.stems[j]}.png"), cv2.IMREAD_UNCHANGED)
        depth = cv2.resize(d.astype(np.float32) / 5000.0, size, interpolation=cv2.INTER_NEAREST)
        rgb = seq.load_rgb(t)
        ms.append(masker(t, rgb, w2c, depth).stats["ms"])
        if t % args.keyframe_every == 0:
            masker.add_keyframe(t, rgb, depth, w2c)
    _report(masker, seq, n, ms, kw)
    return 0


def _report(masker, seq, n, ms, kw, label=""):
    preds = [masker.masks[i] for i in range(n)]
    gts = [g if (g := seq.load_mask(i)) is not None else np.zeros_like(preds[0]) for i in range(n)]
    r = sequence_mask_metrics(preds, gts)
    print(label + str({k: round(v, 3) for k, v in r.items() if k.startswith(("mean", "pooled"))}),
          f"mask {np.median(ms[5:]):.0f} ms/frame (median)", kw)


def _with_render(args, cfg, seq, clean, traj, cts, K, size) -> int:
    import jax.numpy as jnp

    from rosejax.backend.views import map_views as _map_views, mask_camera
    from rosejax.io.ply import read_gaussians_ply
    from rosejax.core.state import GaussianPool
    from rosejax.core.types import Camera

    g = read_gaussians_ply(Path(args.run) / "gaussians.ply")
    n_g = int(g.means.shape[0])
    pool = GaussianPool(g, jnp.ones(n_g, bool), jnp.full(n_g, -1, jnp.int32))
    c = read_calibration(Path(args.run) / "intrinsics.json").scaled(*size)
    cam = mask_camera(Camera(c.fx, c.fy, c.cx, c.cy, size[0], size[1]), cfg)  # masks.map_scale
    n = min(len(seq), args.frames)
    c2w = []
    for t in range(n):
        j = int(np.argmin(np.abs(cts - seq.timestamps[t])))
        c2w.append(traj.c2w[int(np.argmin(np.abs(traj.timestamps - cts[j])))])
    # the pipeline's own view loop (capacity sizing, overflow retry); the first view compiles,
    # so the medians skip the first frames
    views = _map_views(range(n), np.stack(c2w), pool, cam)
    masker = MotionMasker(K, size, cfg)
    ms, render_ms = [], []
    for _ in range(n):
        t0 = time.perf_counter()
        t, w2c, d, col = next(views)
        render_ms.append(1000 * (time.perf_counter() - t0))
        rgb = seq.load_rgb(t)
        t1 = time.perf_counter()
        masker(t, rgb, w2c, d, col)
        ms.append(render_ms[-1] + 1000 * (time.perf_counter() - t1))  # image decode not counted
        if t % args.keyframe_every == 0:
            masker.add_keyframe(t, rgb, d, w2c)
    print(f"map: {n_g} Gaussians at {cam.width}x{cam.height}, render {np.median(render_ms[5:]):.0f} ms/frame (median)")
    _report(masker, seq, n, ms, {}, label="render + mask: ")
    return 0


if __name__ == "__main__":
    sys.exit(main())
