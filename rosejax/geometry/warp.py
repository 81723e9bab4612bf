"""Depth-based pixel warping between views (paper Eq. 5), view overlap (used by Eq. 4) and
bilinear sampling of an image at warped pixel coordinates (used by Eq. 9).

    p_i->j = pi(K_j (R_ji D(p_i) K_i^-1 p_i + t_ji))

All functions are pure JAX (jit-compatible, differentiable in depth, intrinsics and pose).

Conventions (DESIGN.md): OpenCV camera frame (x right, y down, z forward); the pixel at
(row v, column u) has its centre at image coordinates (u, v); u = fx x / z + cx. ``T_ji`` is a
(4, 4) rigid transform taking camera-i coordinates to camera-j coordinates
(``T_ji = w2c_j @ c2w_i``). An image of size ``(width, height)`` covers
``[-0.5, width - 0.5] x [-0.5, height - 0.5]``. Depth is the camera-frame z (not the ray length);
depth <= 0 marks a pixel without depth.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from rosejax.core.constants import NEAR_PLANE

#: points at or behind this camera-frame depth (same unit as the depth map) do not project:
#: the rasterizer's near plane, so that a warp and a render agree on what is visible
MIN_DEPTH: float = NEAR_PLANE


class WarpResult(NamedTuple):
    """A depth map of view i warped into view j (all (H, W) at view i's resolution)."""

    coords: Float[Array, "H W 2"]  # (u, v) target pixel coordinates in view j
    depth: Float[Array, "H W"]  # camera-j depth of each pixel's 3D point
    valid: Bool[Array, "H W"]  # depth_i > 0 and in front of camera j
    in_image: Bool[Array, "H W"]  # valid and landing inside view j


def pixel_grid(height: int, width: int, dtype=jnp.float32) -> Float[Array, "H W 2"]:
    """Pixel-centre coordinates (u, v) of an image, (H, W, 2)."""
    v, u = jnp.meshgrid(jnp.arange(height, dtype=dtype), jnp.arange(width, dtype=dtype),
                        indexing="ij")
    return jnp.stack([u, v], axis=-1)


def backproject(uv: Float[Array, "... 2"], depth: Float[Array, "..."],
                K: Float[Array, "3 3"]) -> Float[Array, "... 3"]:
    """Pixels (u, v) at camera-frame depth z -> camera-frame points D(p) K^-1 p."""
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * (uv[..., 1] - K[1, 2]) / K[1, 1]) / K[0, 0]
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    return jnp.stack([x * depth, y * depth, depth], axis=-1)


def apply3(M: Float[Array, "3 3"], x: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """M @ x for every (..., 3) vector, written out per component: XLA's CPU dot for a 3-long
    contraction over a dense image is ~5x slower than these fused multiply-adds (measured)."""
    return jnp.stack([x[..., 0] * M[i, 0] + x[..., 1] * M[i, 1] + x[..., 2] * M[i, 2] for i in range(3)], axis=-1)


def project(points: Float[Array, "... 3"], K: Float[Array, "3 3"]
            ) -> tuple[Float[Array, "... 2"], Float[Array, "..."]]:
    """Camera-frame points -> (pixel coordinates (u, v), depth z). z <= MIN_DEPTH projects
    with z clamped (finite, differentiable); callers mask those points with their z."""
    z = points[..., 2]
    zs = jnp.maximum(z, MIN_DEPTH)
    p = apply3(K, points / zs[..., None])
    return p[..., :2], z


def transform(T: Float[Array, "4 4"], points: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """Apply a rigid (4, 4) transform to (..., 3) points."""
    return apply3(T[:3, :3], points) + T[:3, 3]


def transfer_pixels(uv_i: Float[Array, "... 2"], depth_i: Float[Array, "..."],
                    K_i: Float[Array, "3 3"], K_j: Float[Array, "3 3"], T_ji: Float[Array, "4 4"]
                    ) -> tuple[Float[Array, "... 2"], Float[Array, "..."]]:
    """Eq. 5 for arbitrary pixels: (u, v) in view i with depth -> ((u, v) in view j, depth_j).

    ``project(transform(T_ji, backproject(uv_i, depth_i, K_i)), K_j)``, written out per component:
    the stacked (..., 3) intermediates made XLA's CPU code ~2x slower on dense images (measured:
    the masks' rigid residual of 5 flows at 320x240, see tests/geometry/test_geometry.py for the equality)."""
    u, v, d = uv_i[..., 0], uv_i[..., 1], depth_i
    y = (v - K_i[1, 2]) / K_i[1, 1]
    x = (u - K_i[0, 2] - K_i[0, 1] * y) / K_i[0, 0]
    X, Y = x * d, y * d
    R, t = T_ji[:3, :3], T_ji[:3, 3]
    Xj = R[0, 0] * X + R[0, 1] * Y + R[0, 2] * d + t[0]
    Yj = R[1, 0] * X + R[1, 1] * Y + R[1, 2] * d + t[1]
    Zj = R[2, 0] * X + R[2, 1] * Y + R[2, 2] * d + t[2]
    zs = jnp.maximum(Zj, MIN_DEPTH)
    a, b, c = Xj / zs, Yj / zs, Zj / zs
    uj = K_j[0, 0] * a + K_j[0, 1] * b + K_j[0, 2] * c
    vj = K_j[1, 0] * a + K_j[1, 1] * b + K_j[1, 2] * c
    return jnp.stack([uj, vj], axis=-1), Zj


def centre_pixels(means: Float[Array, "M 3"], w2c: Float[Array, "4 4"], K: Float[Array, "3 3"],
                  size: tuple[int, int]) -> tuple[Array, Array, Float[Array, " M"], Bool[Array, " M"]]:
    """Nearest pixel of each point in a view: (u (M,) int32 column, v (M,) int32 row, camera z
    (M,), inside (M,): in front of the camera and inside the (height, width) ``size``); u, v are
    clipped into the image, so ``image[v, u]`` is safe (and meaningful where inside)."""
    h, w = size
    p = means @ w2c[:3, :3].T + w2c[:3, 3]
    z = jnp.where(p[:, 2] > 1e-6, p[:, 2], 1.0)
    u = jnp.round(K[0, 0] * p[:, 0] / z + K[0, 2]).astype(jnp.int32)
    v = jnp.round(K[1, 1] * p[:, 1] / z + K[1, 2]).astype(jnp.int32)
    inside = (p[:, 2] > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    return jnp.clip(u, 0, w - 1), jnp.clip(v, 0, h - 1), p[:, 2], inside


def inside_image(uv: Float[Array, "... 2"], size: tuple[int, int]) -> Bool[Array, "..."]:
    """Whether (u, v) lies in an image of ``size = (width, height)`` (edges included)."""
    w, h = size
    return ((uv[..., 0] >= -0.5) & (uv[..., 0] <= w - 0.5)
            & (uv[..., 1] >= -0.5) & (uv[..., 1] <= h - 0.5))


def warp_depth(depth_i: Float[Array, "H W"], K_i: Float[Array, "3 3"], K_j: Float[Array, "3 3"],
               T_ji: Float[Array, "4 4"], size_j: tuple[int, int]) -> WarpResult:
    """Eq. 5 for a whole depth map of view i: where each pixel lands in view j.

    size_j = (width, height) of view j, static (it only enters comparisons, but keep it a
    Python tuple under jit: ``jax.jit(warp_depth, static_argnames="size_j")``).
    """
    h, w = depth_i.shape
    uv_j, z_j = transfer_pixels(pixel_grid(h, w, depth_i.dtype), depth_i, K_i, K_j, T_ji)
    valid = (depth_i > 0) & (z_j > MIN_DEPTH)
    return WarpResult(uv_j, z_j, valid, valid & inside_image(uv_j, size_j))


def overlap_ratio(depth_i: Float[Array, "H W"], K_i: Float[Array, "3 3"], K_j: Float[Array, "3 3"],
                  T_ji: Float[Array, "4 4"], size_j: tuple[int, int]) -> Float[Array, ""]:
    """O(I_i, I_j) of Eq. 4: fraction of view i's pixels with depth that land inside view j
    (in front of camera j). 0 when view i has no depth at all."""
    has_depth = depth_i > 0
    warped = warp_depth(depth_i, K_i, K_j, T_ji, size_j)
    n = jnp.sum(has_depth)
    return jnp.where(n > 0, jnp.sum(warped.in_image) / jnp.maximum(n, 1), 0.0)


def sample_bilinear(image: Float[Array, "H W *C"], uv: Float[Array, "*P 2"]) -> Float[Array, "*P *C"]:
    """Bilinear interpolation of ``image`` at pixel coordinates (u, v) (pixel centres at integers),
    edge pixels replicated outside the image (mask those points with :func:`inside_image`).
    Differentiable in the image values and in ``uv`` (piecewise)."""
    h, w = image.shape[:2]
    u = jnp.clip(uv[..., 0], 0.0, w - 1.0)
    v = jnp.clip(uv[..., 1], 0.0, h - 1.0)
    u0 = jnp.clip(jnp.floor(u), 0, max(w - 2, 0)).astype(jnp.int32)
    v0 = jnp.clip(jnp.floor(v), 0, max(h - 2, 0)).astype(jnp.int32)
    u1, v1 = jnp.minimum(u0 + 1, w - 1), jnp.minimum(v0 + 1, h - 1)
    fu, fv = u - u0, v - v0
    extra = (None,) * (image.ndim - 2)
    fu, fv = fu[(...,) + extra], fv[(...,) + extra]
    top = image[v0, u0] * (1 - fu) + image[v0, u1] * fu
    bottom = image[v1, u0] * (1 - fu) + image[v1, u1] * fu
    return top * (1 - fv) + bottom * fv


def sample_bilinear_reference(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Slow, obvious per-point numpy reference of :func:`sample_bilinear`."""
    image = np.asarray(image, np.float64)
    h, w = image.shape[:2]
    pts = np.asarray(uv, np.float64).reshape(-1, 2)
    out = []
    for u, v in pts:
        u, v = min(max(u, 0.0), w - 1.0), min(max(v, 0.0), h - 1.0)
        acc = 0.0
        for vi in range(h):
            for ui in range(w):
                wt = max(0.0, 1 - abs(u - ui)) * max(0.0, 1 - abs(v - vi))  # the tent kernel
                acc = acc + wt * image[vi, ui]
        out.append(acc)
    return np.asarray(out).reshape(np.shape(uv)[:-1] + image.shape[2:])


def warp_depth_reference(depth_i: np.ndarray, K_i: np.ndarray, K_j: np.ndarray, T_ji: np.ndarray,
                         size_j: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Slow, obvious per-pixel numpy reference of :func:`warp_depth`: (coords, depth, in_image)."""
    h, w = depth_i.shape
    K_i_inv = np.linalg.inv(np.asarray(K_i, np.float64))
    R, t = np.asarray(T_ji, np.float64)[:3, :3], np.asarray(T_ji, np.float64)[:3, 3]
    coords = np.zeros((h, w, 2))
    depth = np.zeros((h, w))
    inside = np.zeros((h, w), bool)
    for v in range(h):
        for u in range(w):
            d = float(depth_i[v, u])
            X_j = R @ (d * (K_i_inv @ np.array([u, v, 1.0]))) + t
            z = X_j[2]
            p = np.asarray(K_j, np.float64) @ (X_j / max(z, MIN_DEPTH))
            coords[v, u] = p[:2]
            depth[v, u] = z
            inside[v, u] = (d > 0 and z > MIN_DEPTH and -0.5 <= p[0] <= size_j[0] - 0.5
                            and -0.5 <= p[1] <= size_j[1] - 0.5)
    return coords, depth, inside
