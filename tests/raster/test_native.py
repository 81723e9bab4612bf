"""The native (C) compositing kernel against the pure-JAX composite and the dense reference.

Values must agree to 1e-5 (max abs) and gradients to 1e-4 relative to the largest entry of
each gradient, on random scenes and the edge cases (hundreds of layers on one pixel,
saturation, odd image sizes, 1 and 64 feature channels, empty tiles, extreme conics).
"""

import functools
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rosejax.raster as R
from rosejax import Gaussians
from rosejax.raster import native, rasterize
from rosejax.raster.project import footprint_extent, project
from rosejax.raster.rasterize import TileBins, composite, tile_grid
from rosejax.raster.reference import render_reference
from tests.helpers import random_gaussians, small_camera, tilted_pose

pytestmark = [
    pytest.mark.compiled,
    pytest.mark.skipif(not native.available(), reason=f"native kernel not available: {native.info().get('reason')}"),
]

VAL_TOL = 1e-5  # max abs difference of values
GRAD_TOL = 1e-4  # max abs difference of a gradient, relative to its largest entry


def _inputs(g, w2c, cam):
    """composite's inputs for a scene, binned exactly as render does."""
    w, h = cam.width, cam.height
    p = project(g, w2c, cam)
    ext = footprint_extent(p)
    cap = R.capacity_for(int(R.required_capacity(g, w2c, cam)))
    bins = rasterize.bin_gaussians(p.means2d, p.depths, ext, p.visible, w, h, cap)
    values = jnp.concatenate([g.colors, p.depths[:, None], g.features], axis=1)
    return (p.means2d, p.conics, p.opacities, values, bins), (w, h)


def _all_tiles_bins(order, width, height):
    """Every Gaussian listed in every tile, front to back in ``order``."""
    ntx, nty = tile_grid(width, height)
    t, n = ntx * nty, len(order)
    ids = np.tile(np.asarray(order, np.int32), t)
    return TileBins(jnp.asarray(ids), jnp.asarray(np.arange(t, dtype=np.int32) * n),
                    jnp.full((t,), n, jnp.int32), jnp.int32(n * t))


def _synthetic(n, width, height, seed, ch=5, aniso=12.0, thin=0.3, margin=8.0, max_opacity=0.7):
    """Random screen-space Gaussians (anisotropic, some off-image, 10% below the alpha floor),
    every one listed in every tile: nothing is culled by the binning, so the kernel's own row
    culling is exercised against the JAX path, which evaluates every listed pair."""
    r = np.random.default_rng(seed)
    m = np.c_[r.uniform(-margin, width + margin, n), r.uniform(-margin, height + margin, n)]
    th = r.uniform(0, np.pi, n)
    s1 = np.exp(r.uniform(np.log(0.3), np.log(aniso), n))
    s2 = np.exp(r.uniform(np.log(thin), np.log(3.0), n))
    c, s = np.cos(th), np.sin(th)
    sxx = c * c * s1**2 + s * s * s2**2 + 0.3
    syy = s * s * s1**2 + c * c * s2**2 + 0.3
    sxy = c * s * (s1**2 - s2**2)
    det = sxx * syy - sxy**2
    conics = np.c_[syy / det, -sxy / det, sxx / det]
    opac = r.uniform(0.0, max_opacity, n)
    opac[: n // 10] = r.uniform(0.0, 1.0 / 255, n // 10)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    vals = r.normal(size=(n, ch))
    return (f32(m), f32(conics), f32(opac), f32(vals), _all_tiles_bins(r.permutation(n), width, height)), (width, height)


def _composite_float64(args, width, height):
    """The per-pixel 3DGS loop in float64 numpy, vectorised over pixels (for small inputs)."""
    m, c, o, v = (np.asarray(x, np.float64) for x in args[:4])
    bins = args[4]
    ntx, _ = tile_grid(width, height)
    ids, start, count = (np.asarray(x) for x in (bins.gaussian_ids, bins.tile_start, bins.tile_count))
    acc = np.zeros((height, width, v.shape[1]))
    t_img = np.ones((height, width))
    for t in range(len(start)):
        ys, xs = np.mgrid[(t // ntx) * 8:(t // ntx) * 8 + 8, (t % ntx) * 8:(t % ntx) * 8 + 8]
        inside = (xs < width) & (ys < height)
        xs, ys = xs[inside].astype(np.float64), ys[inside].astype(np.float64)
        tr, a, live = np.ones(xs.shape), np.zeros(xs.shape + (v.shape[1],)), np.ones(xs.shape, bool)
        for i in ids[start[t]:start[t] + count[t]]:
            dx, dy = xs - m[i, 0], ys - m[i, 1]
            power = -0.5 * (c[i, 0] * dx * dx + c[i, 2] * dy * dy) - c[i, 1] * dx * dy
            raw = o[i] * np.exp(np.minimum(power, 0.0))
            valid = live & (power <= 0) & (raw >= 1 / 255)
            alpha = np.minimum(raw, 0.99)
            test = tr * (1 - alpha)
            stop = valid & (test < 1e-4)
            use = valid & ~stop
            a += np.where(use, alpha * tr, 0.0)[:, None] * v[i]
            tr = np.where(use, test, tr)
            live &= ~stop
        acc[ys.astype(int), xs.astype(int)] = a
        t_img[ys.astype(int), xs.astype(int)] = tr
    return acc, t_img


def _cotangents(shape_acc, shape_t, seed=0):
    r = np.random.default_rng(seed)
    return jnp.asarray(r.normal(size=shape_acc), jnp.float32), jnp.asarray(r.normal(size=shape_t), jnp.float32)


def _check_values(a, b, what):
    err = float(jnp.max(jnp.abs(a - b))) if a.size else 0.0
    assert err < VAL_TOL, f"{what}: max abs diff {err}"


def _check_grads(ga, gb, names):
    for name, a, b in zip(names, ga, gb):
        scale = float(jnp.max(jnp.abs(b))) if b.size else 0.0
        err = float(jnp.max(jnp.abs(a - b))) if b.size else 0.0
        assert err <= GRAD_TOL * scale + 1e-7, f"d/d{name}: max abs diff {err}, scale {scale}"


@functools.lru_cache(maxsize=None)
def _compiled(w, h):
    """Jitted JAX / native composites and their gradients for one image size (compiled once)."""
    def grad_of(f):
        def loss(m, c, o, v, b, ca, ct):
            acc, t = f(m, c, o, v, b, w, h)
            return jnp.sum(acc * ca) + jnp.sum(t * ct)
        return jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))

    return (jax.jit(lambda *a: composite(*a, w, h)), jax.jit(lambda *a: native.composite_native(*a, w, h)),
            grad_of(composite), grad_of(native.composite_native))


def _compare_composite(args, size, check_grads=True):
    """native vs JAX composite: outputs and the gradients of a random linear loss."""
    fj, fn, gj, gn = _compiled(*size)
    acc_j, t_j = fj(*args)
    acc_n, t_n = fn(*args)
    _check_values(acc_n, acc_j, "acc")
    _check_values(t_n, t_j, "t_final")
    if check_grads:
        ca, ct = _cotangents(acc_j.shape, t_j.shape)
        _check_grads(gn(*args, ca, ct), gj(*args, ca, ct), ("means2d", "conics", "opac", "values"))
    return acc_n, t_n


# ----------------------------------------------------------------------------------------------


def test_library_reports_itself():
    info = native.info()
    assert info["available"] and info["isa"] in ("base", "avx2", "avx512")
    assert info["openmp_threads"] >= 0


@pytest.mark.parametrize("seed", [0, 1])
def test_matches_jax_composite_on_random_scenes(seed):
    args, size = _inputs(random_gaussians(150, seed=seed, d=4), tilted_pose(), small_camera())  # 33 x 21
    acc, t = _compare_composite(args, size)
    assert float(t.min()) < 0.1  # the scene really covers pixels


@pytest.mark.parametrize("d", [1, 64])
def test_channel_widths_1_and_64(d):
    args, size = _inputs(random_gaussians(60, seed=3, d=d), jnp.eye(4), small_camera())
    _compare_composite(args, size)


def test_every_tile_listed_anisotropic():
    args, size = _synthetic(120, 37, 29, seed=7, ch=3)
    _compare_composite(args, size)


def test_extreme_conics_against_float64():
    # very thin, long footprints with off-image centres: float32 itself limits any renderer to
    # ~1e-4 here (large cancelling terms in the power), so compare with a float64 loop at 1e-3;
    # a pair wrongly culled or a wrong stop would cost a pixel >= ALPHA_MIN * T |v| ~ 1e-3
    args, (w, h) = _synthetic(120, 37, 29, seed=9, ch=1, aniso=80.0, thin=0.05, margin=40.0, max_opacity=0.3)
    args = args[:3] + (jnp.ones_like(args[3]),) + args[4:]
    acc64, t64 = _composite_float64(args, w, h)
    acc, t = jax.jit(lambda *a: native.composite_native(*a, w, h))(*args)
    assert float(t64.min()) > 0.3
    assert float(np.max(np.abs(np.asarray(acc) - acc64))) < 1e-3
    assert float(np.max(np.abs(np.asarray(t) - t64))) < 1e-3


def test_many_layers():
    # 400 faint layers on every pixel: all of them are composited
    w, h, n = 16, 11, 400
    r = np.random.default_rng(2)
    args = (jnp.asarray(np.c_[r.uniform(0, w, n), r.uniform(0, h, n)], jnp.float32),
            jnp.tile(jnp.array([[0.01, 0.0, 0.01]], jnp.float32), (n, 1)),
            jnp.full((n,), 0.012, jnp.float32), jnp.asarray(r.normal(size=(n, 4)), jnp.float32),
            _all_tiles_bins(np.arange(n), w, h))
    acc, t = _compare_composite(args, (w, h))
    assert 1e-4 < float(t.min()) and float(t.max()) < 0.5  # hundreds of layers, no pixel stopped


def test_saturation():
    # opaque layers: each pixel stops at the transmittance floor after a few of them
    w, h, n = 16, 11, 40
    r = np.random.default_rng(3)
    args = (jnp.asarray(np.c_[r.uniform(0, w, n), r.uniform(0, h, n)], jnp.float32),
            jnp.tile(jnp.array([[0.002, 0.0, 0.002]], jnp.float32), (n, 1)),
            jnp.full((n,), 0.9, jnp.float32), jnp.asarray(r.normal(size=(n, 2)), jnp.float32),
            _all_tiles_bins(np.arange(n), w, h))
    acc, t = _compare_composite(args, (w, h))
    assert float(t.max()) < 1e-3 and float(t.min()) >= 1e-4


def test_empty_tiles_and_empty_lists():
    # one small Gaussian: most tiles have no list at all
    g = Gaussians(jnp.array([[0.0, 0.0, 2.0]]), jnp.full((1, 3), np.log(0.05)), jnp.array([[1.0, 0, 0, 0]]),
                  jnp.array([1.0]), jnp.array([[0.3, 0.6, 0.9]]), jnp.ones((1, 2)))
    args, size = _inputs(g, jnp.eye(4), small_camera(45, 30))
    assert int((np.asarray(args[4].tile_count) == 0).sum()) > 10
    acc, t = _compare_composite(args, size)
    # nothing listed anywhere
    ntx, nty = tile_grid(*size)
    z = jnp.zeros(ntx * nty, jnp.int32)
    empty = args[:4] + (TileBins(jnp.zeros(16, jnp.int32), z, z, jnp.int32(0)),)
    acc, t = _compare_composite(empty, size, check_grads=False)
    assert float(jnp.abs(acc).max()) == 0.0 and float(t.min()) == 1.0


def _patched_render(bg=None):
    """render as wired: its compositing goes through native.composite_auto (the C kernel here)."""

    def f(g, w2c, cam):
        out = R.render_with_capacity(g, w2c, cam, bg, capacity=8192)
        return out.color, out.depth, out.features, out.alpha

    return f


@pytest.mark.parametrize("d", [1, 64])
def test_render_matches_reference(d):
    g, w2c, cam = random_gaussians(100, seed=4 + d, d=d), tilted_pose(), small_camera()
    bg = jnp.array([0.2, 0.5, 0.9])
    out = jax.jit(lambda g, w2c: _patched_render(bg)(g, w2c, cam))(g, w2c)
    ref = render_reference(g, w2c, cam, bg)
    for name, a, b in zip(("color", "depth", "features", "alpha"), out, ref):
        _check_values(a, b, name)


def test_render_gradients_match_reference():
    g, w2c, cam = random_gaussians(80, seed=2, d=3), tilted_pose(), small_camera()

    def loss(render_fn):
        def l(g, w2c):
            outs = render_fn(g, w2c, cam)
            return sum(jnp.sum(x * np.random.default_rng(100 + k).normal(size=x.shape).astype(np.float32))
                       for k, x in enumerate(outs))
        return l

    gn = jax.jit(jax.grad(loss(_patched_render()), argnums=(0, 1)))(g, w2c)
    gr = jax.grad(loss(render_reference), argnums=(0, 1))(g, w2c)
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(gn), jax.tree_util.tree_leaves(gr)):
        scale = float(jnp.max(jnp.abs(b))) + 1e-6
        err = float(jnp.max(jnp.abs(a - b)))
        assert err <= GRAD_TOL * scale, f"{jax.tree_util.keystr(path)}: {err} vs scale {scale}"


def test_used_on_cpu_under_jit_and_grad(monkeypatch):
    calls = {"fwd": 0, "bwd": 0}
    fwd, bwd = native.fwd_host, native.bwd_host

    def count(name, fn):
        def wrapped(*a, **k):
            calls[name] += 1
            return fn(*a, **k)
        return wrapped

    monkeypatch.setattr(native, "fwd_host", count("fwd", fwd))
    monkeypatch.setattr(native, "bwd_host", count("bwd", bwd))
    args, (w, h) = _inputs(random_gaussians(30, seed=5, d=2), jnp.eye(4), small_camera(20, 13))
    f = jax.jit(jax.value_and_grad(lambda m, c, o, v, b: jnp.sum(native.composite_auto(m, c, o, v, b, w, h)[0]),
                                   argnums=(0, 3)))
    jax.block_until_ready(f(*args))
    assert calls == {"fwd": 1, "bwd": 1}


def test_vmap_and_scan():
    args, (w, h) = _inputs(random_gaussians(40, seed=6, d=2), jnp.eye(4), small_camera(20, 13))
    m, c, o, v, b = args
    scales = jnp.array([0.5, 1.0, 1.5], jnp.float32)
    f = lambda s, fn: fn(m, c, o * s, v, b, w, h)[0]  # noqa: E731
    a = jax.jit(jax.vmap(lambda s: f(s, native.composite_native)))(scales)
    ref = jax.jit(jax.vmap(lambda s: f(s, composite)))(scales)
    _check_values(a, ref, "vmap")
    body = lambda carry, s: (carry + jnp.sum(f(s, native.composite_native)), None)  # noqa: E731
    total = jax.jit(lambda: jax.lax.scan(body, jnp.float32(0), scales)[0])()
    assert abs(float(total) - float(jnp.sum(ref))) < 1e-3


def test_deterministic_across_runs_threads_and_isas():
    args, size = _synthetic(200, 40, 24, seed=11, ch=6)
    host = [np.asarray(x) for x in args[:4]] + [np.asarray(x) for x in (args[4].gaussian_ids, args[4].tile_start,
                                                                         args[4].tile_count)]
    w, h = size
    acc, t = native.fwd_host(*host, width=w, height=h)
    ga, gt = (np.asarray(x) for x in _cotangents(acc.shape, t.shape))
    supported = native.info()["isas_supported"]
    in_use = native.info()["isa"]
    results = {}
    try:
        for isa in supported:
            native.set_isa(isa)
            for threads in (1, 2):
                native.set_threads(threads)
                for _ in range(2):
                    a, tt = native.fwd_host(*host, width=w, height=h)
                    grads = native.bwd_host(*host, a, tt, ga, gt, width=w, height=h)
                    results.setdefault(isa, []).append((a, tt) + tuple(grads))
    finally:
        native.set_isa(in_use)
        native.set_threads(os.cpu_count() or 1)
    for isa, runs in results.items():  # bit for bit, whatever the thread count
        for run in runs[1:]:
            for x, y in zip(run, runs[0]):
                np.testing.assert_array_equal(x, y, err_msg=isa)
    first = results[supported[0]][0]
    for isa, runs in results.items():  # the ISAs agree to rounding
        for x, y in zip(runs[0], first):
            assert float(np.max(np.abs(x - y))) <= 1e-5 * max(float(np.max(np.abs(y))), 1.0), isa


def test_env_var_turns_it_off():
    code = ("from rosejax.raster import native; import sys; "
            "sys.exit(0 if not native.available() and 'ROSEJAX_NATIVE' in native.info()['reason'] else 1)")
    env = dict(os.environ, ROSEJAX_NATIVE="0", JAX_PLATFORMS="cpu")
    assert subprocess.run([sys.executable, "-c", code], env=env, timeout=120).returncode == 0


def test_float64_inputs_keep_their_dtype():
    args, (w, h) = _inputs(random_gaussians(20, seed=8, d=1), jnp.eye(4), small_camera(20, 13))
    with jax.enable_x64(True):
        a64 = tuple(jnp.asarray(np.asarray(x), jnp.float64) for x in args[:4]) + (args[4],)
        acc, t = native.composite_auto(*a64, w, h)
        assert acc.dtype == jnp.float64 and t.dtype == jnp.float64
    acc32, t32 = native.composite_native(*args, w, h)
    _check_values(jnp.asarray(acc, jnp.float32), acc32, "acc")
