"""Geometric front end: flow check, Sampson distance, warping, focal self-calibration, two-view
initialisation. Synthetic scenes have exact answers; one test runs on real TUM teddy frames."""

from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rosejax.backend import tracks
from rosejax.errors import InputError
from rosejax.frontend import flow
from rosejax.geometry import epipolar, warp
from rosejax.init import focal, triangulate, twoview

TEDDY = Path(__file__).resolve().parents[3] / "shared" / "data" / "tum_fr3_teddy"


def f32(a):
    return jnp.asarray(a, jnp.float32)


# --- synthetic scenes ------------------------------------------------------------------------


def rot(axis, deg):
    """Rotation matrix about a unit axis."""
    return cv2.Rodrigues(np.asarray(axis, np.float64) / np.linalg.norm(axis) * np.deg2rad(deg))[0]


def rigid(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def smooth_depth(h, w, seed=0):
    """A positive, smoothly varying depth map in [1.5, 4] (a tilted plane plus bumps)."""
    r = np.random.default_rng(seed)
    v, u = np.mgrid[0:h, 0:w] / max(h, w)
    bumps = sum(r.uniform(0.1, 0.4) * np.sin(r.uniform(2, 6) * u + r.uniform(0, 6))
                * np.cos(r.uniform(2, 6) * v) for _ in range(3))
    return (2.5 + 0.8 * u - 0.4 * v + bumps).astype(np.float32)


def scene_points(n, seed=0):
    """Random 3D points in front of camera 0 (depth 2-6 m, spread to fill a ~60 deg view)."""
    r = np.random.default_rng(seed)
    z = r.uniform(2.0, 6.0, n)
    return np.c_[r.uniform(-0.55, 0.55, n) * z, r.uniform(-0.4, 0.4, n) * z, z]


def project(K, T, X):
    x = X @ T[:3, :3].T + T[:3, 3]
    p = x @ K.T
    return p[:, :2] / p[:, 2:3], x[:, 2]


# --- flow ------------------------------------------------------------------------------------


def test_fb_check_on_a_shifted_texture():
    r = np.random.default_rng(0)
    tex = cv2.GaussianBlur((r.uniform(0, 255, (140, 170))).astype(np.uint8), (0, 0), 2.0)
    a, b = tex[10:106, 10:138], tex[8:104, 7:135]  # a(p) = b(p + (3, 2)): flow (3, 2)
    res = flow.flow_with_check(a, b)
    inner = (slice(16, -16), slice(16, -16))
    assert np.allclose(np.median(res.flow[inner].reshape(-1, 2), axis=0), [3.0, 2.0], atol=0.1)
    assert res.valid[inner].mean() > 0.95
    assert np.all((res.confidence >= 0) & (res.confidence <= 1))
    # pixels whose forward target leaves image 1 are invalid (the last 3 columns move out)
    assert not res.valid[:, -3:].any() and np.isinf(res.fb_error[:, -3:]).all()


def test_fb_error_flags_inconsistent_flow():
    fw = np.zeros((20, 30, 2), np.float32)
    bw = np.zeros_like(fw)
    fw[5:10, 5:10] = (2.0, 0.0)  # forward says "moved", backward says "still"
    err = flow.fb_error(fw, bw)
    assert np.allclose(err[5:10, 5:10], 2.0) and np.allclose(err[12:, 12:], 0.0)
    valid, conf = flow.fb_confidence(err, 1.0)
    assert not valid[5:10, 5:10].any() and valid[12:, 12:].all() and np.allclose(conf[12:, 12:], 1)


def test_fb_error_does_not_depend_on_the_arrays_memory_alignment():
    # OpenCV's IPP magnitude rounded the last bit by the output's alignment (the heap's state):
    # whole runs diverged between two processes from that one bit
    rng = np.random.default_rng(0)
    fw, bw = (rng.normal(scale=3, size=(48, 64, 2)).astype(np.float32) for _ in range(2))

    def placed(a, off):  # a copy of a starting `off` floats past a 64-byte boundary
        buf = np.empty(a.size + 32, np.float32)
        base = (-buf.ctypes.data // 4) % 16
        view = buf[base + off: base + off + a.size].reshape(a.shape)
        view[...] = a
        return view

    ref = flow.fb_error(fw, bw)
    for off in range(16):
        np.testing.assert_array_equal(flow.fb_error(placed(fw, off), placed(bw, off)), ref)
    back = flow.sample_bilinear(bw, flow.pixel_grid(48, 64) + fw) + fw
    inside = np.isfinite(ref)
    np.testing.assert_allclose(ref[inside], np.linalg.norm(back, axis=-1)[inside], rtol=1e-6)


def test_compose_flows_matches_its_reference_and_adds_translations():
    r = np.random.default_rng(1)
    smooth = lambda: cv2.GaussianBlur(r.normal(0, 4, (30, 40, 2)).astype(np.float32), (0, 0), 4.0)
    a, b = smooth(), smooth()
    fast, inside = flow.compose_flows(a, b)
    np.testing.assert_allclose(fast, flow.compose_flows_reference(a, b), atol=0.02)  # cv2's 1/32 px weights
    # constant flows add; targets leaving the middle image are flagged
    c, inside = flow.compose_flows(np.full((30, 40, 2), (3.0, -2.0), np.float32), np.full((30, 40, 2), (1.0, 5.0), np.float32))
    assert np.allclose(c, (4.0, 3.0))
    assert not inside[:, -3:].any() and not inside[:2].any() and inside[2:, :-3].all()


def test_chained_flow_follows_a_periodic_texture_that_the_direct_flow_aliases():
    # a plaid of period 5 px on a patch moving 4 px per frame over a static random background: the
    # direct flow three and four frames back takes the plaid for the background, the chain does not
    r = np.random.default_rng(0)
    bg = cv2.GaussianBlur(r.uniform(0, 255, (160, 240)).astype(np.uint8), (0, 0), 1.5)
    v, u = np.mgrid[0:60, 0:80]
    plaid = (127 + 60 * np.sin(2 * np.pi * u / 5) + 40 * np.sin(2 * np.pi * v / 5 + 1)).astype(np.uint8)

    def frame(k):
        im = bg.copy()
        im[50:110, 60 + 4 * k:140 + 4 * k] = plaid
        return np.dstack([im] * 3)

    ims = [frame(k) for k in range(5)]
    dis = flow.make_dis("medium")
    steps = [flow.flow_with_check(ims[k], ims[k - 1], "medium", dis=dis) for k in range(4, 0, -1)]
    inner = (slice(55, 105), slice(81, 151))  # on the patch in frame 4, away from its border
    chained = steps[0]
    for n in range(2, 5):
        chained = flow.chain_flows(chained, steps[n - 1])
        direct = flow.flow_with_check(ims[4], ims[4 - n], "medium", dis=dis)
        assert np.median(np.abs(chained.flow[inner][..., 0] + 4 * n)) < 0.1
        assert np.median(np.abs(chained.flow[inner][..., 1])) < 0.1
        assert chained.valid[inner].mean() > 0.95
        if n >= 3:
            assert np.median(np.abs(direct.flow[inner][..., 0] + 4 * n)) > 5  # aliased
    # the background is static in every link
    assert np.median(np.abs(chained.flow[:40])) < 0.1 and chained.valid[:40].mean() > 0.9


def test_bad_inputs_raise_input_error():
    with pytest.raises(InputError):
        flow.make_dis("slow")
    with pytest.raises(InputError):
        flow.dense_flow(np.zeros((10, 10), np.float32), np.zeros((10, 10), np.float32))
    with pytest.raises(InputError):
        epipolar.fit_fundamental(np.zeros((5, 2)), np.zeros((5, 2)))


# --- Sampson distance ------------------------------------------------------------------------


def random_F(seed=0):
    r = np.random.default_rng(seed)
    u, _, vt = np.linalg.svd(r.normal(size=(3, 3)))
    return u @ np.diag([1.0, 0.7, 0.0]) @ vt


def test_sampson_matches_reference_and_opencv():
    r = np.random.default_rng(1)
    F = random_F(1)
    p1 = r.uniform(0, 64, (7, 2))
    p2 = p1 + r.normal(0, 3, (7, 2))
    ref = epipolar.sampson_distance_reference(F, p1, p2)
    got = np.asarray(epipolar.sampson_distance(f32(F), f32(p1), f32(p2)))
    ocv = [cv2.sampsonDistance(np.r_[a, 1.0], np.r_[b, 1.0], F) for a, b in zip(p1, p2)]
    np.testing.assert_allclose(got, ref, rtol=2e-3, atol=1e-4)
    np.testing.assert_allclose(ref, ocv, rtol=1e-9)
    # scale invariance in F
    again = epipolar.sampson_distance(f32(-3.0 * F), f32(p1), f32(p2))
    np.testing.assert_allclose(np.asarray(again), got, rtol=1e-4, atol=1e-5)


def test_sampson_map_is_the_pointwise_distance_on_the_grid():
    r = np.random.default_rng(2)
    F = random_F(2)
    fl = r.normal(0, 2, (4, 5, 2)).astype(np.float32)
    dense = np.asarray(epipolar.sampson_map(jnp.asarray(F, jnp.float32), jnp.asarray(fl)))
    v, u = np.mgrid[0:4, 0:5]
    grid = np.stack([u, v], -1).reshape(-1, 2).astype(np.float64)
    ref = epipolar.sampson_distance_reference(F, grid, grid + fl.reshape(-1, 2))
    assert dense.shape == (4, 5)
    np.testing.assert_allclose(dense.ravel(), ref, rtol=2e-3, atol=1e-4)


@pytest.mark.compiled
def test_sampson_map_separates_static_and_moving_pixels():
    """Flow induced by camera motion has ~0 Sampson distance to the true F; a moving blob not."""
    h, w = 48, 64
    K = epipolar.intrinsics(60.0, w, h)
    T = rigid(rot([0.2, 1, 0], 4.0), [0.3, 0.05, 0.02])
    depth = smooth_depth(h, w)
    uv = jax.jit(warp.warp_depth, static_argnames="size_j")(
        jnp.asarray(depth), jnp.asarray(K, jnp.float32), jnp.asarray(K, jnp.float32),
        jnp.asarray(T, jnp.float32), (w, h)).coords
    fl = np.asarray(uv) - np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1)
    fl[10:20, 10:20] += (0.0, 3.0)  # an object moving down, off the epipolar lines
    F = epipolar.fundamental_from_pose(K, K, T[:3, :3], T[:3, 3])
    d = np.asarray(jax.jit(epipolar.sampson_map)(f32(F), f32(fl)))
    moving = np.zeros((h, w), bool)
    moving[10:20, 10:20] = True
    assert np.percentile(d[~moving], 99) < 1e-3
    assert np.median(d[moving]) > 0.5


def test_ransac_fundamental_on_flow_is_deterministic():
    K = epipolar.intrinsics(300.0, 320, 240)
    T = rigid(rot([0.1, 1, 0.05], 5.0), [0.4, 0.05, 0.1])
    X = scene_points(400, seed=3)
    p0, _ = project(K, np.eye(4), X)
    p1, _ = project(K, T, X)
    p1[:40] += np.random.default_rng(0).uniform(-20, 20, (40, 2))  # 10 % outliers
    F1, in1 = epipolar.fit_fundamental(p0, p1)
    F2, in2 = epipolar.fit_fundamental(p0, p1)
    np.testing.assert_array_equal(F1, F2)
    np.testing.assert_array_equal(in1, in2)
    assert in1[40:].mean() > 0.97 and in1[:40].mean() < 0.3
    d = epipolar.sampson_distance_reference(F1, p0[40:], p1[40:])
    assert np.sqrt(np.median(d)) < 0.05


def test_fundamental_memo_returns_the_fit_and_its_failures():
    """The memo of the mask rounds' F fits: a hit returns exactly what fit_fundamental gives for
    those inputs (a copy), other inputs are fitted anew, a failure is raised again, and the oldest
    entry goes beyond max_entries."""
    K = epipolar.intrinsics(300.0, 320, 240)
    X = scene_points(300, seed=5)
    p0, _ = project(K, np.eye(4), X)
    p1, _ = project(K, rigid(rot([0.1, 1, 0.05], 5.0), [0.4, 0.05, 0.1]), X)
    q1, _ = project(K, rigid(rot([1, 0.2, 0], 4.0), [0.1, 0.4, 0.3]), X)
    memo = epipolar.FundamentalMemo(max_entries=2)
    F_ref, in_ref = epipolar.fit_fundamental(p0, p1)
    for _ in range(2):
        F, inl = memo.fit(p0, p1)
        np.testing.assert_array_equal(F, F_ref)
        np.testing.assert_array_equal(inl, in_ref)
        F[:] = 0.0  # the caller's copy: the memo's entry stays
    assert (memo.hits, memo.misses) == (1, 1)
    G, _ = memo.fit(p0, q1)  # other inputs: another fit
    np.testing.assert_array_equal(G, epipolar.fit_fundamental(p0, q1)[0])
    assert memo.misses == 2 and abs(np.sum(G * F_ref)) < 0.99
    for _ in range(2):
        with pytest.raises(InputError, match="correspondences"):
            memo.fit(p0[:5], p1[:5])
    assert (memo.hits, memo.misses) == (2, 3)
    memo.fit(p0, p1)  # evicted by the failure's entry (2 entries at most): fitted again
    assert memo.misses == 4
    np.testing.assert_array_equal(memo.fit(p0, p1)[0], F_ref)


# --- warping ---------------------------------------------------------------------------------


def test_warp_matches_reference():
    h, w = 5, 7
    K_i = np.array([[9.0, 0, 3.2], [0, 8.5, 2.1], [0, 0, 1]])
    K_j = np.array([[10.0, 0, 3.0], [0, 10.0, 2.4], [0, 0, 1]])
    T = rigid(rot([0, 1, 0.3], 10.0), [0.2, -0.1, 0.3])
    depth = smooth_depth(h, w)
    depth[0, 0] = 0.0  # no depth
    got = warp.warp_depth(f32(depth), f32(K_i), f32(K_j), f32(T), (6, 4))
    coords, z, inside = warp.warp_depth_reference(depth, K_i, K_j, T, (6, 4))
    ok = depth > 0
    np.testing.assert_allclose(np.asarray(got.coords)[ok], coords[ok], rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(np.asarray(got.depth)[ok], z[ok], rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(got.in_image), inside)
    assert not bool(got.valid[0, 0])


@pytest.mark.compiled
def test_warp_round_trip_is_identity_on_visible_pixels():
    h, w = 48, 64
    K_i = epipolar.intrinsics(55.0, w, h)
    K_j = epipolar.intrinsics(50.0, w, h)
    T_ji = rigid(rot([0.3, 1, 0.1], 8.0), [0.25, -0.05, 0.1])
    depth = smooth_depth(h, w, seed=4)
    fwd = jax.jit(warp.warp_depth, static_argnames="size_j")(
        jnp.asarray(depth), jnp.asarray(K_i, jnp.float32), jnp.asarray(K_j, jnp.float32),
        jnp.asarray(T_ji, jnp.float32), (w, h))
    vis = np.asarray(fwd.in_image)
    assert 0.3 < vis.mean() < 1.0  # some pixels leave the image, most stay
    back_uv, back_z = jax.jit(warp.transfer_pixels)(
        fwd.coords, fwd.depth, jnp.asarray(K_j, jnp.float32), jnp.asarray(K_i, jnp.float32),
        jnp.asarray(np.linalg.inv(T_ji), jnp.float32))
    grid = np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1)
    np.testing.assert_allclose(np.asarray(back_uv)[vis], grid[vis], atol=2e-3)
    np.testing.assert_allclose(np.asarray(back_z)[vis], depth[vis], rtol=1e-5)


@pytest.mark.compiled
def test_overlap_ratio_is_one_for_identical_views_and_drops_with_rotation():
    h, w = 48, 64
    K = jnp.asarray(epipolar.intrinsics(50.0, w, h), jnp.float32)
    depth = jnp.asarray(smooth_depth(h, w, seed=5))
    overlap = jax.jit(warp.overlap_ratio, static_argnames="size_j")
    ratios = [float(overlap(depth, K, K, f32(rigid(rot([0, 1, 0], a), np.zeros(3))), (w, h)))
              for a in (0.0, 5.0, 15.0, 30.0, 60.0, 120.0)]
    assert ratios[0] == 1.0
    assert all(a > b for a, b in zip(ratios, ratios[1:])), ratios
    assert ratios[-1] == 0.0  # looking away: nothing in view (behind the camera)
    assert float(overlap(jnp.zeros((h, w)), K, K, jnp.eye(4), (w, h))) == 0.0


# --- focal self-calibration and two-view geometry --------------------------------------------


def synthetic_stars(K, width, height, noise_px=0.0, seed=0):
    """Two stars (refs 0 and 2) over frames 0..6 of a camera arcing around a scene, exact tracks."""
    r = np.random.default_rng(seed)
    X = scene_points(300, seed=seed)
    poses = {k: rigid(rot([0.15 * k, 1.0, 0.1], 3.0 * k), [-0.12 * k, 0.02 * k, 0.03 * k ** 1.3])
             for k in range(7)}  # world-to-camera; world = camera 0

    def star(ref, views):
        p_ref, z_ref = project(K, poses[ref], X)
        obs, mask = [], []
        for j in views:
            p, z = project(K, poses[j], X)
            obs.append(p + r.normal(0, noise_px, p.shape))
            mask.append((z > 0) & (p[:, 0] > 0) & (p[:, 0] < width) & (p[:, 1] > 0)
                        & (p[:, 1] < height))
        keep = (z_ref > 0) & np.all(mask, axis=0)
        obs = np.stack(obs)[:, keep]
        Fs = np.stack([epipolar.fit_fundamental(p_ref[keep], o, method=cv2.FM_8POINT)[0]
                       for o in obs])
        return tracks.Star(ref, tuple(views), p_ref[keep], obs, np.ones(obs.shape[:2], bool), Fs)

    return [star(0, (2, 4, 6)), star(2, (4, 6))], poses


def test_mendonca_cipolla_recovers_focal_from_exact_fundamentals():
    w, h = 640, 480
    K = epipolar.intrinsics(520.0, w, h)
    Fs = [epipolar.fundamental_from_pose(K, K, rot(ax, a), t) for ax, a, t in
          [([0.1, 1, 0], 6.0, [0.5, 0.1, 0.2]), ([1, 0.2, 0], 4.0, [0.1, 0.4, 0.3]),
           ([0.3, 0.5, 0.1], 8.0, [0.3, -0.2, 0.5])]]
    f, per_pair = focal.focal_from_fundamentals(np.stack(Fs), w, h)
    assert abs(f / 520.0 - 1) < 1e-3
    assert np.all(np.abs(per_pair / 520.0 - 1) < 0.015)  # grid resolution
    cost = focal.essential_cost(np.stack(Fs), np.array([520.0, 600.0]),
                                  epipolar.principal_point(w, h))
    assert np.all(cost[:, 0] < 1e-6) and np.all(cost[:, 1] > 1e-3)


@pytest.mark.compiled
def test_bundle_adjustment_recovers_focal_from_synthetic_tracks():
    w, h = 640, 480
    K = epipolar.intrinsics(500.0, w, h)
    stars, poses = synthetic_stars(K, w, h, noise_px=0.2)
    f, f_mc, _, ba = focal.focal_from_stars(stars, w, h)
    assert abs(f / 500.0 - 1) < 0.005, (f, f_mc)
    assert ba.n_components == 1 and ba.rms_px < 0.3  # the two stars share frames 2, 4, 6
    T = ba.relative_pose(0, 6)
    T_gt = poses[6]
    cos = T[:3, 3] @ T_gt[:3, 3] / np.linalg.norm(T[:3, 3]) / np.linalg.norm(T_gt[:3, 3])
    assert np.degrees(np.arccos(min(cos, 1.0))) < 1.0
    assert np.degrees(np.linalg.norm(cv2.Rodrigues(T[:3, :3].T @ T_gt[:3, :3])[0])) < 0.1


def test_relative_pose_from_synthetic_correspondences():
    w, h = 640, 480
    K = epipolar.intrinsics(500.0, w, h)
    T_gt = rigid(rot([0.2, 1, 0.1], 7.0), [0.4, -0.05, 0.15])
    X = scene_points(500, seed=6)
    p0, _ = project(K, np.eye(4), X)
    p1, _ = project(K, T_gt, X)
    p1 = p1 + np.random.default_rng(1).normal(0, 0.3, p1.shape)
    T, inl = twoview.relative_pose(p0, p1, K)
    assert inl.mean() > 0.95
    assert np.degrees(np.linalg.norm(cv2.Rodrigues(T[:3, :3].T @ T_gt[:3, :3])[0])) < 0.1
    t_gt = T_gt[:3, 3] / np.linalg.norm(T_gt[:3, 3])
    assert np.isclose(np.linalg.norm(T[:3, 3]), 1.0)
    assert np.degrees(np.arccos(min(T[:3, 3] @ t_gt, 1.0))) < 1.0


@pytest.mark.compiled
def test_dense_triangulation_recovers_depth_and_confidence():
    h, w = 48, 64
    K = epipolar.intrinsics(60.0, w, h)
    T = rigid(rot([0, 1, 0], 3.0), [0.3, 0.0, 0.05])
    depth = smooth_depth(h, w, seed=7)
    Kj, Tj = jnp.asarray(K, jnp.float32), jnp.asarray(T, jnp.float32)
    uv = jax.jit(warp.warp_depth, static_argnames="size_j")(f32(depth), Kj, Kj, Tj, (w, h)).coords
    fl = uv - jnp.asarray(np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1), jnp.float32)
    d, angle, front = jax.jit(triangulate.triangulate_flow)(fl, Kj, Kj, Tj)
    assert bool(jnp.all(front))
    np.testing.assert_allclose(np.asarray(d), depth, rtol=1e-3)
    F = jnp.asarray(epipolar.fundamental_from_pose(K, K, T[:3, :3], T[:3, 3]), jnp.float32)
    conf = triangulate.depth_confidence(angle, front, jnp.ones((h, w)), epipolar.sampson_map(F, fl))
    conf = np.asarray(conf)
    assert np.all((conf >= 0) & (conf <= 1)) and conf.mean() > 0.5
    # nearer points see a wider triangulation angle, hence a higher confidence
    near, far = depth < np.percentile(depth, 20), depth > np.percentile(depth, 80)
    assert conf[near].mean() > conf[far].mean()


def test_inverse_depth_triangulation_matches_its_reference():
    # exact flow: rho = 1 / depth; noisy flow (0.3 px): the kernel's linear solution against the
    # reference's 1D minimisation of the reprojection error; parallax (d x1 / d rho at rho = 0)
    # against finite differences; a far point's noise may give rho < 0, it is returned signed
    h, w = 12, 16
    K = epipolar.intrinsics(20.0, w, h)
    T = rigid(rot([0, 1, 0], 3.0), [0.3, 0.02, 0.05])
    depth = np.random.default_rng(0).uniform(1.0, 5.0, (h, w))
    Kj, Tj = jnp.asarray(K, jnp.float32), jnp.asarray(T, jnp.float32)
    uv = warp.warp_depth(f32(depth), Kj, Kj, Tj, (w, h)).coords
    fl = np.asarray(uv) - np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1)
    rho, par, ok = jax.jit(triangulate.triangulate_inverse_flow)(f32(fl), Kj, Kj, Tj)
    assert bool(jnp.all(ok))
    np.testing.assert_allclose(np.asarray(rho), 1.0 / depth, atol=2e-6)
    noisy = fl + np.random.default_rng(1).normal(0.0, 0.3, fl.shape)
    rho_n, par_n, _ = triangulate.triangulate_inverse_flow(f32(noisy), Kj, Kj, Tj)
    rho_r, par_r = triangulate.triangulate_inverse_flow_reference(noisy, K, K, T)
    np.testing.assert_allclose(np.asarray(rho_n), rho_r, atol=3e-3)
    np.testing.assert_allclose(np.asarray(par_n), par_r, atol=1e-5)
    np.testing.assert_allclose(np.asarray(par), par_r, atol=1e-5)  # does not depend on the flow
    # points at infinity (rotation-only flow) moved 0.5 px against their parallax: rho < 0, of the
    # size the gain predicts
    flow_inf = np.asarray(warp.warp_depth(f32(np.full((h, w), 1e7)), Kj, Kj, Tj, (w, h)).coords) \
        - np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1)
    p = np.asarray(par)
    gain = np.linalg.norm(p, axis=-1)
    rho_neg = np.asarray(triangulate.triangulate_inverse_flow(f32(flow_inf - 0.5 * p / gain[..., None]), Kj, Kj, Tj)[0])
    np.testing.assert_allclose(rho_neg, -0.5 / (K[0, 0] * gain), rtol=0.05)


def test_no_parallax_is_an_input_error():
    r = np.random.default_rng(0)
    img = cv2.GaussianBlur(r.uniform(0, 255, (96, 128, 3)).astype(np.uint8), (0, 0), 2.0)
    with pytest.raises(InputError, match="parallax"):
        twoview.select_second_frame([img, img, img], 0)
    with pytest.raises(InputError):
        focal.estimate_focal([img, img], [(0, 1)])
    with pytest.raises(InputError):
        twoview.initialize_two_view(img, img)


# --- real data -------------------------------------------------------------------------------


@pytest.mark.compiled
@pytest.mark.skipif(not TEDDY.exists(), reason="TUM teddy frames not available")
def test_focal_and_pose_on_tum_teddy():
    """A few TUM fr3 teddy frames at 320x240: focal (GT 535.4 / 2) and relative pose."""
    from rosejax.io import invert_rigid, open_sequence

    seq = open_sequence(TEDDY, size=(320, 240))
    idx = list(range(REAL_FIRST, REAL_FIRST + REAL_SPAN + 1))
    frames = [seq[i].rgb for i in idx]
    pairs = focal.auto_pairs(len(frames), gaps=REAL_GAPS, stride=REAL_STRIDE)
    est = focal.estimate_focal(frames, pairs)
    gt_f = 535.4 * 0.5
    assert abs(est.focal / gt_f - 1) < REAL_FOCAL_TOL, est.focal
    i, j = 0, REAL_GAPS[-1]
    T = est.relative_poses()[(i, j)]
    T_gt = invert_rigid(seq[idx[j]].gt_c2w) @ seq[idx[i]].gt_c2w
    assert np.degrees(np.linalg.norm(cv2.Rodrigues(T[:3, :3].T @ T_gt[:3, :3])[0])) < 1.5
    t_gt = T_gt[:3, 3] / np.linalg.norm(T_gt[:3, 3])
    assert np.degrees(np.arccos(min(T[:3, 3] @ t_gt, 1.0))) < 5.0


#: real-data test setup (frames REAL_FIRST..REAL_FIRST+REAL_SPAN of teddy, 320x240) and its
#: tolerance. Measured: f 280.0 (+4.6 %; the Mendonca-Cipolla start alone is +9.3 %), pose
#: 0->16 rotation 0.6 deg, translation direction 1.2 deg. Windows this short scatter by about
#: +-5 % (frames 30/50/70: +3.8 / -1.6 / +0.5 %); 100 frames at 640x480 reach ~1 %.
REAL_FIRST, REAL_SPAN, REAL_STRIDE, REAL_GAPS = 10, 24, 4, (4, 8, 16)
REAL_FOCAL_TOL = 0.08


def test_fit_fundamental_turns_an_opencv_assertion_into_an_input_error(monkeypatch):
    """USAC can assert (cv2.error `!model.empty()`) on a degenerate point set, seen in the bundle
    adjustment of a 160x120 clip: it must be the same InputError as "no model" (a failed pair)."""

    def asserting(*_a, **_k):
        raise cv2.error("OpenCV(5.1.0) usac: error: (-215:Assertion failed) !model.empty()")

    rng = np.random.default_rng(0)
    p = rng.random((64, 2)) * 100
    monkeypatch.setattr(epipolar.cv2, "findFundamentalMat", asserting)
    with pytest.raises(InputError, match="no model"):
        epipolar.fit_fundamental(p, p + 1.0)
