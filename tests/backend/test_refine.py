"""Seeding, carving and the global refinement of the map."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rosejax.data.synthetic import generate
from rosejax.backend.reseed import seed_from_depth
from rosejax.raster import render


def test_seeded_map_lies_on_the_depth_and_skips_masked_pixels():
    s = generate("walker", frames=2, size=(64, 48))
    g = seed_from_depth(s.rgb[:1], s.depth[:1], s.masks[:1], s.c2w[:1], s.K, stride=2)
    n_valid = int((~s.masks[0][1::2, 1::2]).sum())
    assert g.count == n_valid  # one per 2x2 block, none on the walker
    out = render(g, jnp.asarray(s.w2c[0], jnp.float32), s.camera())
    alpha = np.asarray(out.alpha)
    depth = np.asarray(out.depth) / np.maximum(alpha, 1e-6)
    ok = (alpha > 0.9) & ~s.masks[0]
    assert ok.mean() > 0.5
    assert np.median(np.abs(depth[ok] - s.depth[0][ok]) / s.depth[0][ok]) < 0.02


def _two_view_scene():
    """60 random Gaussians rendered from two poses -> (camera, Gaussians, refinement Views)."""
    from rosejax.backend.refine import Views
    from tests.helpers import random_gaussians, small_camera, tilted_pose

    cam = small_camera()
    truth = random_gaussians(60, d=2, scale=(0.1, 0.3))
    poses = jnp.stack([jnp.eye(4), tilted_pose()])
    renders = [render(truth, T, cam) for T in poses]
    views = Views(rgb=jnp.stack([r.color for r in renders]), depth=jnp.stack([r.depth for r in renders]),
                  confidence=jnp.ones((2, cam.height, cam.width)), static=jnp.ones((2, cam.height, cam.width)),
                  w2c=poses)
    return cam, truth, views


def _colour_error(pool, cam, views) -> float:
    """Mean absolute colour error of the pool's renders at the views' poses."""
    return float(np.mean([np.abs(np.asarray(render(pool.renderable(), T, cam).color - views.rgb[k])).mean()
                          for k, T in enumerate(views.w2c)]))


def test_global_refinement_fits_the_keyframes_and_zero_iterations_change_nothing():
    """Colours perturbed away from the map that rendered two keyframes: the refinement (map only,
    poses and focal held) brings the colour error down; 0 iterations return the pool as given."""
    import equinox as eqx

    from rosejax.backend.refine import RefineParams, refine_global
    from rosejax.core.step import StepParams
    from rosejax.core.state import add_gaussians, empty_pool

    cam, truth, views = _two_view_scene()
    noisy = eqx.tree_at(lambda g: g.colors, truth, jnp.clip(truth.colors + 0.3 * jnp.sign(0.5 - truth.colors), 0, 1))
    pool = add_gaussians(empty_pool(64, 2), noisy)
    params = RefineParams(step=StepParams(lr_colors=0.02), refine_poses=False, refine_focal=False, opacity_reset=0.0)

    colour_error = functools.partial(_colour_error, cam=cam, views=views)

    same, w2c0, cam0, losses0, _ = refine_global(pool, cam, views, 0, 1.0, params)
    assert losses0 == [] and np.array_equal(np.asarray(same.gaussians.colors), np.asarray(pool.gaussians.colors))
    np.testing.assert_allclose(w2c0, np.asarray(views.w2c), atol=1e-6)
    fitted, _, _, losses, _ = refine_global(pool, cam, views, 40, 1.0, params)
    assert colour_error(fitted) < 0.5 * colour_error(pool), (colour_error(pool), colour_error(fitted))


def test_the_refinement_depth_weight_overrides_the_mapping_one():
    """RefineParams.w_depth: 0 fits as if the views had no depth; None uses step.w_depth, and a
    wrong depth (twice the truth) then pulls the map away from the 0-weight fit."""
    from rosejax.backend.refine import RefineParams, refine_global
    from rosejax.core.step import StepParams
    from rosejax.core.state import add_gaussians, empty_pool

    cam, truth, views = _two_view_scene()
    wrong = views.__class__(views.rgb, 2.0 * views.depth, views.confidence, views.static, views.w2c)
    no_depth = views.__class__(views.rgb, jnp.zeros_like(views.depth), views.confidence, views.static, views.w2c)
    pool = add_gaussians(empty_pool(64, 2), truth)

    def means(v, w):
        params = RefineParams(step=StepParams(w_depth=0.5), refine_poses=False, refine_focal=False,
                              opacity_reset=0.0, w_depth=w)
        return np.asarray(refine_global(pool, cam, v, 4, 1.0, params)[0].gaussians.means)

    zero = means(wrong, 0.0)
    np.testing.assert_allclose(zero, means(no_depth, None), atol=1e-6)
    assert np.abs(means(wrong, None) - zero).max() > 1e-4


def test_refinement_frames_keep_every_keyframe_and_thin_the_others_evenly():
    from rosejax.pipeline.offline import refine_frames

    kf = [0, 7, 12, 40]
    tracked = list(range(50))
    assert refine_frames(kf, tracked, "keyframes", 400) == kf
    assert refine_frames(kf, tracked, "all", 400) == tracked
    some = refine_frames(kf, tracked, "all", 14)
    assert len(some) == 14 and set(kf) <= set(some) and some == sorted(some)
    gaps = np.diff([f for f in some if f not in kf])
    assert gaps.max() - gaps.min() <= 2  # evenly spread over the sequence
    assert refine_frames(kf, tracked, "all", 3) == kf  # the keyframes stay even over the budget


@pytest.mark.compiled
def test_the_opacity_reset_weakens_a_floater_and_removes_what_no_view_sees():
    """An opaque red blob in front of the scene, and a Gaussian behind both cameras: after the
    refinement with the opacity reset the blob is far weaker than after the same refinement
    without it, the unseen Gaussian is removed, the scene's Gaussians stay, and the views are
    fitted better than before; 0 iterations change nothing."""
    from rosejax.backend.refine import RefineParams, refine_global
    from rosejax.core.step import StepParams
    from rosejax.core.state import add_gaussians, empty_pool
    from rosejax.core.types import Gaussians

    cam, truth, views = _two_view_scene()
    z = float(np.median(np.asarray(truth.means[:, 2])))
    extra = Gaussians(means=jnp.array([[0.0, 0.0, 0.4 * z], [0.0, 0.0, -z]]),  # the floater; one behind the cameras
                      log_scales=jnp.log(jnp.full((2, 3), 0.08 * z)), quats=jnp.array([[1.0, 0, 0, 0]] * 2),
                      opacity_logits=jnp.array([4.0, 4.0]), colors=jnp.array([[1.0, 0.0, 0.0]] * 2),
                      features=jnp.zeros((2, 2)))
    pool = add_gaussians(empty_pool(64, 2), jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), truth, extra))

    colour_error = functools.partial(_colour_error, cam=cam, views=views)

    def run(reset, iters=60, min_iters=1):
        params = RefineParams(step=StepParams(), refine_poses=False, refine_focal=False, opacity_reset=reset,
                              prune_opacity=0.02, reset_min_iters=min_iters)
        return refine_global(pool, cam, views, iters, 1.0, params)[0]

    same = run(0.01, iters=0)
    assert np.array_equal(np.asarray(same.gaussians.opacity_logits), np.asarray(pool.gaussians.opacity_logits))
    assert np.array_equal(np.asarray(same.active), np.asarray(pool.active))
    plain, reset = run(0.0), run(0.01)
    short = run(0.01, min_iters=61)  # too few iterations to recover from a reset: none is done
    assert np.array_equal(np.asarray(short.active), np.asarray(plain.active))
    np.testing.assert_allclose(np.asarray(short.gaussians.opacity_logits), np.asarray(plain.gaussians.opacity_logits))
    opacity = lambda p: np.asarray(jax.nn.sigmoid(p.gaussians.opacity_logits))
    assert opacity(reset)[60] < 0.3 * opacity(plain)[60], (opacity(reset)[60], opacity(plain)[60])
    active = np.asarray(reset.active)
    assert np.asarray(plain.active)[61] and not active[61], "the Gaussian no view sees was not removed"
    assert active[:60].mean() >= 0.9, active[:60].mean()
    assert colour_error(reset) < 0.6 * colour_error(pool), (colour_error(pool), colour_error(reset))


def test_reseeding_seeds_only_where_the_map_depth_is_off_and_on_the_new_depth():
    from rosejax.backend.reseed import depth_is_off, seed_from_depth

    def seed_where_depth_is_off(rgb, depth, map_depth, static, c2w, K, tol, stride, fdim, features=None):
        off = depth_is_off(depth, map_depth, static, tol)  # as the pipeline's wide reseed does
        return seed_from_depth(rgb[None], depth[None], ~off[None], c2w[None], K, stride, fdim,
                               None if features is None else features[None])

    h, w = 24, 32
    K = np.array([[30.0, 0, (w - 1) / 2], [0, 30.0, (h - 1) / 2], [0, 0, 1]])
    rgb = np.full((h, w, 3), 128, np.uint8)
    depth = np.full((h, w), 4.0, np.float32)
    map_depth = np.full((h, w), 4.4, np.float32)  # 10 % off: within the tolerance
    map_depth[:, : w // 2] = 2.0  # the left half: the map's surface at half the depth
    map_depth[1, :] = 0.0  # the map transparent there (a grid row): not this function's business
    static = np.ones((h, w), bool)
    static[:, :4] = False  # a mover
    c2w = np.eye(4)
    c2w[:3, 3] = [0.5, 0.0, 0.0]
    g = seed_where_depth_is_off(rgb, depth, map_depth, static, c2w, K, 0.3, 2, 3)
    means = np.asarray(g.means)
    assert g.count == (len(range(1, h, 2)) - 1) * len(range(5, w // 2, 2))  # stride-2 grid; row 1, mover out
    cam = means - c2w[:3, 3]
    np.testing.assert_allclose(cam[:, 2], 4.0, rtol=1e-6)  # on the new depth, in the camera's frame
    u = cam[:, 0] / cam[:, 2] * K[0, 0] + K[0, 2]
    assert u.min() >= 4 and u.max() < w // 2
    np.testing.assert_array_equal(np.asarray(g.features), 0.0)  # no features given: zero, (count, 3)
    assert np.asarray(g.features).shape == (g.count, 3)
    # given the frame's features, each Gaussian takes its pixel's
    feats = np.random.default_rng(0).normal(size=(h, w, 3)).astype(np.float32)
    gf = seed_where_depth_is_off(rgb, depth, map_depth, static, c2w, K, 0.3, 2, 3, feats)
    v = np.rint(cam[:, 1] / cam[:, 2] * K[1, 1] + K[1, 2]).astype(int)
    np.testing.assert_allclose(np.asarray(gf.features), feats[v, np.rint(u).astype(int)], rtol=1e-6)
    none = seed_where_depth_is_off(rgb, depth, np.full((h, w), 4.4, np.float32), static, c2w, K, 0.3, 2, 3)
    assert none.count == 0


def test_a_surface_an_earlier_keyframe_seeded_is_not_seeded_again():
    from rosejax.backend.reseed import seeded_before

    h, w, stride = 24, 32, 2
    K = np.array([[30.0, 0, (w - 1) / 2], [0, 30.0, (h - 1) / 2], [0, 0, 1]])
    rgb = np.full((h, w, 3), 128, np.uint8)
    depth = np.full((h, w), 4.0, np.float32)
    invalid = np.zeros((h, w), bool)
    invalid[:, w // 2 :] = True  # keyframe a seeds its left half only
    c2w_a = np.eye(4)
    g = seed_from_depth(rgb[None], depth[None], invalid[None], c2w_a[None], K, stride)
    means = np.asarray(g.means, np.float64)
    grid = np.zeros((h, w), bool)
    grid[stride // 2 :: stride, stride // 2 :: stride] = True
    # seen again from a's pose: exactly the seed pixels of the left half
    same = seeded_before(means, np.linalg.inv(c2w_a), K, depth, stride, 0.3)
    np.testing.assert_array_equal(same, grid & ~invalid)
    # from keyframe b, half a pixel block to the right: the same surface, now in b's other blocks
    c2w_b = np.eye(4)
    c2w_b[:3, 3] = [stride * 4.0 / K[0, 0] * 3, 0.0, 0.0]  # 3 blocks at depth 4
    moved = seeded_before(means, np.linalg.inv(c2w_b), K, depth, stride, 0.3)
    cols = np.flatnonzero(moved.any(0))
    assert cols.min() == stride // 2 and cols.max() == w // 2 - 1 - 3 * stride - (1 - stride // 2)
    assert moved.sum() == (grid & ~invalid).sum() - 3 * len(range(stride // 2, h, stride))
    # a surface at another depth there is not covered by them; nor is anything without points
    assert not seeded_before(means, np.linalg.inv(c2w_a), K, np.full((h, w), 8.0, np.float32), stride, 0.3).any()
    assert not seeded_before(np.zeros((0, 3)), np.eye(4), K, depth, stride, 0.3).any()


def test_space_carving_removes_what_lies_in_front_of_the_observed_surface():
    from rosejax.backend.carving import in_free_space, in_free_space_reference

    h, w = 24, 32
    K = np.array([[30.0, 0, (w - 1) / 2], [0, 30.0, (h - 1) / 2], [0, 0, 1]])
    depth = np.full((h, w), 4.0, np.float32)
    depth[:, :8] = 0.0  # no observed depth on the left: nothing is carved there
    w2c = np.eye(4)
    w2c[:3, 3] = [0.0, 0.0, 1.0]  # the camera sits at z = -1 in the world
    # (pixel u, camera depth) -> expected: in front by > 30 %, just in front, on, behind, off-depth, behind the camera
    cases = [((20, 12), 2.0, True), ((20, 12), 3.0, False), ((24, 5), 4.0, False), ((16, 18), 6.0, False),
             ((3, 12), 1.0, False), ((20, 12), -1.0, False)]
    means = []
    for (u, v), z, _ in cases:
        x, y = (u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z
        means.append([x, y, z - 1.0])
    means = np.asarray(means, np.float32)
    got = np.asarray(in_free_space(jnp.asarray(means), jnp.asarray(w2c, jnp.float32), jnp.asarray(K, jnp.float32),
                                   jnp.asarray(depth), 0.3))
    np.testing.assert_array_equal(got, [c[2] for c in cases])
    # the kernel against its slow reference on random points and a random depth map
    rng = np.random.default_rng(0)
    pts = rng.uniform([-3, -2, -1], [3, 2, 8], size=(3000, 3)).astype(np.float32)
    d = np.where(rng.random((h, w)) < 0.2, 0.0, rng.uniform(1, 6, (h, w))).astype(np.float32)
    fast = np.asarray(in_free_space(jnp.asarray(pts), jnp.asarray(w2c, jnp.float32), jnp.asarray(K, jnp.float32),
                                    jnp.asarray(d), 0.3))
    slow = in_free_space_reference(pts, w2c, K, d, 0.3)
    assert fast.sum() > 20
    np.testing.assert_array_equal(fast, slow)


def test_on_static_surface_is_what_a_view_saw_as_static_surface_and_matches_its_reference():
    """The rounds keep a keyframe's Gaussians that another view saw as static surface: on its
    observed depth within the carving margin, on a static pixel; not in front, not hidden behind."""
    from rosejax.backend.carving import on_static_surface, on_static_surface_reference

    h, w = 24, 32
    K = np.array([[30.0, 0, (w - 1) / 2], [0, 30.0, (h - 1) / 2], [0, 0, 1]])
    depth = np.full((h, w), 4.0, np.float32)
    depth[:, :8] = 0.0
    static = np.ones((h, w), bool)
    static[:, 24:] = False  # a mover's mask on the right
    w2c = np.eye(4)
    # (pixel, camera depth) -> expected: on, within 30 % in front, within 30 % behind, in front by more,
    # behind by more, no depth, masked, behind the camera
    cases = [((16, 12), 4.0, True), ((16, 12), 3.0, True), ((16, 12), 5.5, True), ((16, 12), 2.5, False),
             ((16, 12), 6.0, False), ((3, 12), 4.0, False), ((28, 12), 4.0, False), ((16, 12), -4.0, False)]
    means = np.asarray([[(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z] for (u, v), z, _ in cases],
                       np.float32)
    args = (jnp.asarray(w2c, jnp.float32), jnp.asarray(K, jnp.float32), jnp.asarray(depth), jnp.asarray(static), 0.3)
    got = np.asarray(on_static_surface(jnp.asarray(means), *args))
    np.testing.assert_array_equal(got, [c[2] for c in cases])
    rng = np.random.default_rng(1)
    pts = rng.uniform([-3, -2, 0.5], [3, 2, 8], size=(3000, 3)).astype(np.float32)
    d = np.where(rng.random((h, w)) < 0.2, 0.0, rng.uniform(1, 6, (h, w))).astype(np.float32)
    st = rng.random((h, w)) < 0.7
    fast = np.asarray(on_static_surface(jnp.asarray(pts), jnp.asarray(w2c, jnp.float32), jnp.asarray(K, jnp.float32),
                                        jnp.asarray(d), jnp.asarray(st), 0.3))
    slow = on_static_surface_reference(pts, w2c, K, d, st, 0.3)
    assert fast.sum() > 20
    np.testing.assert_array_equal(fast, slow)


def test_seen_through_carves_both_ways_and_matches_its_reference():
    """Online carving: the new keyframe removes the other keyframes' Gaussians it sees through, the
    earlier keyframes remove the new keyframe's; nothing of the new keyframe's own surface goes."""
    from rosejax.backend.carving import seen_through, seen_through_reference

    h, w = 24, 32
    K = np.array([[30.0, 0, (w - 1) / 2], [0, 30.0, (h - 1) / 2], [0, 0, 1]])
    wall = np.full((h, w), 4.0, np.float32)
    near_new = np.array([0.0, 0.0, 1.5], np.float32)  # a mover the new keyframe 9 spawned, in front of the wall
    near_old = np.array([0.6, 0.0, 2.0], np.float32)  # one that keyframe 3 spawned
    on_wall = np.array([0.1, 0.1, 4.0], np.float32)  # static, spawned by 9
    means = np.stack([near_new, near_old, on_wall])
    anchor = np.array([9, 3, 9])
    eye = np.eye(4, dtype=np.float32)
    # the new keyframe saw the mover it spawned (its depth there is 1.5): only the earlier view carves it
    d_new = wall.copy()
    d_new[h // 2 - 2:h // 2 + 3, w // 2 - 2:w // 2 + 3] = 1.5
    got = np.asarray(seen_through(jnp.asarray(means), jnp.asarray(anchor), 9, jnp.asarray(eye), jnp.asarray(d_new),
                                  jnp.asarray(eye[None]), jnp.asarray(wall[None]), jnp.asarray(K, jnp.float32), 0.3))
    np.testing.assert_array_equal(got, [True, True, False])
    alone = np.asarray(seen_through(jnp.asarray(means), jnp.asarray(anchor), 9, jnp.asarray(eye), jnp.asarray(d_new),
                                    jnp.zeros((0, 4, 4)), jnp.zeros((0, h, w)), jnp.asarray(K, jnp.float32), 0.3))
    np.testing.assert_array_equal(alone, [False, True, False])
    # random scenes against the slow reference
    rng = np.random.default_rng(1)
    pts = rng.uniform([-3, -2, 0.5], [3, 2, 8], size=(2000, 3)).astype(np.float32)
    anc = rng.integers(0, 4, 2000)
    Ts = np.stack([np.eye(4)] * 3).astype(np.float32)
    Ts[:, :3, 3] = rng.normal(0, 0.3, (3, 3))
    ds = np.where(rng.random((3, h, w)) < 0.2, 0.0, rng.uniform(1, 6, (3, h, w))).astype(np.float32)
    fast = np.asarray(seen_through(jnp.asarray(pts), jnp.asarray(anc), 2, jnp.asarray(Ts[0]), jnp.asarray(ds[0]),
                                   jnp.asarray(Ts[1:]), jnp.asarray(ds[1:]), jnp.asarray(K, jnp.float32), 0.3))
    slow = seen_through_reference(pts, anc, 2, Ts[0], ds[0], Ts[1:], ds[1:], K, 0.3)
    assert fast[anc == 2].sum() > 10 and fast[anc != 2].sum() > 10
    np.testing.assert_array_equal(fast, slow)


def test_carving_depth_keeps_confident_pixels_and_backs_off_at_depth_edges():
    from rosejax.backend.carving import carving_depth

    d = np.full((20, 20), 4.0, np.float32)
    d[:, :10] = 1.0  # a near object on the left
    conf = np.ones_like(d)
    conf[15:, :] = 0.1
    out = carving_depth(d, conf, 0.5, 2)
    assert np.all(out[15:] == 0) and np.all(out[13:15] == 0)  # unconfident rows, and 2 px next to them
    assert np.all(out[:2] == 0)  # nor at the image border (nothing is known beyond it)
    assert np.all(out[2:13, 10:12] == 1.0)  # next to the edge the far side carves no deeper than the near side
    np.testing.assert_array_equal(out[2:13, 12:18], 4.0)
    np.testing.assert_array_equal(out[2:13, 2:9], 1.0)


def test_a_mask_round_spares_what_another_keyframe_saw_as_static_surface():
    """Round removal: keyframe 0's Gaussians inside its new mask go, unless keyframe 10 saw them on
    its static surface; one that keyframe 10 sees through (in front of its surface), or sees on a
    pixel its new mask covers, goes; a keyframe never vouches for its own Gaussians."""
    import dataclasses
    from types import SimpleNamespace

    from rosejax.core.state import add_gaussians, empty_pool
    from rosejax.core.types import Camera, Gaussians
    from rosejax.pipeline.offline import seen_static_elsewhere, spared
    from rosejax.pipeline.records import Keyframe, KeyframeStore, Poses, RunState

    h, w = 24, 32
    K = np.array([[30.0, 0, (w - 1) / 2], [0, 30.0, (h - 1) / 2], [0, 0, 1]])
    wall = np.full((h, w), 4.0, np.float32)
    one = np.ones((h, w), np.float32)
    store = KeyframeStore(tuple(Keyframe(k, np.zeros((h, w, 3), np.float32), wall, one, one) for k in (0, 10)))
    poses = Poses.empty(11)
    c2w = poses.c2w.copy()
    c2w[10, 0, 3] = 0.3  # keyframe 10 a little to the right

    def at(u, v, z):  # a point seen by keyframe 0 at pixel (u, v), camera depth z
        return [(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z]

    # on keyframe 0's wall seen by 10; in front of the wall; on the wall where 10's new mask is;
    # keyframe 10's own, on its wall but outside keyframe 0's view
    means = np.array([at(16, 12, 4.0), at(10, 12, 2.0), at(20, 6, 4.0), [2.35, 0.0, 4.0]], np.float32)
    n = len(means)
    g = Gaussians(means=jnp.asarray(means), log_scales=jnp.full((n, 3), -3.0), quats=jnp.tile(jnp.array([1.0, 0, 0, 0]), (n, 1)),
                  opacity_logits=jnp.zeros(n), colors=jnp.zeros((n, 3)), features=jnp.zeros((n, 1)))
    part = lambda sl: jax.tree_util.tree_map(lambda x: x[sl], g)  # noqa: E731
    pool = add_gaussians(add_gaussians(empty_pool(8, 1), part(slice(0, 3)), anchor=0), part(slice(3, n)), anchor=10)
    slam = SimpleNamespace(pool=pool)
    s = RunState(slam=slam, capacity=8, camera=Camera(30.0, 30.0, (w - 1) / 2, (h - 1) / 2, w, h), focal_source="calibration",
                 depth_scale=1.0, keyframes=store, poses=dataclasses.replace(poses, c2w=c2w), front=None, masker=None)
    ctx = SimpleNamespace(cfg={"mapping": {"carve": 0.3, "seed_min_confidence": 0.2}})
    # Gaussian 2 (on the wall at the top) lands in keyframe 10's new mask: not vouched for
    u10 = int(round(K[0, 0] * (means[2, 0] - 0.3) / 4.0 + K[0, 2]))
    mask10 = np.zeros((h, w), bool)
    mask10[4:9, u10 - 2:u10 + 3] = True
    keep = np.asarray(seen_static_elsewhere(ctx, s, {10: mask10}))[:n]
    np.testing.assert_array_equal(keep, [True, False, False, False])
    mask0 = np.ones((h, w), bool)  # keyframe 0 masked whole: all three of its Gaussians are candidates
    assert spared(s, {0: mask0}, jnp.asarray(np.r_[keep, np.zeros(8 - n, bool)])) == 1


def test_refinement_optimiser_keeps_no_moments_for_the_features():
    """The refinement's loss renders no features, so its Adam carries no state for them (16 of
    the 30 floats per Gaussian) and leaves them bit for bit as they were; the other fields get
    Adam's two moments each."""
    from rosejax.backend.refine import RefineParams, make_optimizer
    from rosejax.core.state import add_gaussians, empty_pool
    from tests.helpers import random_gaussians

    d = 5
    pool = add_gaussians(empty_pool(64, d), random_gaussians(40, d=d))
    opt = make_optimizer(RefineParams(), 1.0)
    params = (pool.gaussians, jnp.zeros((2, 6)), jnp.float32(0.0))
    state = opt.init(params)
    widths = [x.shape[-1] for x in jax.tree_util.tree_leaves(state) if x.ndim == 2 and x.shape[0] == 64]
    assert d not in widths and sorted(widths) == sorted([3, 3, 3, 3, 4, 4, 3, 3])
    grads = jax.tree_util.tree_map(jnp.ones_like, params)  # a non-zero feature gradient is ignored too
    updates, _ = opt.update(grads, state, params)
    assert not np.any(np.asarray(updates[0].features))
    assert np.all(np.asarray(updates[0].means) != 0)
