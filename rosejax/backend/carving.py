"""Free-space carving: Gaussians that lie in front of a surface a view observed are in space that
view saw through (online, after each keyframe; and against the wide-baseline depths before the
final fit). The JAX tests sit beside their slow numpy references."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from rosejax.geometry.warp import centre_pixels


@jax.jit
def in_free_space(means: Float[Array, "M 3"], w2c: Float[Array, "4 4"], K: Float[Array, "3 3"],
                  depth: Float[Array, "H W"], margin) -> Bool[Array, " M"]:
    """Space carving: Gaussians whose centre projects onto a pixel of the view ``w2c`` with an
    observed depth d > 0 (``depth`` (H, W), 0: none) and lies nearer than (1 - margin) x d, i.e.
    in the free space between the camera and the surface the view saw."""
    u, v, z, inside = centre_pixels(means, w2c, K, depth.shape)
    d = depth[v, u]
    return inside & (d > 0) & (z < (1.0 - margin) * d)


def centre_pixels_reference(means, w2c, K, size: tuple[int, int]):
    """The slow references' loop: (i, u, v, z) for each centre in front of the view that lands
    inside its (height, width) ``size`` (numpy, float64)."""
    T = np.asarray(w2c, np.float64)
    for i, m in enumerate(np.asarray(means, np.float64)):
        x, y, z = T[:3, :3] @ m + T[:3, 3]
        if z <= 1e-6:
            continue
        u, v = int(np.round(K[0, 0] * x / z + K[0, 2])), int(np.round(K[1, 1] * y / z + K[1, 2]))
        if 0 <= u < size[1] and 0 <= v < size[0]:
            yield i, u, v, z


def in_free_space_reference(means, w2c, K, depth, margin) -> np.ndarray:
    """Slow per-Gaussian reference of :func:`in_free_space` (numpy, float64)."""
    out = np.zeros(len(means), bool)
    for i, u, v, z in centre_pixels_reference(means, w2c, K, depth.shape):
        out[i] = depth[v, u] > 0 and z < (1.0 - margin) * depth[v, u]
    return out


@jax.jit
def on_static_surface(means: Float[Array, "M 3"], w2c: Float[Array, "4 4"], K: Float[Array, "3 3"],
                      depth: Float[Array, "H W"], static: Bool[Array, "H W"], margin) -> Bool[Array, " M"]:
    """Gaussians that a view saw as static surface: the centre projects onto a static pixel with
    an observed depth d > 0 (``depth`` (H, W), 0: none) and lies within the carving margin of it,
    (1 - margin) d <= z <= d / (1 - margin): neither in the free space in front nor hidden behind."""
    u, v, z, inside = centre_pixels(means, w2c, K, depth.shape)
    d = depth[v, u]
    return inside & static[v, u] & (d > 0) & (z >= (1.0 - margin) * d) & ((1.0 - margin) * z <= d)


def on_static_surface_reference(means, w2c, K, depth, static, margin) -> np.ndarray:
    """Slow per-Gaussian reference of :func:`on_static_surface` (numpy, float64)."""
    out = np.zeros(len(means), bool)
    for i, u, v, z in centre_pixels_reference(means, w2c, K, depth.shape):
        d = depth[v, u]
        out[i] = bool(static[v, u]) and d > 0 and (1.0 - margin) * d <= z <= d / (1.0 - margin)
    return out


def carving_depth(depth: np.ndarray, confidence: np.ndarray, min_confidence: float, edge_px: int) -> np.ndarray:
    """The depth a view may carve with (H, W; 0: none): its confident pixels, each replaced by the
    least depth within ``edge_px`` (0 spreads too). At a depth edge the Gaussians of the nearer
    side whose centres project a pixel or two onto the farther side are not in free space then:
    without it every keyframe would erode the silhouettes of near objects by its pose and depth
    error."""
    d = np.where(np.asarray(confidence) >= min_confidence, np.asarray(depth, np.float32), 0.0).astype(np.float32)
    if edge_px > 0:
        d = cv2.erode(d, np.ones((2 * edge_px + 1,) * 2, np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return d


@jax.jit
def seen_through(means: Float[Array, "M 3"], anchor: Int[Array, " M"], frame: int, w2c_new: Float[Array, "4 4"],
                 depth_new: Float[Array, "H W"], w2c_old: Float[Array, "N 4 4"], depth_old: Float[Array, "N H W"],
                 K: Float[Array, "3 3"], margin: float) -> Bool[Array, " M"]:
    """Gaussians that a keyframe saw through (online free-space carving), both ways: those of other
    keyframes inside the free space of the new keyframe ``frame`` (``depth_new``), and those the new
    keyframe spawned (``anchor == frame``) inside the free space of any of the earlier keyframes
    (``w2c_old``, ``depth_old``). A mover that the mask missed leaves Gaussians where other views
    see the background through; a static surface is seen through by no view."""
    own = anchor == frame
    hit = ~own & in_free_space(means, w2c_new, K, depth_new, margin)
    if w2c_old.shape[0]:
        old = jax.vmap(lambda T, d: in_free_space(means, T, K, d, margin))(w2c_old, depth_old)
        hit = hit | (own & jnp.any(old, axis=0))
    return hit


def seen_through_reference(means, anchor, frame, w2c_new, depth_new, w2c_old, depth_old, K, margin) -> np.ndarray:
    """Slow reference of :func:`seen_through` (per view, on :func:`in_free_space_reference`)."""
    own = np.asarray(anchor) == frame
    hit = ~own & in_free_space_reference(means, w2c_new, K, depth_new, margin)
    for T, d in zip(w2c_old, depth_old):
        hit |= own & in_free_space_reference(means, T, K, d, margin)
    return hit
