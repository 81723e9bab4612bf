"""Differentiable rendering of semantic 3D Gaussians: color, depth, features, silhouette.

``render`` is the public entry point; ``render_reference`` (in ``reference``) is the slow,
obvious dense version that the tests compare it against.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from rosejax.errors import InputError
from rosejax.raster.project import footprint_extent, project
from rosejax.raster import native
from rosejax.raster.rasterize import count_intersections
from rosejax.core.types import Camera, Gaussians


class RenderOutput(eqx.Module):
    color: Float[Array, "H W 3"]
    depth: Float[Array, "H W"]  # expected depth sum_i w_i z_i, not normalised by alpha
    features: Float[Array, "H W d"]
    alpha: Float[Array, "H W"]  # sum_i w_i = 1 - final transmittance
    n_intersections: Int[Array, ""]  # (Gaussian, tile) pairs this view needs
    overflow: Bool[Array, ""]  # capacity was too small: every output is NaN


def _projected_extent(gaussians, world_to_camera, camera):
    proj = project(gaussians, world_to_camera, camera)
    return proj, footprint_extent(proj)


def _count_jax(gaussians, world_to_camera, camera):
    proj, ext = _projected_extent(gaussians, world_to_camera, camera)
    return count_intersections(proj.means2d, ext, proj.visible, camera.width, camera.height)


@jax.jit
def required_capacity(gaussians: Gaussians, world_to_camera: Float[Array, "4 4"], camera: Camera) -> Int[Array, ""]:
    """Number of (Gaussian, tile) intersections ``render`` needs for this view."""
    if native.render_native_applies(gaussians, world_to_camera, camera):
        # the projection that render_with_capacity runs on the CPU: the very same boxes
        return jax.lax.platform_dependent(gaussians, world_to_camera, camera, cpu=native.count_native,
                                          default=_count_jax)
    return _count_jax(gaussians, world_to_camera, camera)


def capacity_for(n_intersections: int) -> int:
    """Buffer size for ``n`` intersections: the next power of two (so growth re-compiles rarely)."""
    return max(1024, 1 << int(max(n_intersections, 1) - 1).bit_length())


@functools.partial(jax.jit, static_argnames=("capacity",))
def render_with_capacity(
    gaussians: Gaussians,
    world_to_camera: Float[Array, "4 4"],
    camera: Camera,
    background: Float[Array, "3"] | None = None,
    *,
    capacity: int,
) -> RenderOutput:
    """``render`` with a fixed intersection buffer: usable inside jit, vmap, grad and scan.

    If the view needs more than ``capacity`` intersections, ``overflow`` is True and every
    output is NaN, so the shortfall can never pass silently; grow with ``capacity_for``.
    """
    world_to_camera = jnp.asarray(world_to_camera)
    if native.render_native_applies(gaussians, world_to_camera, camera):
        # on the CPU the whole render (projection, binning, compositing and their backward) is
        # one C call each way; elsewhere the JAX projection and compositing
        color, depth, features, t_final, n_isect = jax.lax.platform_dependent(
            gaussians, world_to_camera, camera,
            cpu=lambda g, w2c, cam: native.render_native(g, w2c, cam, capacity),
            default=lambda g, w2c, cam: _render_jax(g, w2c, cam, capacity))
    else:
        color, depth, features, t_final, n_isect = _render_jax(gaussians, world_to_camera, camera, capacity)
    if background is not None:
        color = color + t_final[..., None] * jnp.asarray(background, jnp.float32)
    overflow = n_isect > capacity
    poison = jnp.where(overflow, jnp.nan, 0.0)
    return RenderOutput(
        color=color + poison,
        depth=depth + poison,
        features=features + poison,
        alpha=1.0 - t_final + poison,
        n_intersections=n_isect,
        overflow=overflow,
    )


def _render_jax(gaussians, world_to_camera, camera, capacity):
    """The render with the JAX projection: color (no background), depth, features, T_final and
    the required capacity. Its binning and compositing are the C ones on the CPU when the
    library is built (ROSEJAX_NATIVE=0 turns them off), pure JAX elsewhere; an empty map is
    handled there too."""
    w, h = camera.width, camera.height
    proj, ext = _projected_extent(gaussians, world_to_camera, camera)
    bins = native.bin_auto(proj.means2d, proj.depths, ext, proj.visible, w, h, capacity)
    d = gaussians.features.shape[1]
    values = jnp.concatenate([gaussians.colors, proj.depths[:, None], gaussians.features], axis=1)
    acc, t_final = native.composite_auto(proj.means2d, proj.conics, proj.opacities, values, bins, w, h)
    return acc[..., :3], acc[..., 3], acc[..., 4 : 4 + d], t_final, bins.n_intersections


def _is_traced(*trees) -> bool:
    return any(isinstance(x, jax.core.Tracer) for t in trees for x in jax.tree_util.tree_leaves(t))


def validate_inputs(gaussians: Gaussians, world_to_camera, camera: Camera) -> None:
    """Clear errors for wrong shapes (always) and NaNs / bad intrinsics (when values are concrete)."""
    n = gaussians.means.shape[0] if gaussians.means.ndim == 2 else -1
    expect = {
        "means": (n, 3),
        "log_scales": (n, 3),
        "quats": (n, 4),
        "opacity_logits": (n,),
        "colors": (n, 3),
    }
    for name, shape in expect.items():
        got = tuple(getattr(gaussians, name).shape)
        if n < 0 or got != shape:
            raise InputError(f"Gaussians.{name} has shape {got}, expected {shape} (N = {n})")
    if gaussians.features.ndim != 2 or gaussians.features.shape[0] != n:
        raise InputError(f"Gaussians.features has shape {tuple(gaussians.features.shape)}, expected ({n}, d) with d >= 0")
    if tuple(jnp.shape(world_to_camera)) != (4, 4):
        raise InputError(f"world_to_camera has shape {tuple(jnp.shape(world_to_camera))}, expected (4, 4)")
    if camera.width < 1 or camera.height < 1:
        raise InputError(f"camera size {camera.width}x{camera.height} must be at least 1x1")
    if _is_traced(gaussians, world_to_camera, camera):
        return
    for name in ("fx", "fy"):
        val = float(getattr(camera, name))
        if not np.isfinite(val) or val <= 0:
            raise InputError(f"camera.{name} = {val}, expected a positive finite focal length in pixels")
    for name in ("cx", "cy"):
        if not np.isfinite(float(getattr(camera, name))):
            raise InputError(f"camera.{name} is not finite")
    for name in ("means", "log_scales", "quats", "opacity_logits", "colors", "features"):
        if not bool(jnp.all(jnp.isfinite(getattr(gaussians, name)))):
            raise InputError(f"Gaussians.{name} contains NaN or inf")
    if not bool(jnp.all(jnp.isfinite(jnp.asarray(world_to_camera)))):
        raise InputError("world_to_camera contains NaN or inf")
    if n > 0 and bool(jnp.any(jnp.linalg.norm(gaussians.quats, axis=-1) == 0)):
        raise InputError("Gaussians.quats has a zero quaternion; expected non-zero (w, x, y, z)")


def render(
    gaussians: Gaussians,
    world_to_camera: Float[Array, "4 4"],
    camera: Camera,
    background: Float[Array, "3"] | None = None,
    *,
    capacity: int | None = None,
    check: bool = True,
) -> RenderOutput:
    """Render color (H,W,3), expected depth (H,W), features (H,W,d) and alpha (H,W).

    Exact 3DGS semantics (EWA splatting with 0.3 px^2 dilation, alpha clamp 0.99, alpha floor
    1/255, near plane 0.01, front-to-back by centre depth, transmittance floor 1e-4), and
    differentiable with respect to every Gaussian field, the pose and the intrinsics.

    Called eagerly, the intersection buffer is sized for the view (the next power of two, so it
    re-compiles only when it grows). Inside jit pass ``capacity`` (see ``required_capacity`` /
    ``capacity_for``); a view that needs more returns NaNs and ``overflow = True``.
    """
    if check:
        validate_inputs(gaussians, world_to_camera, camera)
    world_to_camera = jnp.asarray(world_to_camera, jnp.float32)
    if capacity is None:
        if _is_traced(gaussians, world_to_camera, camera):
            raise InputError(
                "render() inside jit needs a static capacity=...; use rosejax.raster.render_with_capacity "
                "with capacity_for(required_capacity(...)) computed outside"
            )
        capacity = capacity_for(int(required_capacity(gaussians, world_to_camera, camera)))
    return render_with_capacity(gaussians, world_to_camera, camera, background, capacity=capacity)
