"""The tiled renderer against the dense reference: values, gradients, edge cases, errors."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rosejax import Camera, Gaussians
from rosejax.errors import InputError
from rosejax.raster import native, render, render_with_capacity, required_capacity
from rosejax.raster.reference import render_reference
from tests.helpers import random_gaussians, small_camera, tilted_pose

TOL = 1e-4  # the issue allows 1e-3 per pixel; the renderers agree far more closely


def _compare(g, w2c, cam, background=None, tol=TOL):
    out = render(g, w2c, cam, background)
    ref = render_reference(g, w2c, cam, background)
    for name, a, b in zip(("color", "depth", "features", "alpha"), (out.color, out.depth, out.features, out.alpha), ref):
        assert a.shape == b.shape, name
        err = float(jnp.max(jnp.abs(a - b))) if a.size else 0.0
        assert err < tol, f"{name}: max abs error {err}"
    return out, ref


@pytest.mark.compiled
@pytest.mark.parametrize("seed", [0, 1])
def test_forward_matches_reference(seed):
    out, _ = _compare(random_gaussians(120, seed=seed), tilted_pose(), small_camera())
    assert float(out.alpha.max()) > 0.9  # the scene really covers pixels


@pytest.mark.compiled
def test_background_and_feature_widths():
    for d in (1, 64):
        _compare(random_gaussians(60, seed=3, d=d), jnp.eye(4), small_camera(), jnp.array([0.2, 0.5, 0.9]))


@pytest.mark.compiled
def test_many_layers_without_truncation():
    # 300 faint Gaussians stacked on one spot: far more than a chunk and the 128-per-tile caps
    # of inexact renderers; every one of them must be composited.
    n = 300
    r = np.random.default_rng(5)
    g = Gaussians(
        jnp.asarray(np.c_[r.normal(0, 0.02, (n, 2)), np.linspace(2, 3, n)], jnp.float32),
        jnp.full((n, 3), np.log(0.1), jnp.float32),
        jnp.tile(jnp.array([[1.0, 0, 0, 0]]), (n, 1)),
        jnp.full((n,), -4.0),  # opacity 0.018: transmittance stays above the floor
        jnp.asarray(r.uniform(size=(n, 3)), jnp.float32),
        jnp.asarray(r.normal(size=(n, 2)), jnp.float32),
    )
    out, _ = _compare(g, jnp.eye(4), small_camera(32, 32))
    assert 0.9 < float(out.alpha.max()) < 0.9999


def test_saturation_stops_at_transmittance_floor():
    # identical Gaussians stacked at one depth: each has the same alpha a at a pixel, so the
    # pixel composites exactly the k layers with (1 - a)^k >= 1e-4 and then stops
    n = 12
    g = Gaussians(
        jnp.tile(jnp.array([[0.0, 0.0, 2.0]]), (n, 1)),
        jnp.full((n, 3), np.log(0.5), jnp.float32),
        jnp.tile(jnp.array([[1.0, 0, 0, 0]]), (n, 1)),
        jnp.full((n,), float(np.log(0.95 / 0.05))),
        jnp.tile(jnp.array([[1.0, 0.0, 0.0]]), (n, 1)),
        jnp.ones((n, 1)),
    )
    cam = small_camera(20, 13)
    single = float(render(Gaussians(*(x[:1] for x in (g.means, g.log_scales, g.quats, g.opacity_logits, g.colors, g.features))), jnp.eye(4), cam).alpha[6, 10])
    k = int(np.floor(np.log(1e-4) / np.log1p(-single)))
    assert k == 3  # 0.05^3 = 1.25e-4 passes the floor, a fourth layer would not
    out, _ = _compare(g, jnp.eye(4), cam)
    assert abs(float(out.alpha[6, 10]) - (1 - (1 - single) ** k)) < 1e-6


@pytest.mark.compiled
def test_edge_cases():
    cam = small_camera()
    # zero Gaussians
    empty = random_gaussians(0)
    out = render(empty, jnp.eye(4), cam, jnp.array([0.1, 0.2, 0.3]))
    assert out.color.shape == (21, 33, 3) and float(out.alpha.max()) == 0.0
    np.testing.assert_allclose(np.asarray(out.color[3, 4]), [0.1, 0.2, 0.3], atol=1e-7)
    # all behind the camera (and on the near plane)
    g = random_gaussians(30, depth=(-3.0, 0.01))
    out = render(g, jnp.eye(4), cam)
    assert float(jnp.abs(out.color).max()) == 0.0 and int(out.n_intersections) == 0
    # far outside the image
    g = eqx.tree_at(lambda x: x.means, random_gaussians(30), random_gaussians(30).means + jnp.array([50.0, 0, 0]))
    out = render(g, jnp.eye(4), cam)
    assert float(out.alpha.max()) == 0.0
    # near-zero scales: only the 0.3 px^2 dilation remains
    g = eqx.tree_at(lambda x: x.log_scales, random_gaussians(30), jnp.full((30, 3), -30.0))
    _compare(g, jnp.eye(4), cam)
    # one Gaussian covering the whole image
    g = Gaussians(jnp.array([[0.0, 0.0, 2.0]]), jnp.full((1, 3), np.log(3.0)), jnp.array([[1.0, 0, 0, 0]]),
                  jnp.array([2.0]), jnp.array([[0.3, 0.6, 0.9]]), jnp.ones((1, 3)))
    out, _ = _compare(g, jnp.eye(4), cam)
    assert float(out.alpha.min()) > 0.8


def _weights(shape, k):
    # numpy, so that float32 and float64 (x64) runs weight the outputs identically
    return np.random.default_rng(100 + k).normal(size=shape)


def _loss(render_fn, g, w2c, cam):
    out = render_fn(g, w2c, cam)
    outs = out if isinstance(out, tuple) else (out.color, out.depth, out.features, out.alpha)
    return sum(jnp.sum(x * _weights(x.shape, k).astype(x.dtype)) for k, x in enumerate(outs))


def _fast(bg):
    return lambda g, w2c, cam: render(g, w2c, cam, bg, capacity=4096, check=False)


@pytest.mark.compiled
def test_gradients_match_reference():
    g, w2c, cam = random_gaussians(80, seed=2, d=3), tilted_pose(), small_camera()
    bg = jnp.array([0.3, 0.1, 0.7])
    gf = jax.grad(lambda *a: _loss(_fast(bg), *a), argnums=(0, 1, 2))(g, w2c, cam)
    gr = jax.grad(lambda *a: _loss(lambda g, w, c: render_reference(g, w, c, bg), *a), argnums=(0, 1, 2))(g, w2c, cam)
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(gf), jax.tree_util.tree_leaves(gr)):
        scale = float(jnp.max(jnp.abs(b))) + 1e-6
        err = float(jnp.max(jnp.abs(a - b)))
        assert err <= 2e-5 * scale + 1e-6, f"{jax.tree_util.keystr(path)}: {err} vs scale {scale}"


@pytest.mark.compiled
def test_gradients_match_finite_differences():
    """Directional derivatives of the float32 renderer against central differences of the
    float64 reference, for every Gaussian field, the pose and the intrinsics."""
    g, w2c, cam = random_gaussians(40, seed=4, d=2), tilted_pose(), small_camera()
    gf = jax.grad(lambda *a: _loss(_fast(None), *a), argnums=(0, 1, 2))(g, w2c, cam)
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        to64 = lambda t: jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x), jnp.float64), t)  # noqa: E731
        g64, w64 = to64(g), to64(w2c)
        c64 = Camera(*(np.float64(getattr(cam, k)) for k in ("fx", "fy", "cx", "cy")), cam.width, cam.height)
        c64 = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), c64)
        primal = (g64, w64, c64)
        leaves, treedef = jax.tree_util.tree_flatten(primal)
        grads = jax.tree_util.tree_leaves(gf)
        f = lambda p: _loss(render_reference, *p)  # noqa: E731
        eps = 1e-6
        for i, (x, gx) in enumerate(zip(leaves, grads)):
            v = rng.normal(size=x.shape)
            if i == len(jax.tree_util.tree_leaves(g64)):  # world_to_camera: keep the last row fixed
                v[3] = 0
            plus = [l + eps * v if j == i else l for j, l in enumerate(leaves)]
            minus = [l - eps * v if j == i else l for j, l in enumerate(leaves)]
            fd = (f(jax.tree_util.tree_unflatten(treedef, plus)) - f(jax.tree_util.tree_unflatten(treedef, minus))) / (2 * eps)
            an = float(np.sum(np.asarray(gx, np.float64) * v))
            assert abs(an - float(fd)) <= 1e-3 * max(abs(float(fd)), 1.0), f"leaf {i}: analytic {an} vs fd {float(fd)}"


def test_capacity_overflow_is_never_silent():
    g, cam = random_gaussians(12), small_camera(20, 13)
    need = int(required_capacity(g, jnp.eye(4), cam))
    assert need > 2
    out = render_with_capacity(g, jnp.eye(4), cam, capacity=2)
    assert bool(out.overflow) and bool(jnp.all(jnp.isnan(out.color)))
    ok = render_with_capacity(g, jnp.eye(4), cam, capacity=need)
    assert not bool(ok.overflow) and bool(jnp.all(jnp.isfinite(ok.color)))


def test_bad_inputs_raise_clear_errors():
    g, cam = random_gaussians(5), small_camera()
    with pytest.raises(InputError, match="world_to_camera has shape"):
        render(g, jnp.eye(3), cam)
    with pytest.raises(InputError, match="Gaussians.colors has shape"):
        render(eqx.tree_at(lambda x: x.colors, g, jnp.zeros((5, 4))), jnp.eye(4), cam)
    with pytest.raises(InputError, match="camera.fx"):
        render(g, jnp.eye(4), Camera(-1.0, 10.0, 5.0, 5.0, 10, 10))
    with pytest.raises(InputError, match="NaN"):
        render(eqx.tree_at(lambda x: x.means, g, g.means.at[0, 0].set(jnp.nan)), jnp.eye(4), cam)
    with pytest.raises(InputError, match="world_to_camera contains NaN"):
        render(g, jnp.eye(4).at[0, 3].set(jnp.nan), cam)


@pytest.mark.compiled
def test_compiled_render_and_grad_inside_jit():
    g, w2c, cam = random_gaussians(150, seed=9, d=16), tilted_pose(), Camera(60.0, 60.0, 31.5, 23.5, 64, 48)
    cap = 8192
    assert int(required_capacity(g, w2c, cam)) <= cap

    @jax.jit
    def step(g):
        loss, grads = jax.value_and_grad(lambda g: jnp.mean(render_with_capacity(g, w2c, cam, capacity=cap).color))(g)
        return loss, grads

    loss, grads = step(g)
    ref = jnp.mean(render_reference(g, w2c, cam)[0])
    assert abs(float(loss) - float(ref)) < 1e-5
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(grads))


def test_small_scene_matches_reference_eagerly():
    """The same comparison with jit disabled, so the Python-level logic runs op by op."""
    _compare(random_gaussians(12, seed=11, d=2), tilted_pose(), small_camera(20, 13), jnp.array([0.0, 1.0, 0.5]))


@pytest.mark.compiled
def test_host_and_xla_binning_agree():
    """The numpy binning used on the CPU and the XLA binning used elsewhere give identical lists."""
    from rosejax.raster.project import footprint_extent, project
    from rosejax.raster.rasterize import bin_gaussians_host, bin_gaussians_xla

    g, cam = random_gaussians(300, seed=12, scale=(0.01, 0.3)), small_camera(70, 45)
    p = project(g, tilted_pose(), cam)
    ext = footprint_extent(p)
    need = int(required_capacity(g, tilted_pose(), cam))
    for cap in (need, need + 100, need // 2):  # exact, roomy, and overflowing buffers
        a = jax.jit(lambda p, e: bin_gaussians_host(p.means2d, p.depths, e, p.visible, 70, 45, cap))(p, ext)
        b = jax.jit(lambda p, e: bin_gaussians_xla(p.means2d, p.depths, e, p.visible, 70, 45, cap))(p, ext)
        assert int(a.n_intersections) == int(b.n_intersections) == need
        if cap >= need:
            for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
                np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _bins_equal(a, b, what):
    for name, x, y in zip(("gaussian_ids", "tile_start", "tile_count", "n_intersections"),
                          jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=f"{what}: {name}")


def _three_binnings(means2d, depths, ext, visible, w, h, cap):
    from rosejax.raster.rasterize import bin_gaussians_host, bin_gaussians_xla

    args = (means2d, depths, ext, visible)
    return tuple(jax.jit(lambda *a, f=f: f(*a, w, h, cap))(*args)
                 for f in (native.bin_native, bin_gaussians_host, bin_gaussians_xla))


needs_native = pytest.mark.skipif(not native.available(), reason=f"native library: {native.info().get('reason')}")


@needs_native
@pytest.mark.compiled
def test_native_binning_matches_numpy_and_xla():
    """The C binning gives the numpy and XLA binnings' lists exactly, overflowing buffers included
    (the same front-most slots are kept)."""
    from rosejax.raster.project import footprint_extent, project

    g, cam = random_gaussians(300, seed=12, scale=(0.01, 0.3)), small_camera(70, 45)
    p = project(g, tilted_pose(), cam)
    ext = footprint_extent(p)
    need = int(required_capacity(g, tilted_pose(), cam))
    for cap in (need, need + 100, need // 2, 1, 0):
        c, host, xla = _three_binnings(p.means2d, p.depths, ext, p.visible, 70, 45, cap)
        assert int(c.n_intersections) == need
        _bins_equal(c, host, f"C vs numpy, capacity {cap}")
        _bins_equal(c, xla, f"C vs XLA, capacity {cap}")


@needs_native
@pytest.mark.compiled
def test_native_binning_ties_and_special_depths():
    """Depth ties keep the Gaussian index order; -0.0 equals 0.0; NaNs sort last; invisible and
    off-image Gaussians are not listed."""
    r = np.random.default_rng(3)
    n, w, h = 64, 37, 29
    means2d = jnp.asarray(np.c_[r.uniform(-10, w + 10, n), r.uniform(-10, h + 10, n)], jnp.float32)
    ext = jnp.asarray(r.uniform(0.5, 12.0, (n, 2)), jnp.float32)
    depths = np.round(r.uniform(-1, 3, n), 0).astype(np.float32)  # many exact ties
    depths[:6] = [0.0, -0.0, np.nan, -np.nan, np.inf, -np.inf]
    depths[10:14] = [-0.0, 0.0, np.nan, 0.0]
    visible = jnp.asarray(r.uniform(size=n) > 0.15)
    need = None
    for cap in (4096, 60):
        c, host, xla = _three_binnings(means2d, jnp.asarray(depths), ext, visible, w, h, cap)
        need = int(host.n_intersections)
        _bins_equal(c, host, f"C vs numpy, capacity {cap}")
        _bins_equal(c, xla, f"C vs XLA, capacity {cap}")
    assert need > 60  # the second capacity really overflowed


@needs_native
def test_native_binning_thread_count_and_render_path(monkeypatch):
    """Same lists on 1, 2 and 3 threads (the per-thread counting sort), and render uses it (inside
    the fused native render on the CPU, which runs the same C binning)."""
    from rosejax.raster.rasterize import bin_reference

    r = np.random.default_rng(4)
    n, ntx, nty = 500, 9, 7
    x0 = r.integers(0, ntx, n).astype(np.int32)
    y0 = r.integers(0, nty, n).astype(np.int32)
    wd = np.minimum(r.integers(0, 5, n), ntx - x0).astype(np.int32)
    ht = np.minimum(r.integers(0, 4, n), nty - y0).astype(np.int32)
    depths = np.round(r.uniform(1, 2, n), 2).astype(np.float32)
    need = int(np.sum(wd.astype(np.int64) * ht))
    for cap in (need, need // 3):
        ref = bin_reference(x0, y0, wd, ht, depths, ntx, ntx * nty, cap)
        for threads in (1, 2, 3):
            out = native.bin_host(x0, y0, wd, ht, depths, ntx=ntx, n_tiles=ntx * nty, capacity=cap, threads=threads)
            for x, y in zip(out, ref):
                np.testing.assert_array_equal(x, y, err_msg=f"threads {threads}, capacity {cap}")
    g, cam = random_gaussians(12, seed=11, d=2), small_camera(20, 13)
    if native.uses_ffi():  # an XLA custom call: look for it in the compiled program
        text = jax.jit(lambda g: render(g, tilted_pose(), cam, capacity=1024, check=False).color).lower(g).as_text()
        assert "rosejax_render_fwd" in text
        return
    calls = []
    real = native.render_fwd_host
    monkeypatch.setattr(native, "render_fwd_host", lambda *a, **k: calls.append(1) or real(*a, **k))
    render(g, tilted_pose(), cam, check=False)
    assert calls
