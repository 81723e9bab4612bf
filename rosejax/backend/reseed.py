"""Seeding Gaussians on a depth map (the wide-baseline reseed before the final fit, and the tests'
map builders): one isotropic Gaussian per pixel block on the surface, and the test of where
the map's surface is off a new depth."""

from __future__ import annotations

import jax
import numpy as np

from rosejax.core.types import Gaussians

#: seeded Gaussians start with this opacity logit (sigmoid(2) = 0.88)
SEED_OPACITY_LOGIT: float = 2.0
#: a seeded Gaussian's radius relative to the footprint of its pixel block
SEED_SIZE_FACTOR: float = 0.6


def seed_from_depth(rgb, depth, invalid, c2w, K, stride: int, feature_dim: int = 1,
                    features=None) -> Gaussians:
    """One isotropic Gaussian per stride x stride block of valid pixels, on the depth surface.

    rgb (T, H, W, 3) uint8; depth (T, H, W) metres; invalid (T, H, W) bool (e.g. the motion
    mask: no Gaussian is spawned there); c2w (T, 4, 4); K (3, 3). features (T, H, W, feature_dim)
    or None: the Gaussians' semantic features start at their pixel's (else at 0, for a fit that
    has the feature term to bring them there).
    """
    pts, cols, sizes, feats = [], [], [], []
    for i, (img, dep, bad, pose) in enumerate(zip(rgb, depth, invalid, c2w)):
        v, u = np.mgrid[stride // 2 : img.shape[0] : stride, stride // 2 : img.shape[1] : stride]
        keep = ~bad[v, u] & (dep[v, u] > 0) & np.isfinite(dep[v, u])
        u, v = u[keep], v[keep]
        z = dep[v, u].astype(np.float64)
        # numpy, not the JAX backproject: eager JAX compiles once per point count, and a long
        # clip's reseed has a new count per keyframe (a compile cache that grows with the clip)
        y = (v - K[1, 2]) / K[1, 1]
        cam = np.stack([(u - K[0, 2] - K[0, 1] * y) / K[0, 0] * z, y * z, z], -1)
        pts.append(cam @ pose[:3, :3].T + pose[:3, 3])
        cols.append(img[v, u] / 255.0)
        sizes.append(z / K[0, 0] * stride * SEED_SIZE_FACTOR)
        feats.append(np.zeros((len(z), feature_dim)) if features is None else features[i][v, u])
    pts, cols, sizes, feats = map(np.concatenate, (pts, cols, sizes, feats))
    n = len(pts)
    # cast on the host and device_put: jnp.asarray compiles a copy (or a convert) per new shape
    f32 = lambda a: jax.device_put(np.asarray(a, np.float32))  # noqa: E731
    return Gaussians(
        means=f32(pts),
        log_scales=f32(np.repeat(np.log(sizes)[:, None], 3, 1)),
        quats=f32(np.tile([1.0, 0, 0, 0], (n, 1))),
        opacity_logits=f32(np.full(n, SEED_OPACITY_LOGIT)),
        colors=f32(cols),
        features=f32(feats),
    )


def depth_is_off(depth, map_depth, static, tolerance: float) -> np.ndarray:
    """(H, W) bool: static pixels (``static`` (H, W) bool) where the map's surface ``map_depth``
    (H, W; 0: the map is transparent) is further than ``tolerance`` (relative, in log depth) from
    ``depth`` (H, W; 0: none)."""
    return (depth > 0) & (map_depth > 0) & static & ~_within(map_depth, depth, tolerance)


def _within(a, b, tolerance: float):
    """Whether depths ``a`` are within ``tolerance`` (relative, in log depth) of depths ``b``."""
    return np.abs(np.log(np.maximum(a, 1e-9) / np.maximum(b, 1e-9))) <= np.log1p(tolerance)


def seeded_before(means: np.ndarray, w2c: np.ndarray, K: np.ndarray, depth: np.ndarray, stride: int,
                  tolerance: float) -> np.ndarray:
    """(H, W) bool: the pixels of ``depth`` (H, W; 0: none) whose stride x stride seed block (the
    blocks of :func:`seed_from_depth`) already holds one of the points ``means`` (P, 3, world)
    within ``tolerance`` (relative, in log depth) of the depth at the block's seed pixel. The
    reseed seeds its keyframes one after another: a surface that an earlier keyframe seeded is
    not seeded again by every keyframe that sees it."""
    h, w = depth.shape
    out = np.zeros((h, w), bool)
    if len(means) == 0:
        return out
    p = means @ w2c[:3, :3].T + w2c[:3, 3]
    z = p[:, 2]
    front = z > 1e-9
    p, z = p[front], z[front]
    u = K[0, 0] * p[:, 0] / z + K[0, 1] * p[:, 1] / z + K[0, 2]
    v = K[1, 1] * p[:, 1] / z + K[1, 2]
    # pixel centres at integers: the pixel is round(u), its block that // stride
    bu, bv = np.floor((u + 0.5) / stride).astype(np.int64), np.floor((v + 0.5) / stride).astype(np.int64)
    nbu, nbv = (w - stride // 2 + stride - 1) // stride, (h - stride // 2 + stride - 1) // stride
    inside = (bu >= 0) & (bu < nbu) & (bv >= 0) & (bv < nbv)
    bu, bv, z = bu[inside], bv[inside], z[inside]
    su, sv = bu * stride + stride // 2, bv * stride + stride // 2  # the block's seed pixel
    d = depth[sv, su]
    near = (d > 0) & _within(z, d, tolerance)
    out[sv[near], su[near]] = True
    return out
