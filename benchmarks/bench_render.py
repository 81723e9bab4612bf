"""Renderer benchmark: forward and forward+backward wall time and peak memory (not a test).

Scenes (fixed seed): N random Gaussians in a 4 x 3 x 4 m box 2-6 m in front of the camera,
scales 1-6 cm, opacities U(0.1, 0.9), random colors, d = 16 features; camera with a 60 degree
horizontal field of view. Prints one row per scene; run `python benchmarks/bench_render.py --help`.
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import jax
import jax.numpy as jnp
import numpy as np

from rosejax import Camera, Gaussians
from rosejax.raster import capacity_for, render_with_capacity, required_capacity


def random_scene(n: int, seed: int = 0, d: int = 16) -> Gaussians:
    rng = np.random.default_rng(seed)
    means = np.c_[rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(2, 6, n)]
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    opacity = rng.uniform(0.1, 0.9, n)
    return Gaussians(
        means=f32(means),
        log_scales=f32(np.log(rng.uniform(0.01, 0.06, (n, 3)))),
        quats=f32(rng.normal(size=(n, 4))),
        opacity_logits=f32(np.log(opacity / (1 - opacity))),
        colors=f32(rng.uniform(size=(n, 3))),
        features=f32(rng.normal(size=(n, d))),
    )


def camera(width: int, height: int) -> Camera:
    f = 0.5 * width / np.tan(np.radians(30.0))
    return Camera(f, f, (width - 1) / 2, (height - 1) / 2, width, height)


def _time(fn, *args, repeat: int):
    out = fn(*args)
    jax.block_until_ready(out)  # compile + warm up
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)) * 1e3


def bench(n: int, width: int, height: int, repeat: int, d: int = 16) -> dict:
    g = random_scene(n, d=d)
    cam = camera(width, height)
    w2c = jnp.eye(4, dtype=jnp.float32)
    n_isect = int(required_capacity(g, w2c, cam))
    cap = capacity_for(n_isect)
    fwd = jax.jit(lambda g: render_with_capacity(g, w2c, cam, capacity=cap).color)

    def loss(g):
        o = render_with_capacity(g, w2c, cam, capacity=cap)
        return jnp.mean(o.color) + jnp.mean(o.depth) + jnp.mean(o.features) + jnp.mean(o.alpha)

    fwd_bwd = jax.jit(jax.value_and_grad(loss))
    t_f = _time(fwd, g, repeat=repeat)
    t_fb = _time(fwd_bwd, g, repeat=repeat)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # MiB (Linux: KiB)
    return dict(width=width, height=height, n=n, d=d, intersections=n_isect, capacity=cap,
                forward_ms=round(t_f, 1), forward_backward_ms=round(t_fb, 1), peak_rss_mib=round(rss))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="only the 320x240 / 20k scene")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind}")
    scenes = [(20_000, 320, 240)]
    if not args.quick:
        scenes += [(100_000, 640, 480)] + [(n, 320, 240) for n in (5_000, 10_000, 50_000, 100_000, 200_000)]
    print(f"{'size':>9} {'N':>7} {'isect':>8} {'fwd ms':>8} {'fwd+bwd ms':>11} {'peak RSS MiB':>13}")
    rows = []
    for n, w, h in scenes:
        r = bench(n, w, h, args.repeat)
        rows.append(r)
        print(f"{w}x{h:<5} {n:>7} {r['intersections']:>8} {r['forward_ms']:>8} {r['forward_backward_ms']:>11} "
              f"{r['peak_rss_mib']:>13}", flush=True)
    if args.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
