"""Renderer benchmark: forward and forward+backward wall time and peak memory (not a test).

Scenes (fixed seed): N random Gaussians in a 4 x 3 x 4 m box 2-6 m in front of the camera,
scales 1-6 cm, opacities U(0.1, 0.9), random colors, d = 16 features; camera with a 60 degree
horizontal field of view. Prints one row per scene; run `python benchmarks/bench_render.py --help`.

``--breakdown`` also times the parts of the 320x240 / 20k render on their own (each jitted
alone, inputs precomputed): the JAX projection and footprint and its backward, the C binning,
the C compositing forward and backward, and the fused C render (projection, footprint,
binning and compositing in one call each way) that ``render_with_capacity`` runs on the CPU.
Every timing is the median of ``--repeat`` runs after a warm-up; the machine's CPU model and
load average are printed with them (timings on a loaded machine are not comparable).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import time

import jax
import jax.numpy as jnp
import numpy as np

from rosejax import Camera, Gaussians
from rosejax.raster import capacity_for, native, render_with_capacity, required_capacity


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


def _loss(o):
    return jnp.mean(o.color) + jnp.mean(o.depth) + jnp.mean(o.features) + jnp.mean(o.alpha)


def bench(n: int, width: int, height: int, repeat: int, d: int = 16) -> dict:
    g = random_scene(n, d=d)
    cam = camera(width, height)
    w2c = jnp.eye(4, dtype=jnp.float32)
    n_isect = int(required_capacity(g, w2c, cam))
    cap = capacity_for(n_isect)
    fwd = jax.jit(lambda g: render_with_capacity(g, w2c, cam, capacity=cap).color)
    fwd_bwd = jax.jit(jax.value_and_grad(lambda g: _loss(render_with_capacity(g, w2c, cam, capacity=cap))))
    t_f = _time(fwd, g, repeat=repeat)
    t_fb = _time(fwd_bwd, g, repeat=repeat)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # MiB (Linux: KiB)
    return dict(width=width, height=height, n=n, d=d, intersections=n_isect, capacity=cap,
                forward_ms=round(t_f, 1), forward_backward_ms=round(t_fb, 1), peak_rss_mib=round(rss))


def breakdown(n: int, width: int, height: int, repeat: int, d: int = 16) -> dict:
    """Each part of one render on its own (ms): see the module docstring."""
    from rosejax.raster.project import footprint_extent, project

    g = random_scene(n, d=d)
    cam = camera(width, height)
    w2c = jnp.eye(4, dtype=jnp.float32)
    cap = capacity_for(int(required_capacity(g, w2c, cam)))
    ms = {}

    def proj_fields(g):
        p = project(g, w2c, cam)
        return p.means2d, p.conics, p.opacities, p.depths, footprint_extent(p), p.visible

    ms["JAX projection + footprint"] = _time(jax.jit(proj_fields), g, repeat=repeat)
    m2d, con, opac, depths, ext, vis = jax.jit(proj_fields)(g)
    ct = tuple(jnp.full(x.shape, 0.01, jnp.float32) for x in (m2d, con, opac, depths))
    proj_vjp = jax.jit(lambda g: jax.vjp(lambda g: proj_fields(g)[:4], g)[1](ct))
    ms["JAX projection backward (vjp)"] = _time(proj_vjp, g, repeat=repeat)
    values = jnp.concatenate([g.colors, depths[:, None], g.features], axis=1)
    if native.available():
        bins_fn = jax.jit(lambda m, z, e, v: native.bin_native(m, z, e, v, width, height, cap))
        ms["C binning (host callback)"] = _time(bins_fn, m2d, depths, ext, vis, repeat=repeat)
        bins = bins_fn(m2d, depths, ext, vis)
        comp = jax.jit(lambda *a: native.composite_native(*a, bins, width, height))
        ms["C compositing forward (host callback)"] = _time(comp, m2d, con, opac, values, repeat=repeat)
        acc, t = comp(m2d, con, opac, values)
        cts = (jnp.full(acc.shape, 0.01, jnp.float32), jnp.full(t.shape, 0.01, jnp.float32))
        comp_vjp = jax.jit(lambda *a: jax.vjp(lambda *x: native.composite_native(*x, bins, width, height), *a)[1](cts))
        ms["C compositing forward + backward (host callbacks)"] = _time(comp_vjp, m2d, con, opac, values,
                                                                       repeat=repeat)
        ms["C compositing backward (by difference)"] = (ms["C compositing forward + backward (host callbacks)"]
                                                        - ms["C compositing forward (host callback)"])
    if native.available() and hasattr(native, "render_native"):  # (absent in older trees: their baseline)
        route = "XLA FFI" if native.uses_ffi() else "host callback"
        fused = jax.jit(lambda g: native.render_native(g, w2c, cam, cap))
        ms[f"fused C render forward ({route})"] = _time(fused, g, repeat=repeat)
        ms["fused C count (required_capacity)"] = _time(jax.jit(lambda g: native.count_native(g, w2c, cam)), g,
                                                        repeat=repeat)
        outs, vjp = jax.vjp(lambda g: native.render_native(g, w2c, cam, cap)[:4], g)
        cts = tuple(jnp.full(x.shape, 0.01, jnp.float32) for x in outs)
        fused_fb = jax.jit(lambda g: jax.vjp(lambda g: native.render_native(g, w2c, cam, cap)[:4], g)[1](cts))
        ms[f"fused C render forward + backward ({route})"] = _time(fused_fb, g, repeat=repeat)
        ms["fused C render backward (by difference)"] = (ms[f"fused C render forward + backward ({route})"]
                                                         - ms[f"fused C render forward ({route})"])
    fwd = jax.jit(lambda g: render_with_capacity(g, w2c, cam, capacity=cap).color)
    ms["render_with_capacity forward"] = _time(fwd, g, repeat=repeat)
    fwd_bwd = jax.jit(jax.value_and_grad(lambda g: _loss(render_with_capacity(g, w2c, cam, capacity=cap))))
    ms["render_with_capacity forward + backward"] = _time(fwd_bwd, g, repeat=repeat)
    return {k: round(v, 2) for k, v in ms.items()}


def _machine() -> str:
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            model = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    load = " ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "?"
    return f"{model}, {os.cpu_count()} CPUs, load average {load}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="only the 320x240 / 20k scene")
    ap.add_argument("--breakdown", action="store_true", help="also time the parts of the 320x240 / 20k render")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind}; {_machine()}")
    print(f"native: {native.info()}")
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
    parts = None
    if args.breakdown:
        parts = breakdown(20_000, 320, 240, max(args.repeat, 10))
        print("\nparts of the 320x240 / 20k render (ms, each on its own):")
        for k, v in parts.items():
            print(f"  {k:<58} {v:8.2f}")
    print(f"({_machine()})")
    if args.json:
        print(json.dumps({"scenes": rows, "breakdown": parts} if parts else rows))


if __name__ == "__main__":
    main()
