"""The keyframe bundle adjustment (rosejax.backend.ba) on optimistix: recovery of known poses,
agreement with a slow reference solver, and stability of its minimum under float noise."""

import numpy as np
import pytest

from rosejax.backend import ba
from rosejax.backend.tracks import Star
from rosejax.geometry import epipolar

W, H = 320, 240


def _rot(axis, deg):
    import cv2

    a = np.asarray(axis, np.float64)
    return cv2.Rodrigues(a / np.linalg.norm(a) * np.radians(deg))[0]


def _project(K, T, X):
    x = X @ T[:3, :3].T + T[:3, 3]
    p = x @ K.T
    return p[:, :2] / p[:, 2:3], x[:, 2]


def synthetic_keyframes(n_frames=6, span=2, n_points=80, noise_px=0.0, outliers=0.0, seed=0):
    """A camera moving sideways past a box of points; stars: keyframe i -> the next ``span``.
    -> (stars, K, true w2c (F, 4, 4))."""
    rng = np.random.default_rng(seed)
    K = epipolar.intrinsics(260.0, W, H)
    w2c = np.tile(np.eye(4), (n_frames, 1, 1))
    for k in range(n_frames):
        R = _rot([0.2, 1.0, 0.1], 2.0 * k)
        c = np.array([0.25 * k, 0.03 * k, 0.02 * k ** 1.2])
        w2c[k, :3, :3], w2c[k, :3, 3] = R, -R @ c
    stars = []
    for a in range(n_frames - 1):
        views = tuple(range(a + 1, min(n_frames, a + span + 1)))
        # points in front of the reference camera, 2..5 units away
        pix = np.c_[rng.uniform(10, W - 10, n_points), rng.uniform(10, H - 10, n_points)]
        z = rng.uniform(2.0, 5.0, n_points)
        xc = np.c_[(pix - K[:2, 2]) / K[0, 0], np.ones(n_points)] * z[:, None]
        Ra, ta = w2c[a, :3, :3], w2c[a, :3, 3]
        X = (xc - ta) @ Ra
        pts, _ = _project(K, w2c[a], X)
        obs, mask = [], []
        for b in views:
            p, zb = _project(K, w2c[b], X)
            p = p + rng.normal(0, noise_px, p.shape) if noise_px else p
            if outliers:
                bad = rng.random(n_points) < outliers
                p[bad] += rng.uniform(-15, 15, (bad.sum(), 2))
            obs.append(p)
            mask.append((zb > 0) & (p[:, 0] > 0) & (p[:, 0] < W) & (p[:, 1] > 0) & (p[:, 1] < H))
        stars.append(Star(a, views, pts, np.stack(obs), np.stack(mask), np.zeros((len(views), 3, 3))))
    return stars, K, w2c


def _perturbed_start(w2c, sigma_t=0.02, sigma_deg=0.5, seed=1):
    rng = np.random.default_rng(seed)
    out = w2c.copy()
    for k in range(1, len(w2c)):
        out[k, :3, :3] = _rot(rng.normal(size=3), sigma_deg) @ out[k, :3, :3]
        out[k, :3, 3] += rng.normal(0, sigma_t, 3)
    return out


def _centres(w2c):
    return -np.einsum("kji,kj->ki", w2c[:, :3, :3], w2c[:, :3, 3])


def _frames(n):
    return list(range(n))


def test_robust_residuals_square_to_soft_l1():
    import jax.numpy as jnp

    r = np.array([[0.0, 0.0], [0.3, -0.2], [2.0, 1.0], [-15.0, 4.0]])
    s = (r ** 2).sum(-1)
    rho = 2.0 * (np.sqrt(1.0 + s) - 1.0)
    np.testing.assert_allclose((np.asarray(ba.robust_residuals(jnp.asarray(r), 1.0)) ** 2).sum(-1), rho, rtol=1e-6)


@pytest.mark.compiled
def test_bundle_adjustment_recovers_known_poses():
    stars, K, truth = synthetic_keyframes()
    start = _perturbed_start(truth)
    w2c, _, rms, n_obs = ba.bundle_adjust_poses(stars, _frames(len(truth)), start, K)
    assert rms < 1e-4 and n_obs > 400
    # gauge: first pose held, scale from one coordinate of the start -> compare up to scale
    c_est, c_true = _centres(w2c), _centres(truth)
    s = np.linalg.norm(c_true[-1] - c_true[0]) / np.linalg.norm(c_est[-1] - c_est[0])
    np.testing.assert_allclose(c_est * s, c_true, atol=1e-5)
    np.testing.assert_allclose(w2c[:, :3, :3], truth[:, :3, :3], atol=1e-6)


def _solve_problem(stars, K, start):
    """The padded problem of bundle_adjust_poses and ba.solve on it without the trim."""
    import jax
    import jax.numpy as jnp

    caught = {}
    run = ba._run

    def spy(prob, pp, x0, *args):
        caught["p"] = (prob, pp, x0)
        return run(prob, pp, x0, *args)

    ba._run = spy
    try:
        ba.bundle_adjust_poses(stars, _frames(len(start)), start, K, max_steps=1)
    finally:
        ba._run = run
    prob_np, pp, x0 = caught["p"]
    with jax.enable_x64(True):
        f64 = lambda a: jnp.asarray(a, jnp.float64)  # noqa: E731
        prob = ba.BaProblem(f64(prob_np.pts), f64(prob_np.obs), jnp.asarray(prob_np.mask),
                            jnp.asarray(prob_np.ref_node, jnp.int32), jnp.asarray(prob_np.view_nodes, jnp.int32),
                            f64(prob_np.R0), f64(prob_np.t0), jnp.asarray(prob_np.free), f64(pp))
        res = ba.solve(f64(x0), prob, outlier_px=1e9, sigma=False)
        return prob, np.asarray(x0), np.asarray(res.x)


@pytest.mark.compiled
def test_optimistix_solution_matches_scipy_least_squares():
    import jax
    import jax.numpy as jnp
    import scipy.optimize

    stars, K, truth = synthetic_keyframes(n_frames=4, n_points=40, noise_px=0.5, outliers=0.05, seed=3)
    prob, x0, x = _solve_problem(stars, K, _perturbed_start(truth, seed=4))
    free = np.flatnonzero(np.asarray(prob.free))
    with jax.enable_x64(True):
        def fun(xf):
            full = jnp.asarray(x0).at[free].set(xf)
            return ba.robust_residuals(ba.residuals(full, prob), 1.0).reshape(-1)

        fun_j, jac_j = jax.jit(fun), jax.jit(jax.jacfwd(fun))
        ref = scipy.optimize.least_squares(lambda v: np.asarray(fun_j(v)), x0[free], jac=lambda v: np.asarray(jac_j(v)),
                                           method="trf", x_scale="jac", ftol=1e-15, xtol=1e-15, gtol=1e-15)
        cost = lambda v: float(np.sum(np.asarray(fun_j(v)) ** 2))  # noqa: E731
        assert cost(x[free]) <= cost(ref.x) * (1 + 1e-9)
    np.testing.assert_allclose(x[free], ref.x, atol=1e-6 * max(1.0, np.abs(ref.x).max()))


@pytest.mark.compiled
def test_chunked_normal_equations_equal_the_dense_jacobian():
    """The per-star blocks, formed in chunks of stars, assemble to J^T W J and J^T W r of the
    whole problem's dense Jacobian (the slow reference)."""
    import jax
    import jax.numpy as jnp

    n_frames = ba.BA_STAR_CHUNK + 7  # more stars than one chunk holds
    stars, K, truth = synthetic_keyframes(n_frames=n_frames, n_points=30, noise_px=0.5, outliers=0.05, seed=8)
    prob, x0, _ = _solve_problem(stars, K, _perturbed_start(truth, seed=9))
    assert prob.pts.shape[0] > ba.BA_STAR_CHUNK
    with jax.enable_x64(True):
        x = jnp.asarray(x0) + 1e-3 * jnp.asarray(np.random.default_rng(10).standard_normal(x0.shape))
        c = jnp.asarray(1.0, jnp.float64)
        cost, H, g = ba._ne_jit(x, prob, prob.mask, c)
        r = ba.residuals(x, prob).reshape(-1)
        J = jax.jacfwd(lambda v: ba.residuals(v, prob).reshape(-1))(x)
        r2 = np.sum(np.asarray(r).reshape(-1, 2) ** 2, 1)
        w = np.repeat(1.0 / np.sqrt(1.0 + r2), 2)
        J, r = np.asarray(J), np.asarray(r)
        np.testing.assert_allclose(np.asarray(H), J.T @ (w[:, None] * J), rtol=1e-9, atol=1e-9 * np.abs(H).max())
        np.testing.assert_allclose(np.asarray(g), J.T @ (w * r), rtol=1e-9, atol=1e-9 * np.abs(g).max())
        np.testing.assert_allclose(float(cost), np.sum(2.0 * (np.sqrt(1.0 + r2) - 1.0)), rtol=1e-12)


@pytest.mark.compiled
def test_minimum_moves_continuously_with_float_noise():
    import dataclasses

    stars, K, truth = synthetic_keyframes(n_frames=6, noise_px=0.3, outliers=0.03, seed=5)
    start = _perturbed_start(truth, seed=6)
    frames = _frames(len(truth))
    w_a, *_ = ba.bundle_adjust_poses(stars, frames, start, K)
    rng = np.random.default_rng(7)
    noisy = [dataclasses.replace(s, obs=s.obs * (1 + 1e-7 * rng.standard_normal(s.obs.shape))) for s in stars]
    w_b, *_ = ba.bundle_adjust_poses(noisy, frames, start * (1 + 1e-7 * rng.standard_normal(start.shape)), K)
    c_a, c_b = _centres(w_a), _centres(w_b)
    extent = np.linalg.norm(c_a - c_a[0], axis=1).max()
    assert np.abs(c_a - c_b).max() / extent < 1e-4
    assert np.abs(w_a[:, :3, :3] - w_b[:, :3, :3]).max() < 1e-4


@pytest.mark.parametrize("s_true", [0.37, 0.0])
def test_view_scale_finds_the_baseline_where_the_depth_ratio_is_noise(s_true):
    """A star's view gets the baseline that reprojects the first view's structure best, also
    when the two-view depth ratio is garbage (70 first-view baselines, as a view of a camera at
    rest gave on M3DGR) and when the view did not move at all."""
    rng = np.random.default_rng(5)
    K = epipolar.intrinsics(260.0, W, H)
    pp = (K[0, 2], K[1, 2])
    X = np.c_[rng.uniform(-1.5, 1.5, (120, 2)), rng.uniform(2.0, 5.0, 120)]  # reference camera frame
    pts, _ = _project(K, np.eye(4), X)
    rho0 = 1.0 / X[:, 2]  # inverse depth along the ray in units of the first view's (unit) baseline
    R = _rot([0.1, 1.0, 0.0], 3.0)
    t = np.array([0.6, 0.1, 0.79]) / np.linalg.norm([0.6, 0.1, 0.79])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, s_true * t
    obs, _ = _project(K, T, X)
    obs = obs + rng.normal(0, 0.2, obs.shape)
    s = ba.view_scale(K[0, 0], pp, pts, obs, R, t, rho0, ratio=70.0)
    if s_true > 0:
        assert abs(s / s_true - 1) < 0.02
    else:
        assert s < 2e-3
