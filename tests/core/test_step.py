"""The dynamic-scene and semantic parts of the SLAM step: L_sem (Eq. 11), L_sc (Eq. 9), the
occlusion buffer, occlusion-aware keyframe sampling and L_occ (Eq. 8)."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rosejax.geometry.warp import sample_bilinear, sample_bilinear_reference
from rosejax.core.keyframes import (
    background_depth,
    occlusion_transfer,
    occlusion_transfer_reference,
    previous_slot,
    slot_probabilities,
    slot_weights,
)
from rosejax.core.losses import (
    occlusion_loss,
    semantic_consistency_loss,
    semantic_consistency_reference,
    semantic_consistency_terms,
    weighted_l1,
)
from rosejax.raster import render
from rosejax.core.types import Camera, Gaussians
from tests.helpers import small_camera, tilted_pose

TAU = 0.9


def _pose(tx=0.0, ty=0.0, tz=0.0, yaw=0.0):
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.array([[c, 0, s, tx], [0, 1, 0, ty], [-s, 0, c, tz], [0, 0, 0, 1.0]])
    return jnp.asarray(m, jnp.float32)


def _plane(z=3.0, half=(2.2, 1.6), step=0.08, d=3):
    """A dense, opaque fronto-parallel plane of Gaussians whose features vary smoothly."""
    x, y = np.meshgrid(np.arange(-half[0], half[0] + 1e-9, step), np.arange(-half[1], half[1] + 1e-9, step))
    x, y = x.ravel(), y.ravel()
    n = len(x)
    feats = np.stack([np.sin(0.5 * x), np.cos(0.4 * y), 0.2 * x * y][:d], -1)
    return Gaussians(jnp.asarray(np.c_[x, y, np.full(n, z)], jnp.float32), jnp.full((n, 3), np.log(0.6 * step), jnp.float32),
                     jnp.tile(jnp.array([[1.0, 0, 0, 0]]), (n, 1)), jnp.full((n,), 4.0),
                     jnp.asarray(np.c_[0.5 + 0.3 * np.sin(2 * x), 0.5 + 0.3 * np.cos(3 * y), np.full(n, 0.4)], jnp.float32),
                     jnp.asarray(feats, jnp.float32))


# --- kernels against their references ----------------------------------------------------------


def test_sample_bilinear_matches_the_reference():
    r = np.random.default_rng(0)
    img = r.normal(size=(5, 7, 3)).astype(np.float32)
    uv = np.c_[r.uniform(-1.5, 7.5, 40), r.uniform(-1.5, 5.5, 40)].astype(np.float32)
    uv[:4] = [[0, 0], [6, 4], [2.0, 3.0], [6.0, 0.5]]  # corners, a pixel centre, the last column
    np.testing.assert_allclose(np.asarray(sample_bilinear(jnp.asarray(img), jnp.asarray(uv))),
                               sample_bilinear_reference(img, uv), atol=1e-5)
    np.testing.assert_allclose(np.asarray(sample_bilinear(jnp.asarray(img[..., 0]), jnp.asarray(uv[2]))), img[3, 2, 0])


def test_semantic_consistency_terms_match_the_reference():
    r = np.random.default_rng(1)
    cam = small_camera(13, 9, f=12.0)
    h, w = 9, 13
    feat_t = r.normal(size=(h, w, 2)).astype(np.float32)
    alpha_t = r.uniform(0.8, 1.0, (h, w)).astype(np.float32)
    depth_t = (r.uniform(1.5, 3.0, (h, w)) * alpha_t).astype(np.float32)
    static_t = (r.uniform(size=(h, w)) > 0.2).astype(np.float32)
    feat_j = r.normal(size=(4, 6, 2)).astype(np.float32)  # j at about half resolution
    alpha_j = r.uniform(0.85, 1.0, (4, 6)).astype(np.float32)
    static_j = (r.uniform(size=(h, w)) > 0.1).astype(np.float32)
    T = np.asarray(tilted_pose())
    args = (feat_t, depth_t, alpha_t, static_t, np.asarray(cam.K), feat_j, alpha_j, static_j, np.asarray(cam.K), T)
    err, weight = semantic_consistency_terms(*(jnp.asarray(a) for a in args), TAU)
    err_ref, weight_ref = semantic_consistency_reference(*args, TAU)
    np.testing.assert_array_equal(np.asarray(weight), weight_ref)
    assert 10 < weight_ref.sum() < h * w
    np.testing.assert_allclose(np.asarray(err) * weight_ref, err_ref * weight_ref, atol=1e-4)


# --- L_sc ----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def two_views():
    cam = small_camera(33, 21, f=30.0)
    g = _plane()
    # a translation (with a change of scale): every Gaussian of the plane keeps one depth per view,
    # so the compositing order, and with it the rendered surface, is the same in both
    w2c_t, w2c_j = _pose(), _pose(tx=0.12, ty=-0.05, tz=0.2)
    with jax.disable_jit():
        out_t, out_j = render(g, w2c_t, cam), render(g, w2c_j, cam)
    return cam, g, w2c_t, w2c_j, out_t, out_j


def _lsc(cam, w2c_t, w2c_j, out_t, out_j, static_t=None, static_j=None, feat_j=None):
    ones = jnp.ones((cam.height, cam.width))
    return float(semantic_consistency_loss(
        out_t.features, out_t.depth, out_t.alpha, ones if static_t is None else static_t, cam.K,
        out_j.features if feat_j is None else feat_j, out_j.alpha, ones if static_j is None else static_j, cam.K,
        w2c_j @ jnp.linalg.inv(w2c_t), tau_sil=TAU))


def test_semantic_consistency_is_zero_for_a_consistent_map_and_grows_with_a_perturbation(two_views):
    cam, g, w2c_t, w2c_j, out_t, out_j = two_views
    _, weight = semantic_consistency_terms(out_t.features, out_t.depth, out_t.alpha, jnp.ones((21, 33)), cam.K,
                                           out_j.features, out_j.alpha, jnp.ones((21, 33)), cam.K,
                                           w2c_j @ jnp.linalg.inv(w2c_t), TAU)
    assert float(weight.mean()) > 0.6  # most of the view lands on j's silhouette
    scale = float(jnp.mean(jnp.abs(out_t.features)))
    consistent = _lsc(cam, w2c_t, w2c_j, out_t, out_j)
    assert consistent < 0.02 * scale
    noise = 0.3 * jax.random.normal(jax.random.PRNGKey(0), out_j.features.shape)
    perturbed = _lsc(cam, w2c_t, w2c_j, out_t, out_j, feat_j=out_j.features + noise)
    assert perturbed > 10 * consistent and perturbed > 0.1
    # j rendered at half resolution (how the step renders it): still consistent
    half = cam.scaled(16, 10)
    with jax.disable_jit():
        out_h = render(g, w2c_j, half)
    assert _lsc(cam, w2c_t, w2c_j, out_t, out_h) < 0.05 * scale


def test_semantic_consistency_honours_both_motion_masks(two_views):
    cam, _, w2c_t, w2c_j, out_t, out_j = two_views
    # corrupt j's features on a block; a mover there (j's mask) or on the pixels of t that land
    # there (t's mask) takes the block out of the loss
    block = np.zeros((21, 33), bool)
    block[4:14, 8:22] = True
    bad = out_j.features + 2.0 * jnp.asarray(block)[..., None]
    base = _lsc(cam, w2c_t, w2c_j, out_t, out_j)
    assert _lsc(cam, w2c_t, w2c_j, out_t, out_j, feat_j=bad) > 0.3
    static_j = jnp.asarray(~np.pad(block[1:-1, 1:-1] | block[2:, 1:-1] | block[:-2, 1:-1] | block[1:-1, 2:]
                                   | block[1:-1, :-2], 1), jnp.float32)  # the block grown by one pixel
    assert _lsc(cam, w2c_t, w2c_j, out_t, out_j, static_j=static_j, feat_j=bad) < base + 0.01
    # t's pixels that land in the (grown) block: from the warp itself
    d = out_t.depth / out_t.alpha
    from rosejax.geometry.warp import pixel_grid, transfer_pixels

    uv, _ = transfer_pixels(pixel_grid(21, 33), d, cam.K, cam.K, w2c_j @ jnp.linalg.inv(w2c_t))
    ui, vi = np.clip(np.round(np.asarray(uv)).astype(int), 0, [32, 20]).transpose(2, 0, 1)
    lands = np.asarray(static_j)[vi, ui] < 0.5
    lands = lands | np.pad(lands[1:-1, 1:-1] | lands[2:, 1:-1] | lands[:-2, 1:-1] | lands[1:-1, 2:] | lands[1:-1, :-2], 1)
    static_t = jnp.asarray(~lands, jnp.float32)
    assert _lsc(cam, w2c_t, w2c_j, out_t, out_j, static_t=static_t, feat_j=bad) < base + 0.01


def test_semantic_consistency_gradient_reaches_both_renders(two_views):
    cam, _, w2c_t, w2c_j, out_t, out_j = two_views
    ones = jnp.ones((21, 33))
    T = w2c_j @ jnp.linalg.inv(w2c_t)

    def f(ft, fj):
        return semantic_consistency_loss(ft, out_t.depth, out_t.alpha, ones, cam.K, fj + 0.1, out_j.alpha, ones,
                                         cam.K, T, tau_sil=TAU)

    gt, gj = jax.grad(f, argnums=(0, 1))(out_t.features, out_j.features)
    assert float(jnp.abs(gt).sum()) > 0 and float(jnp.abs(gj).sum()) > 0


# --- occlusion buffer and keyframe sampling -------------------------------------------------


def test_occlusion_transfer_marks_exactly_the_expected_pixels_on_a_plane():
    cam = Camera(40.0, 40.0, 15.0, 10.0, 31, 21)
    h, w = 21, 31
    depth = np.full((h, w), 2.0, np.float32)  # a fronto-parallel plane at z = 2
    mask_t = np.zeros((h, w), bool)
    mask_t[5:12, 20:29] = True  # the mover in keyframe t
    w2c_t = _pose()
    # slot 0: camera moved by -0.1 in x: the plane shifts by +2 px; slot 1: a yaw; slot 2: no target
    ring_w2c = jnp.stack([_pose(tx=0.1), _pose(yaw=0.05, tx=0.02), _pose(tx=-0.1)])
    ring_masks = np.zeros((3, h, w), bool)
    ring_masks[0, 8:10, 23:25] = True  # keyframe 0 has its own mover on part of the landing area
    targets = np.array([True, True, False])
    got = np.asarray(occlusion_transfer(jnp.asarray(mask_t), jnp.asarray(depth), w2c_t, ring_w2c,
                                        jnp.asarray(ring_masks), jnp.asarray(targets), cam.K))
    ref = occlusion_transfer_reference(mask_t, depth, w2c_t, np.asarray(ring_w2c), ring_masks, targets,
                                       np.asarray(cam.K))
    np.testing.assert_array_equal(got, ref)
    expect0 = np.zeros((h, w), bool)
    expect0[5:12, 22:31] = True  # shifted by 2 px, clipped at the right edge
    expect0 &= ~ring_masks[0]
    np.testing.assert_array_equal(got[0], expect0)
    assert got[1].sum() > 40 and not got[2].any()


def test_background_depth_fills_transparent_pixels_with_the_median():
    alpha = jnp.asarray(np.r_[[0.9] * 5, [0.1] * 3].reshape(2, 4), jnp.float32)
    depth = alpha * jnp.asarray([[1.0, 2.0, 3.0, 4.0], [5.0, 7.0, 7.0, 7.0]])
    out = np.asarray(background_depth(depth, alpha, jnp.zeros((2, 4)), jnp.ones((2, 4))))
    np.testing.assert_allclose(out, [[1, 2, 3, 4], [5, 3, 3, 3]], rtol=1e-5)
    # an empty map: the median pseudo-depth of the static pixels
    pd = jnp.asarray([[2.0, 4.0, 6.0, 100.0], [0.0, 0.0, 0.0, 0.0]])
    static = jnp.asarray([[1.0, 1.0, 1.0, 0.0], [1.0, 1.0, 1.0, 1.0]])
    np.testing.assert_allclose(np.asarray(background_depth(jnp.zeros((2, 4)), jnp.zeros((2, 4)), pd, static)), 4.0)


def test_sampler_prefers_slots_that_see_occluded_background():
    ids = jnp.array([4, 7, 9, -1])
    area = jnp.array([0, 30, 0, 0])
    p = np.asarray(slot_weights(ids, area, 100, 10.0))
    np.testing.assert_allclose(p, np.array([1, 4, 1, 0]) / 6, rtol=1e-6)  # 1 + 10 x 0.3 = 4
    np.testing.assert_allclose(np.asarray(slot_weights(ids, area, 100, 0.0)), [1 / 3, 1 / 3, 1 / 3, 0], rtol=1e-6)
    total = np.asarray(slot_probabilities(ids, area, jnp.int32(3), 100, 0.5, 10.0))  # newest: slot 2
    np.testing.assert_allclose(total, [0.5 / 6, 0.5 * 4 / 6, 0.5 + 0.5 / 6, 0], rtol=1e-6)
    assert total.sum() == pytest.approx(1.0)


def test_previous_slot_is_the_latest_earlier_keyframe():
    ids = jnp.array([12, 3, 8, -1])
    assert [int(previous_slot(ids, k)[0]) for k in (0, 2)] == [2, 1]
    assert [bool(previous_slot(ids, k)[1]) for k in (0, 1, 2)] == [True, False, True]


def test_occlusion_loss_is_the_l1_on_the_occluded_static_pixels():
    r = np.random.default_rng(2)
    color, rgb = jnp.asarray(r.uniform(size=(4, 5, 3))), jnp.asarray(r.uniform(size=(4, 5, 3)))
    depth, target = jnp.asarray(r.uniform(1, 2, (4, 5))), jnp.asarray(r.uniform(1, 2, (4, 5)))
    occ = np.zeros((4, 5))
    occ[1:3, 1:4] = 1
    static = np.ones((4, 5))
    static[1, 1] = 0
    conf = jnp.ones((4, 5))
    got = float(occlusion_loss(color, depth, rgb, target, conf, jnp.asarray(occ), jnp.asarray(static), 0.5))
    sel = (occ * static) > 0
    want = np.abs(np.asarray(color - rgb))[sel].mean() + 0.5 * np.abs(np.asarray(depth - target))[sel].mean()
    assert got == pytest.approx(want, rel=1e-5)
    assert float(occlusion_loss(color, depth, rgb, target, conf, jnp.zeros((4, 5)), jnp.asarray(static), 0.5)) == 0.0


# --- the ring and the step ------------------------------------------------------------------------


def test_push_keyframe_stores_features_and_starts_an_empty_occlusion_buffer():
    from rosejax.core.state import empty_ring, push_keyframe

    ring = empty_ring(2, 4, 3, feature_dim=2)
    feats = jnp.arange(24, dtype=jnp.float32).reshape(3, 4, 2)
    ring = push_keyframe(ring, jnp.zeros((3, 4, 3)), jnp.ones((3, 4)), jnp.ones((3, 4)), jnp.zeros((3, 4), bool),
                         jnp.eye(4), 0.0, 0, feats)
    np.testing.assert_array_equal(np.asarray(ring.features[0]), np.asarray(feats))
    ring = ring.with_occluded(ring.occluded.at[0, 1, 2].set(True))
    assert ring.occluded_area.tolist() == [1, 0]
    ring = push_keyframe(ring, jnp.zeros((3, 4, 3)), jnp.ones((3, 4)), jnp.ones((3, 4)), jnp.zeros((3, 4), bool),
                         jnp.eye(4), 1.0, 1)  # no features: zeros
    ring = push_keyframe(ring, jnp.zeros((3, 4, 3)), jnp.ones((3, 4)), jnp.ones((3, 4)), jnp.zeros((3, 4), bool),
                         jnp.eye(4), 2.0, 2, feats)  # overwrites slot 0
    assert ring.occluded_area.tolist() == [0, 0] and not bool(ring.occluded.any())
    assert float(jnp.abs(ring.features[1]).max()) == 0.0


def test_spawned_gaussians_take_the_target_features():
    from rosejax.core.step import StepParams, seed_grid, spawn
    from rosejax.core.state import empty_pool

    cam = small_camera(16, 12, f=14.0)
    params = StepParams(capacity=1 << 12)
    r = np.random.default_rng(3)
    feats = jnp.asarray(r.normal(size=(12, 16, 3)), jnp.float32)
    depth = jnp.full((12, 16), 2.0)
    pool, n, _ = spawn(empty_pool(256, 3), cam, jnp.eye(4), jnp.full((12, 16, 3), 0.5), depth, jnp.ones((12, 16)),
                       jnp.ones((12, 16)), params, features=feats)
    v, u = seed_grid(12, 16, params.seed_stride)
    assert int(n) == len(v)
    np.testing.assert_array_equal(np.asarray(pool.gaussians.features[: len(v)]), np.asarray(feats)[v, u])


def _scene(n_frames=3, size=(24, 18)):
    from rosejax.data.synthetic import generate

    return generate("static", frames=n_frames, size=size)


def _step_inputs(seq, i, params, static, feats, track):
    from rosejax.pipeline.online import step_inputs as _inputs

    h, w = seq.rgb[i].shape[:2]
    ones = np.ones((h, w), np.float32)
    return _inputs(seq.rgb[i], seq.depth[i], ones, static, seq.camera(), params.tracking, seq.w2c[i], np.zeros(2),
                   track=track, keyframe=True, map_iters=3, frame_id=i, timestamp=float(i), track_depth=False,
                   features=feats, feature_dim=2)


def test_keyframe_step_records_the_occlusion_and_maps_the_features():
    from rosejax.core.step import StepParams, slam_step
    from rosejax.core.state import init_state

    seq = _scene()
    cam = seq.camera()
    params = StepParams(capacity=1 << 13, w_sem=0.5, w_sc=0.05, sc_factor=2, lr_features=0.05)
    state = init_state(cam, 3, 4, 2, capacity=1 << 9)
    h, w = 18, 24
    ones = np.ones((h, w), np.float32)
    mover = ones.copy()
    mover[5:12, 8:16] = 0.0
    target = np.tile(np.array([[[0.7, -0.4]]], np.float32), (h, w, 1))
    outs = []
    for i in range(3):
        state, o = slam_step(state, _step_inputs(seq, i, params, mover if i == 2 else ones, target, False), params)
        outs.append(o)
    assert not any(bool(o.overflow) for o in outs)
    assert [int(o.n_occluded) for o in outs[:2]] == [0, 0]
    # the mover of frame 2 hides background that keyframes 0 and 1 see (the camera moves little)
    assert int(outs[2].n_occluded) > 0.6 * 2 * (1 - mover).sum()
    ring = state.keyframes
    np.testing.assert_array_equal(np.asarray(ring.occluded_area), np.asarray(ring.occluded.sum((1, 2))))
    assert int(ring.occluded_area[0]) > 0 and int(ring.occluded_area[1]) > 0
    assert int(ring.occluded_area[2]) == 0  # the newest keyframe itself records nothing
    assert not bool(jnp.any(ring.occluded[:2] & ring.masks[:2]))
    np.testing.assert_allclose(np.asarray(ring.features[2]), target)
    # the map renders the semantic target on its silhouette
    from rosejax.raster import render

    out = render(state.pool.renderable(), jnp.asarray(seq.w2c[2], jnp.float32), cam)
    sil = jnp.asarray(np.asarray(out.alpha) > 0.9, jnp.float32)
    assert float(sil.mean()) > 0.5
    assert float(weighted_l1(out.features, jnp.asarray(target), sil)) < 0.1 * 0.55
    assert np.isfinite(float(outs[2].map_loss))


def test_new_terms_vanish_without_features_and_movers():
    """All-static masks and zero features: the defaults give the step without the new terms."""
    from rosejax.core.step import StepParams, slam_step
    from rosejax.core.state import init_state

    seq = _scene(2)
    cam = seq.camera()
    base = StepParams(capacity=1 << 13)
    plain = dataclasses.replace(base, w_sem=0.0, w_sc=0.0, occlusion_aware=False)
    assert base.w_sem > 0 and base.w_sc > 0 and base.occlusion_aware
    ones = np.ones((18, 24), np.float32)
    results = []
    for params in (base, plain):
        state = init_state(cam, 2, 3, 2, capacity=1 << 9)
        for i in range(2):
            state, o = slam_step(state, _step_inputs(seq, i, params, ones, None, False), params)
        results.append((state, o))
    (s1, o1), (s2, o2) = results
    for a, b in zip(jax.tree_util.tree_leaves(s1.pool.gaussians), jax.tree_util.tree_leaves(s2.pool.gaussians)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(o1.map_loss) == float(o2.map_loss)
    assert int(o1.n_occluded) == 0 and float(jnp.abs(s1.pool.gaussians.features).max()) == 0.0


def test_mapping_loss_adds_l_sc_with_gradients_through_the_chosen_renders(two_views):
    from rosejax.core.step import StepParams, mapping_loss, RingView

    cam, g, w2c_t, w2c_j, out_t, _ = two_views
    ones = jnp.ones((21, 33))
    view = RingView(w2c_t, out_t.color, out_t.depth, ones, ones, out_t.features, jnp.zeros((21, 33)))
    active = jnp.ones(g.count, bool)
    g = eqx.tree_at(lambda x: x.features, g, g.features + 0.2 * jax.random.normal(jax.random.PRNGKey(1), g.features.shape))
    base = StepParams(capacity=1 << 14, w_sem=0.0, sc_factor=1, sc_prev_grad=True, occlusion_aware=False)

    def run(params, do_sc=True):
        (loss, ovf), grad = jax.value_and_grad(mapping_loss, has_aux=True)(g, active, cam, view, w2c_j, ones,
                                                                            jnp.bool_(do_sc), params)
        assert not bool(ovf)
        return float(loss), np.asarray(grad.features)

    l0, g0 = run(dataclasses.replace(base, w_sc=0.0))
    l1, g1 = run(base)
    l2, g2 = run(dataclasses.replace(base, sc_prev_grad=False))
    l3, g3 = run(base, do_sc=False)
    assert l1 == pytest.approx(l2) and l1 > l0 + 1e-4 and l3 == l0  # L_sc adds to the loss only when run
    np.testing.assert_array_equal(g3, g0)
    assert np.abs(g1 - g0).max() > 0 and np.abs(g2 - g0).max() > 0 and np.abs(g1 - g2).max() > 0
