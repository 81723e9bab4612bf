"""Renders of the static map the host stages test against: its depth and colour at a pose."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from rosejax.core.state import GaussianPool, without_features
from rosejax.core.types import Camera
from rosejax.frontend.masks import MaskConfig
from rosejax.raster import capacity_for, render_with_capacity, required_capacity


@functools.partial(jax.jit, static_argnames=("capacity",))
def map_view(pool: GaussianPool, w2c, camera: Camera, capacity: int):
    """Depth of the map's surface at a pose (0 where it is transparent, alpha <= 0.5) and its
    colour (uint8-range float, 0 where transparent), and whether the buffer overflowed (both 0 then)."""
    out = render_with_capacity(without_features(pool.renderable(w2c, camera)), w2c, camera, capacity=capacity)
    d = out.depth / jnp.maximum(out.alpha, 1e-6)
    seen = (out.alpha > 0.5) & jnp.isfinite(d)
    return jnp.where(seen, d, 0.0), jnp.where(seen[..., None], jnp.clip(out.color, 0, 1) * 255, 0.0), out.overflow


@functools.partial(jax.jit, static_argnames=("capacity",))
def pool_render(pool: GaussianPool, w2c, camera: Camera, capacity: int):
    """The pool's full render at w2c. The pool is an argument: a jit of a closure over it would
    bake the Gaussians into the executable as constants (a slow constant fold, a large program)."""
    return render_with_capacity(pool.renderable(w2c, camera), w2c, camera, capacity=capacity)


def mask_camera(camera: Camera, mcfg: MaskConfig) -> Camera:
    """The camera at masks.map_scale of the working size: the map view the masks test against."""
    s = float(mcfg.map_scale)
    return camera if s == 1.0 else camera.scaled(max(8, round(camera.width * s)), max(8, round(camera.height * s)))


def map_views(frames, c2w, pool: GaussianPool, camera: Camera):
    """(t, w2c (4, 4) float64, map depth, map colour uint8) of the map at each frame's pose
    (``c2w[t]``: an (N, 4, 4) array or a dict)."""
    poses = [jnp.asarray(np.linalg.inv(c2w[t]), jnp.float32) for t in frames]
    if not poses:
        return
    cap = capacity_for(2 * max(int(required_capacity(pool.renderable(T, camera), T, camera)) for T in poses[::10]))
    for t, w2c in zip(frames, poses):
        d, c, overflow = map_view(pool, w2c, camera, cap)
        while bool(overflow):  # a view needing more intersections than the sampled ones: grow, redo
            cap *= 2
            d, c, overflow = map_view(pool, w2c, camera, cap)
        yield t, np.asarray(w2c, np.float64), np.asarray(d), np.asarray(c).astype(np.uint8)
