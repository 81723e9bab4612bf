"""Small scene builders shared by the tests."""

import jax.numpy as jnp
import numpy as np

from rosejax import Camera, Gaussians


def random_gaussians(n, seed=0, d=4, depth=(2.0, 4.0), spread=1.0, scale=(0.03, 0.2), dtype=jnp.float32):
    r = np.random.default_rng(seed)
    means = np.c_[r.uniform(-spread, spread, n), r.uniform(-0.8 * spread, 0.8 * spread, n), r.uniform(*depth, n)]
    return Gaussians(
        jnp.asarray(means, dtype),
        jnp.asarray(np.log(r.uniform(*scale, (n, 3))), dtype),
        jnp.asarray(r.normal(size=(n, 4)), dtype),
        jnp.asarray(r.normal(size=n), dtype),
        jnp.asarray(r.uniform(size=(n, 3)), dtype),
        jnp.asarray(r.normal(size=(n, d)), dtype),
    )


def small_camera(width=33, height=21, f=40.0):
    return Camera(f, f * 1.05, (width - 1) / 2 + 0.3, (height - 1) / 2 - 0.4, width, height)


def tilted_pose():
    a = 0.05
    c, s = np.cos(a), np.sin(a)
    m = np.array([[c, 0, s, 0.03], [0, 1, 0, -0.02], [-s, 0, c, 0.1], [0, 0, 0, 1.0]])
    return jnp.asarray(m, jnp.float32)
