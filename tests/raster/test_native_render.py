"""The fused native render (projection, footprint, binning and compositing in C, and their
backward: ``native.render_native``, what ``render_with_capacity`` runs on the CPU) against the
dense reference, the JAX projection with the C compositing (the path it replaced) and the pure
JAX renderer: forward outputs (color, depth, features, alpha) and the gradients of every
Gaussian field, the pose and the intrinsics.

Values agree to 1e-5 (max abs), gradients to 1e-4 of the largest entry of each gradient.
"""

import os
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rosejax.raster as R
from rosejax import Camera, Gaussians
from rosejax.raster import native, rasterize
from rosejax.raster.project import footprint_extent, project
from rosejax.raster.reference import render_reference
from tests.helpers import random_gaussians, small_camera, tilted_pose

pytestmark = [
    pytest.mark.compiled,
    pytest.mark.skipif(not native.available(), reason=f"native kernel not available: {native.info().get('reason')}"),
]

VAL_TOL = 1e-5
GRAD_TOL = 1e-4
CAP = 16384


def _outs(o):
    return o.color, o.depth, o.features, o.alpha


def _fused(g, w2c, cam, bg=None, cap=CAP):
    """render_with_capacity as wired (the fused C render on the CPU)."""
    assert native.render_native_applies(g, jnp.asarray(w2c), cam)
    return _outs(R.render_with_capacity(g, w2c, cam, bg, capacity=cap))


def _jax_projection(g, w2c, cam, bg=None, cap=CAP):
    """The JAX projection and footprint with the C binning and compositing (the earlier CPU path)."""
    color, depth, feat, t, _ = R._render_jax(g, jnp.asarray(w2c), cam, cap)
    if bg is not None:
        color = color + t[..., None] * bg
    return color, depth, feat, 1.0 - t


def _pure_jax(g, w2c, cam, bg=None, cap=CAP):
    """Everything in JAX: projection, XLA binning, rasterize.composite (the path of other platforms)."""
    w, h = cam.width, cam.height
    p = project(g, jnp.asarray(w2c), cam)
    bins = rasterize.bin_gaussians_xla(p.means2d, p.depths, footprint_extent(p), p.visible, w, h, cap)
    values = jnp.concatenate([g.colors, p.depths[:, None], g.features], axis=1)
    acc, t = rasterize.composite(p.means2d, p.conics, p.opacities, values, bins, w, h)
    color = acc[..., :3] if bg is None else acc[..., :3] + t[..., None] * bg
    return color, acc[..., 3], acc[..., 4:], 1.0 - t


def _check_values(a_outs, b_outs, what, tol=VAL_TOL):
    for name, a, b in zip(("color", "depth", "features", "alpha"), a_outs, b_outs):
        assert a.shape == b.shape, f"{what} {name}: {a.shape} vs {b.shape}"
        err = float(jnp.max(jnp.abs(a - b))) if a.size else 0.0
        assert err < tol, f"{what} {name}: max abs diff {err}"


def _loss(render_fn, bg=None):
    """A random linear function of all four outputs, of the Gaussians, the pose and the intrinsics."""
    def loss(g, w2c, fx, fy, cx, cy, width, height):
        outs = render_fn(g, w2c, Camera(fx, fy, cx, cy, width, height), bg)
        return sum(jnp.sum(x * np.random.default_rng(100 + k).normal(size=x.shape).astype(np.float32))
                   for k, x in enumerate(outs))
    return loss


def _grads(render_fn, g, w2c, cam, bg=None, jit=True):
    f = jax.grad(_loss(render_fn, bg), argnums=(0, 1, 2, 3, 4, 5))
    if jit:
        f = jax.jit(f, static_argnums=(6, 7))
    return f(g, w2c, cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height)


_NAMES = ("means", "log_scales", "quats", "opacity_logits", "colors", "features", "world_to_camera", "fx", "fy",
          "cx", "cy")


def _check_grads(ga, gb, what, tol=GRAD_TOL):
    leaves_a, leaves_b = jax.tree_util.tree_leaves(ga), jax.tree_util.tree_leaves(gb)
    assert len(leaves_a) == len(leaves_b) == len(_NAMES)
    for name, a, b in zip(_NAMES, leaves_a, leaves_b):
        assert bool(jnp.all(jnp.isfinite(a))), f"{what} d/d{name} is not finite"
        scale = float(jnp.max(jnp.abs(b))) if b.size else 0.0
        err = float(jnp.max(jnp.abs(a - b))) if b.size else 0.0
        assert err <= tol * scale + 1e-7, f"{what} d/d{name}: max abs diff {err}, scale {scale}"


# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed,d,bg", [(0, 3, None), (1, 0, (0.2, 0.5, 0.9)), (2, 1, None), (3, 16, (1.0, 0.0, 0.3))])
def test_forward_matches_reference_and_jax_projection(seed, d, bg):
    g, w2c, cam = random_gaussians(120, seed=seed, d=d), tilted_pose(), small_camera()
    bg = None if bg is None else jnp.asarray(bg, jnp.float32)
    out = jax.jit(lambda g, w: _fused(g, w, cam, bg))(g, w2c)
    _check_values(out, render_reference(g, w2c, cam, bg), "fused vs reference")
    _check_values(out, jax.jit(lambda g, w: _jax_projection(g, w, cam, bg))(g, w2c), "fused vs JAX projection")
    _check_values(out, jax.jit(lambda g, w: _pure_jax(g, w, cam, bg))(g, w2c), "fused vs pure JAX")
    assert float(out[3].max()) > 0.9  # the scene really covers pixels


def test_gradients_match_reference():
    """Every Gaussian field, the pose and fx, fy, cx, cy: fused C against autodiff of the reference."""
    g, w2c, cam = random_gaussians(80, seed=2, d=3), tilted_pose(), small_camera()
    bg = jnp.array([0.3, 0.1, 0.7])
    gn = _grads(_fused, g, w2c, cam, bg)
    gr = _grads(render_reference, g, w2c, cam, bg, jit=False)
    _check_grads(gn, gr, "fused vs reference")
    assert float(jnp.abs(gn[1][3]).max()) == 0.0  # the pose's last row gets no gradient


def _float64_reference_grads(g, w2c, cam):
    with jax.enable_x64(True):
        to64 = lambda t: jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x), jnp.float64), t)  # noqa: E731
        c64 = Camera(*(np.float64(getattr(cam, k)) for k in ("fx", "fy", "cx", "cy")), cam.width, cam.height)
        c64 = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), c64)
        gr = _grads(render_reference, to64(g), to64(w2c), c64, jit=False)
        return jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), gr)


def _rel_errors(ga, gb):
    return [float(np.max(np.abs(np.asarray(a, np.float64) - b)) / max(float(np.max(np.abs(b))), 1e-12))
            for a, b in zip(jax.tree_util.tree_leaves(ga), jax.tree_util.tree_leaves(gb))]


def test_gradients_match_the_jax_paths_on_a_larger_scene():
    """400 Gaussians on 64 x 48 with 16 features, 20 of them behind the camera, some off the image:
    the fused gradients against both JAX paths and against the float64 reference."""
    g = random_gaussians(400, seed=7, d=16, depth=(1.0, 5.0), spread=2.0, scale=(0.02, 0.3))
    g = eqx.tree_at(lambda x: x.means, g, g.means.at[:20, 2].set(-1.0))
    w2c, cam = tilted_pose(), Camera(55.0, 57.0, 31.2, 24.1, 64, 48)
    gn = _grads(_fused, g, w2c, cam)
    _check_grads(gn, _grads(_jax_projection, g, w2c, cam), "fused vs JAX projection")
    _check_grads(gn, _grads(_pure_jax, g, w2c, cam), "fused vs pure JAX")
    for name, err in zip(_NAMES, _rel_errors(gn, _float64_reference_grads(g, w2c, cam))):
        assert err <= 2e-5, f"fused vs float64 reference d/d{name}: {err}"


def test_gradients_near_the_camera_are_as_accurate_as_the_jax_projection():
    """Gaussians a few centimetres in front of the camera (huge, strongly curved footprints):
    float32 itself limits every renderer to ~1e-4 here; the fused path (its projection in
    float64) stays within 1e-3 of the float64 reference and no worse than the JAX projection."""
    g = random_gaussians(400, seed=7, d=16, depth=(-0.5, 5.0), spread=2.0, scale=(0.02, 0.3))
    w2c, cam = tilted_pose(), Camera(55.0, 57.0, 31.2, 24.1, 64, 48)
    ref = _float64_reference_grads(g, w2c, cam)
    fused = _rel_errors(_grads(_fused, g, w2c, cam), ref)
    jaxp = _rel_errors(_grads(_jax_projection, g, w2c, cam), ref)
    for name, a, b in zip(_NAMES, fused, jaxp):
        assert a <= 1e-3 and a <= max(2.0 * b, 1e-4), f"d/d{name}: fused {a} vs JAX projection {b}"


def test_required_capacity_and_intersections_are_the_fused_projections():
    for seed, cam in ((0, small_camera()), (5, Camera(40.0, 41.0, 20.0, 14.0, 41, 27))):
        g = random_gaussians(200, seed=seed, d=2, scale=(0.01, 0.4))
        need = int(R.required_capacity(g, tilted_pose(), cam))
        assert need == int(jax.jit(R._count_jax)(g, tilted_pose(), cam))
        out = R.render_with_capacity(g, tilted_pose(), cam, capacity=R.capacity_for(need))
        assert int(out.n_intersections) == need and not bool(out.overflow)


def test_edge_cases():
    cam = small_camera()
    g = random_gaussians(60, seed=4, d=2, depth=(-1.0, 4.0))  # a third behind the camera or on the near plane
    n = 60
    g = eqx.tree_at(lambda x: x.opacity_logits, g, g.opacity_logits.at[:5].set(-30.0))  # below the alpha floor
    g = eqx.tree_at(lambda x: x.log_scales, g, g.log_scales.at[5:10].set(-30.0))  # only the dilation left
    g = eqx.tree_at(lambda x: x.means, g, g.means.at[10:15, 0].add(40.0))  # far off the image
    g = eqx.tree_at(lambda x: x.log_scales, g, g.log_scales.at[15].set(np.log(2.0)))  # covers the image
    out = jax.jit(lambda g: _fused(g, jnp.eye(4), cam))(g)
    _check_values(out, render_reference(g, jnp.eye(4), cam), "edge cases vs reference")
    gn = _grads(_fused, g, jnp.eye(4), cam)
    _check_grads(gn, _grads(render_reference, g, jnp.eye(4), cam, jit=False), "edge cases vs reference")
    z = np.asarray(g.means[:, 2])
    culled = (z <= 0.01) | (np.arange(n) < 5) | ((np.arange(n) >= 10) & (np.arange(n) < 15))
    for name, x in zip(_NAMES[:6], jax.tree_util.tree_leaves(gn[0])):
        assert float(jnp.abs(x[culled]).max()) == 0.0, f"d/d{name} of culled Gaussians is not zero"
    # a single Gaussian, and a map with no visible Gaussian at all
    one = Gaussians(*(x[15:16] for x in (g.means, g.log_scales, g.quats, g.opacity_logits, g.colors, g.features)))
    _check_values(jax.jit(lambda g: _fused(g, jnp.eye(4), cam))(one), render_reference(one, jnp.eye(4), cam), "one")
    behind = eqx.tree_at(lambda x: x.means, g, g.means.at[:, 2].set(-1.0))
    o = R.render_with_capacity(behind, jnp.eye(4), cam, jnp.array([0.1, 0.2, 0.3]), capacity=1024)
    assert int(o.n_intersections) == 0 and float(o.alpha.max()) == 0.0
    np.testing.assert_allclose(np.asarray(o.color[2, 3]), [0.1, 0.2, 0.3], atol=1e-7)


def test_overflow_poisons_every_output():
    g, cam = random_gaussians(40, seed=1, d=2), small_camera()
    need = int(R.required_capacity(g, jnp.eye(4), cam))
    out = R.render_with_capacity(g, jnp.eye(4), cam, capacity=need // 2)
    assert bool(out.overflow) and int(out.n_intersections) == need
    assert all(bool(jnp.all(jnp.isnan(x))) for x in _outs(out))


def test_fused_calls_under_jit_and_grad(monkeypatch):
    """One native forward and one native backward per value_and_grad, one forward without grad:
    XLA custom calls (FFI) where this jax has them, else host callbacks."""
    g, cam = random_gaussians(30, seed=5, d=2), small_camera(20, 13)
    vg = jax.value_and_grad(lambda g, w: jnp.sum(R.render_with_capacity(g, w, cam, capacity=4096).color),
                            argnums=(0, 1))
    fwd_only = lambda g, w: R.render_with_capacity(g, w, cam, capacity=4096).color  # noqa: E731
    if native.uses_ffi():
        text = jax.jit(vg).lower(g, tilted_pose()).as_text()
        assert text.count("rosejax_render_fwd") == 1 and text.count("rosejax_render_bwd") == 1
        assert "callback" not in text
        text = jax.jit(fwd_only).lower(g, tilted_pose()).as_text()
        assert text.count("rosejax_render_fwd") == 1 and "rosejax_render_bwd" not in text
        return
    calls = {"fwd": 0, "bwd": 0}
    fwd, bwd = native.render_fwd_host, native.render_bwd_host

    def count(name, fn):
        def wrapped(*a, **k):
            calls[name] += 1
            return fn(*a, **k)
        return wrapped

    monkeypatch.setattr(native, "render_fwd_host", count("fwd", fwd))
    monkeypatch.setattr(native, "render_bwd_host", count("bwd", bwd))
    jax.block_until_ready(jax.jit(vg)(g, tilted_pose()))
    assert calls == {"fwd": 1, "bwd": 1}
    jax.block_until_ready(jax.jit(fwd_only)(g, tilted_pose()))
    assert calls == {"fwd": 2, "bwd": 1}


@pytest.mark.skipif(not native.uses_ffi(), reason=f"no FFI: {native.info().get('ffi_reason')}")
def test_ffi_and_host_callback_routes_agree_bit_for_bit(monkeypatch):
    """The XLA custom calls and the jax.pure_callback fallback run the same C code."""
    g, w2c, cam = random_gaussians(150, seed=13, d=4), tilted_pose(), small_camera()

    def run():
        f = lambda g, w: native.render_native(g, w, cam, 8192)  # noqa: E731  (a new trace each time)
        out = jax.jit(f)(g, w2c)
        grads = jax.jit(jax.grad(lambda g, w: sum(jnp.sum(x * (k + 1.0)) for k, x in enumerate(f(g, w)[:4])),
                                 argnums=(0, 1)))(g, w2c)
        count = jax.jit(lambda g, w: native.count_native(g, w, cam))(g, w2c)
        return jax.tree_util.tree_leaves((out, grads, count))

    with_ffi = run()
    monkeypatch.setattr(native, "_FFI", False)
    without = run()
    for a, b in zip(with_ffi, without):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _host_args(g, w2c, cam):
    arrays = tuple(np.asarray(getattr(g, f)) for f in native._FIELDS)
    return arrays + (np.asarray(w2c), np.asarray(native._intrinsics(cam)))


def test_deterministic_across_runs_threads_and_isas():
    """Bit for bit the same outputs and gradients on 1 and 2 threads, run after run, with or
    without the forward's projection handed to the backward; the kernel versions (baseline,
    AVX2, AVX-512) agree to rounding."""
    g, w2c = random_gaussians(500, seed=11, d=5, scale=(0.02, 0.3)), tilted_pose()
    cam = Camera(50.0, 50.0, 28.0, 20.0, 57, 41)
    args = _host_args(g, w2c, cam)
    kw = dict(width=cam.width, height=cam.height, capacity=CAP)
    r = np.random.default_rng(0)
    cts = (r.normal(size=(41, 57, 3)), r.normal(size=(41, 57)), r.normal(size=(41, 57, 5)), r.normal(size=(41, 57)))
    cts = tuple(c.astype(np.float32) for c in cts)
    supported, in_use = native.info()["isas_supported"], native.info()["isa"]
    results = {}
    try:
        for isa in supported:
            native.set_isa(isa)
            for threads in (1, 2, 1, 2):
                native.set_threads(threads)
                out = native.render_fwd_host(*args, residuals=True, **kw)
                color, depth, feat, t, ids, start, count, total, rec, depths = out
                grads = native.render_bwd_host(*args, ids, start, count, color, depth, feat, t, *cts, rec, depths, **kw)
                # without the forward's projection the backward recomputes it: the same gradients
                again = native.render_bwd_host(*args, ids, start, count, color, depth, feat, t, *cts, None, None, **kw)
                results.setdefault(isa, []).append(out[:7] + (np.asarray(total),) + tuple(grads) + tuple(again))
    finally:
        native.set_isa(in_use)
        native.set_threads(os.cpu_count() or 1)
    for isa, runs in results.items():
        for run in runs[1:]:
            for x, y in zip(run, runs[0]):
                np.testing.assert_array_equal(x, y, err_msg=isa)
    first = results[supported[-1]][0]
    for isa, runs in results.items():
        for k, (x, y) in enumerate(zip(runs[0][:4] + runs[0][8:16], first[:4] + first[8:16])):
            assert float(np.max(np.abs(x - y))) <= 1e-5 * max(float(np.max(np.abs(y))), 1.0), (isa, k)


def test_vmap_over_poses():
    g, cam = random_gaussians(50, seed=6, d=2), small_camera(20, 13)
    angles = jnp.array([0.0, 0.05, -0.08], jnp.float32)

    def pose(a):
        c, s = jnp.cos(a), jnp.sin(a)
        return jnp.array([[c, 0, s, 0.02], [0, 1, 0, 0.0], [-s, 0, c, 0.1], [0, 0, 0, 1.0]], jnp.float32)

    f = lambda a: R.render_with_capacity(g, pose(a), cam, capacity=4096).color  # noqa: E731
    batched = jax.jit(jax.vmap(f))(angles)
    for i, a in enumerate(angles):
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(render_reference(g, pose(a), cam)[0]),
                                   atol=VAL_TOL)
    gb = jax.jit(jax.vmap(jax.grad(lambda a: jnp.sum(f(a)))))(angles)
    gs = [jax.grad(lambda a: jnp.sum(render_reference(g, pose(a), cam)[0]))(a) for a in angles]
    np.testing.assert_allclose(np.asarray(gb), np.asarray(gs), rtol=1e-4, atol=1e-4)


def test_only_float32_non_empty_maps_take_the_fused_path():
    g, w2c, cam = random_gaussians(40, seed=8, d=2), tilted_pose(), small_camera(20, 13)
    assert native.render_native_applies(g, w2c, cam)
    assert not native.render_native_applies(random_gaussians(0), w2c, cam)
    with jax.enable_x64(True):
        g64 = jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x), jnp.float64), g)
        assert not native.render_native_applies(g64, w2c, cam)
        assert not native.render_native_applies(g, jnp.asarray(np.asarray(w2c), jnp.float64), cam)


_PURE_JAX_SCRIPT = r"""
import jax, jax.numpy as jnp, numpy as np
from rosejax import Camera
import rosejax.raster as R
from rosejax.raster import native
from rosejax.raster.reference import render_reference
from tests.helpers import random_gaussians, small_camera, tilted_pose
assert not native.available()
g, w2c, cam = random_gaussians(60, seed=3, d=2), tilted_pose(), small_camera()
def loss(f):
    def l(g, w2c, fx, cx):
        outs = f(g, w2c, Camera(fx, cam.fy, cx, cam.cy, cam.width, cam.height))
        return sum(jnp.sum(x * np.random.default_rng(7 + k).normal(size=x.shape).astype(np.float32))
                   for k, x in enumerate(outs))
    return l
fused = lambda g, w, c: (lambda o: (o.color, o.depth, o.features, o.alpha))(R.render_with_capacity(g, w, c, capacity=8192))
a, b = jax.jit(fused)(g, w2c, cam), render_reference(g, w2c, cam)
assert max(float(jnp.max(jnp.abs(x - y))) for x, y in zip(a, b)) < 1e-5
ga = jax.jit(jax.grad(loss(fused), argnums=(0, 1, 2, 3)))(g, w2c, cam.fx, cam.cx)
gb = jax.grad(loss(render_reference), argnums=(0, 1, 2, 3))(g, w2c, cam.fx, cam.cx)
for x, y in zip(jax.tree_util.tree_leaves(ga), jax.tree_util.tree_leaves(gb)):
    assert float(jnp.max(jnp.abs(x - y))) <= 1e-4 * float(jnp.max(jnp.abs(y))) + 1e-7
print("OK")
"""


def test_pure_jax_path_with_native_turned_off():
    """ROSEJAX_NATIVE=0: the JAX projection and compositing, values and gradients still exact."""
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env = dict(os.environ, ROSEJAX_NATIVE="0", JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    res = subprocess.run([sys.executable, "-c", _PURE_JAX_SCRIPT], env=env, cwd=root, timeout=600,
                         capture_output=True, text=True)
    assert res.returncode == 0 and "OK" in res.stdout, res.stdout[-2000:] + res.stderr[-4000:]
