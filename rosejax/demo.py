"""Embedded demo: fit a static Gaussian map to the synthetic `demo` sequence and render it.

    python -m rosejax.demo [--out DIR] [--iters N] [--size WxH]

It generates the `demo` preset (a textured room, a hand-held camera path, a person-sized walker;
ray cast, with exact ground truth), seeds Gaussians from the ground-truth depth of four
keyframes off the walker's mask, optimises every Gaussian field with Adam through the
differentiable renderer (L1 colour + L1 depth, walker pixels excluded), renders the map at all
48 ground-truth poses and reports PSNR on the static pixels of the frames it never trained on.
Until the SLAM (``python -m rosejax.run``) exists, this is the end-to-end job of the quick start.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from rosejax.errors import InputError, cli_main
from rosejax.eval import psnr
from rosejax.mapping import fit, seed_from_depth
from rosejax.ply import write_gaussians_ply
from rosejax.render import capacity_for, render_with_capacity, required_capacity

KEYFRAME_STRIDE = 12  # every 12th frame seeds and supervises the map
SEED_PIXEL_STRIDE = 3  # one Gaussian per 3x3 pixels of a keyframe


def _parse_size(text):
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--size '{text}': expected WxH, e.g. 320x240") from None
    if not (32 <= w <= 4096 and 32 <= h <= 4096):
        raise InputError(f"--size {text}: expected sides between 32 and 4096 pixels")
    return w, h


@cli_main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rosejax.demo", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    ap.add_argument("--iters", type=int, default=150, help="Adam iterations (default 150)")
    ap.add_argument("--size", default="320x240", help="image size WxH (default 320x240)")
    args = ap.parse_args(argv)
    if not 1 <= args.iters <= 100_000:
        raise InputError(f"--iters {args.iters}: expected 1..100000")
    size = _parse_size(args.size)
    log = lambda s: print(s, flush=True)  # noqa: E731
    from rosejax.data.synthetic import generate

    t0 = time.perf_counter()
    seq = generate("demo", size=size)
    log(f"generated the synthetic 'demo' sequence: {seq.frames} frames at {seq.width}x{seq.height} "
        f"({time.perf_counter() - t0:.1f} s)")
    camera = seq.camera()
    keys = list(range(0, seq.frames, KEYFRAME_STRIDE))
    g = seed_from_depth(seq.rgb[keys], seq.depth[keys], seq.masks[keys], seq.c2w[keys], seq.K, SEED_PIXEL_STRIDE)
    log(f"seeded {g.count} Gaussians from keyframes {keys}")
    views = [(jnp.asarray(seq.w2c[k], jnp.float32), jnp.asarray(seq.rgb[k] / 255.0, jnp.float32),
              jnp.asarray(seq.depth[k]), jnp.asarray(~seq.masks[k], jnp.float32)) for k in keys]
    g = fit(g, views, camera, args.iters, log)

    out = Path(args.out)
    tmp = Path(tempfile.mkdtemp(prefix=".demo-", dir=out.parent if out.parent.exists() else None))
    (tmp / "rgb").mkdir()
    (tmp / "depth").mkdir()
    cap = capacity_for(max(int(required_capacity(g, jnp.asarray(w, jnp.float32), camera)) for w in seq.w2c))
    render_fn = jax.jit(lambda w2c: render_with_capacity(g, w2c, camera, capacity=cap))
    scores = []
    for i, stem in enumerate(seq.stems):
        o = render_fn(jnp.asarray(seq.w2c[i], jnp.float32))
        color = np.clip(np.asarray(o.color), 0, 1)
        cv2.imwrite(str(tmp / "rgb" / f"{stem}.png"), cv2.cvtColor((color * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(tmp / "depth" / f"{stem}.png"), np.clip(np.asarray(o.depth) * 5000 + 0.5, 0, 65535).astype(np.uint16))
        if i not in keys:
            scores.append(psnr(color, seq.rgb[i] / 255.0, mask=~seq.masks[i]))
    write_gaussians_ply(tmp / "gaussians.ply", g)
    summary = dict(frames=seq.frames, keyframes=keys, gaussians=g.count, iters=args.iters,
                   psnr_static_heldout_db=round(float(np.mean(scores)), 2),
                   seconds=round(time.perf_counter() - t0, 1))
    (tmp / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if out.exists():
        shutil.rmtree(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    os.replace(tmp, out)
    log(f"PSNR on static pixels of the {len(scores)} held-out frames: {summary['psnr_static_heldout_db']} dB")
    log(f"wrote {seq.frames} renders to {out / 'rgb'}/, depths (16-bit, x5000) to {out / 'depth'}/, "
        f"the map to {out / 'gaussians.ply'} and {out / 'summary.json'} ({summary['seconds']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
