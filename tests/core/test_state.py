import jax.numpy as jnp
import numpy as np

from rosejax.raster import render
from rosejax.core.state import (add_gaussians, empty_pool, empty_ring, push_keyframe, remove_gaussians, ring_order,
                           without_features)
from tests.helpers import random_gaussians, small_camera


def test_pool_grows_by_doubling_and_keeps_every_gaussian():
    pool = empty_pool(4, feature_dim=2)
    g = random_gaussians(3, seed=0, d=2)
    pool = add_gaussians(pool, g)
    assert pool.capacity == 4 and int(pool.active.sum()) == 3
    more = random_gaussians(6, seed=1, d=2)
    pool = add_gaussians(pool, more)
    assert pool.capacity == 16 and int(pool.active.sum()) == 9
    kept = np.asarray(pool.gaussians.means)[np.asarray(pool.active)]
    np.testing.assert_array_equal(kept, np.concatenate([np.asarray(g.means), np.asarray(more.means)]))
    # freed slots are reused before growing again
    pool = remove_gaussians(pool, jnp.arange(16) == 1)
    pool = add_gaussians(pool, random_gaussians(1, seed=2, d=2))
    assert pool.capacity == 16 and int(pool.active.sum()) == 9 and bool(pool.active[1])


def test_inactive_rows_render_nothing():
    g = random_gaussians(12, seed=11, d=2)
    cam = small_camera(20, 13)
    pool = add_gaussians(empty_pool(16, 2), g)
    a = render(g, jnp.eye(4), cam)
    b = render(pool.renderable(), jnp.eye(4), cam)
    np.testing.assert_allclose(np.asarray(a.color), np.asarray(b.color), atol=1e-6)
    empty = remove_gaussians(pool, pool.active)
    assert float(render(empty.renderable(), jnp.eye(4), cam).alpha.max()) == 0.0


def test_keyframe_ring_overwrites_the_oldest():
    ring = empty_ring(3, 4, 2)
    for i in range(5):
        ring = push_keyframe(ring, jnp.full((2, 4, 3), i, jnp.float32), jnp.ones((2, 4)), jnp.ones((2, 4)),
                             jnp.zeros((2, 4), bool), jnp.eye(4), float(i), i)
    assert sorted(np.asarray(ring.frame_ids).tolist()) == [2, 3, 4]
    order = ring_order(ring)
    assert np.asarray(ring.frame_ids)[order].tolist() == [2, 3, 4]
    assert float(ring.images[order[-1]].mean()) == 4.0


def test_a_render_without_features_keeps_colour_depth_and_alpha():
    g = random_gaussians(40, d=6)
    cam = small_camera()
    full, bare = render(g, jnp.eye(4), cam), render(without_features(g), jnp.eye(4), cam)
    assert bare.features.shape[-1] == 0 and full.features.shape[-1] == 6
    for a, b in ((full.color, bare.color), (full.depth, bare.depth), (full.alpha, bare.alpha)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
    assert float(jnp.max(full.alpha)) > 0.1  # the view sees the Gaussians
