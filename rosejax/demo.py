"""Embedded demo: fit a static Gaussian map to the synthetic `demo` sequence and render it.

    python -m rosejax.demo [--out DIR] [--iters N] [--size WxH]

It generates the `demo` preset (a textured room, a hand-held camera path, a person-sized walker;
ray cast, with exact ground truth), seeds Gaussians from the ground-truth depth of five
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
import optax

from rosejax.errors import InputError, cli_main
from rosejax.eval import psnr
from rosejax.ply import write_gaussians_ply
from rosejax.render import capacity_for, render_with_capacity, required_capacity
from rosejax.types import Camera, Gaussians

KEYFRAME_STRIDE = 12  # every 12th frame seeds and supervises the map
SEED_PIXEL_STRIDE = 3  # one Gaussian per 3x3 pixels of a keyframe
DEPTH_WEIGHT = 0.2
LEARNING_RATES = dict(means=2e-4, log_scales=5e-3, quats=1e-3, opacity_logits=5e-2, colors=5e-3, features=1e-3)


def seed_gaussians(rgb, depth, mask, c2w, K, stride: int) -> Gaussians:
    """One isotropic Gaussian per stride x stride block of static pixels, on the depth surface."""
    pts, cols, sizes = [], [], []
    for img, dep, msk, pose in zip(rgb, depth, mask, c2w):
        v, u = np.mgrid[stride // 2 : img.shape[0] : stride, stride // 2 : img.shape[1] : stride]
        keep = ~msk[v, u] & (dep[v, u] > 0)
        u, v = u[keep], v[keep]
        z = dep[v, u]
        cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
        pts.append(cam @ pose[:3, :3].T + pose[:3, 3])
        cols.append(img[v, u] / 255.0)
        sizes.append(z / K[0, 0] * stride * 0.6)  # about the footprint of one block
    pts, cols, sizes = map(np.concatenate, (pts, cols, sizes))
    n = len(pts)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return Gaussians(
        means=f32(pts),
        log_scales=f32(np.repeat(np.log(sizes)[:, None], 3, 1)),
        quats=f32(np.tile([1.0, 0, 0, 0], (n, 1))),
        opacity_logits=f32(np.full(n, 2.0)),
        colors=f32(cols),
        features=f32(np.zeros((n, 1))),
    )


def _loss(g: Gaussians, w2c, rgb, depth, static, camera: Camera, capacity: int):
    out = render_with_capacity(g, w2c, camera, capacity=capacity)
    m = static[..., None]
    l_color = jnp.sum(jnp.abs(out.color - rgb) * m) / (3 * jnp.sum(m))
    l_depth = jnp.sum(jnp.abs(out.depth - depth) * static) / jnp.sum(static)
    return l_color + DEPTH_WEIGHT * l_depth, out.overflow


def fit(g: Gaussians, views, camera: Camera, iters: int, log) -> Gaussians:
    """Adam on every Gaussian field, cycling through the keyframe views."""
    labels = Gaussians(*LEARNING_RATES.keys())
    opt = optax.multi_transform({k: optax.adam(lr) for k, lr in LEARNING_RATES.items()}, labels)
    state = opt.init(g)
    cap = capacity_for(2 * max(int(required_capacity(g, v[0], camera)) for v in views))

    def make_step(capacity):
        @jax.jit
        def step(g, state, w2c, rgb, depth, static):
            (loss, overflow), grads = jax.value_and_grad(_loss, has_aux=True)(
                g, w2c, rgb, depth, static, camera, capacity)
            updates, state = opt.update(grads, state, g)
            return optax.apply_updates(g, updates), state, loss, overflow
        return step

    step = make_step(cap)
    t0 = time.perf_counter()
    for it in range(iters):
        w2c, rgb, depth, static = views[it % len(views)]
        new_g, new_state, loss, overflow = step(g, state, w2c, rgb, depth, static)
        if bool(overflow):  # the map grew past the buffer: double it (one re-compile), retry
            cap *= 2
            step = make_step(cap)
            continue
        g, state = new_g, new_state
        if it % 20 == 0 or it == iters - 1:
            log(f"  iter {it:4d}  loss {float(loss):.4f}  ({time.perf_counter() - t0:.1f} s)")
    return g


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
    g = seed_gaussians(seq.rgb[keys], seq.depth[keys], seq.masks[keys], seq.c2w[keys], seq.K, SEED_PIXEL_STRIDE)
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
