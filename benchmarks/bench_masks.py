"""Motion masks alone, fed an ideal static map: fast iteration on rosejax.masks without SLAM.

    python benchmarks/bench_masks.py DYN_SEQ STATIC_SEQ RUN_DIR RENDER_DIR [--frames N]
                                     [--keyframe-every K] [key=value ...]

The masker runs over DYN_SEQ (with GT masks) using, for each frame, the pose and the rendered
depth of the same-timestamp frame of STATIC_SEQ from a finished run on it: RUN_DIR is
``python -m rosejax.run STATIC_SEQ --out RUN_DIR``, RENDER_DIR is
``python -m rosejax.render RUN_DIR --out RENDER_DIR --frames all``. Example (teddy_walker_dev
against a clean teddy run): the map contains no walker, the poses are self-consistent. Every
K-th frame becomes a long-term keyframe candidate. key=value pairs override MaskConfig fields.
Prints mean / pooled IoU, precision, recall and the median mask milliseconds per frame.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import cv2
import numpy as np

from rosejax.eval.masks import sequence_mask_metrics
from rosejax.io import open_sequence, read_tum_trajectory
from rosejax.masks import MaskConfig, MotionMasker


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dyn")
    ap.add_argument("static")
    ap.add_argument("run")
    ap.add_argument("renders")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--keyframe-every", type=int, default=6)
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
    preds = [masker.masks[i] for i in range(n)]
    gts = [g if (g := seq.load_mask(i)) is not None else np.zeros_like(preds[0]) for i in range(n)]
    r = sequence_mask_metrics(preds, gts)
    print({k: round(v, 3) for k, v in r.items() if k.startswith(("mean", "pooled"))},
          f"mask {np.median(ms[5:]):.0f} ms/frame (median)", kw)
    return 0


if __name__ == "__main__":
    sys.exit(main())
