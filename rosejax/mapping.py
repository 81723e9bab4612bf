"""Gaussian mapping: seeding from depth, densification, pruning and the Adam map update.

The map update minimises the colour and depth terms of paper Eq. 10-13 off the motion mask
(``static`` weights); the semantic, multi-view-consistency and occlusion terms join it with the
dynamic-scene machinery. Host-side functions change the NUMBER of Gaussians (seeding,
densification, pruning) and so sit outside jit; ``map_step`` is pure and jitted.
"""

from __future__ import annotations

import dataclasses
import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Bool, Float, Int

from rosejax.geometry.warp import backproject, centre_pixels
from rosejax.losses import weighted_l1
from rosejax.render import capacity_for, render_with_capacity, required_capacity
from rosejax.types import Camera, Gaussians

#: seeded Gaussians start with this opacity logit (sigmoid(2) = 0.88)
SEED_OPACITY_LOGIT: float = 2.0
#: a seeded Gaussian's radius relative to the footprint of its pixel block
SEED_SIZE_FACTOR: float = 0.6


@dataclasses.dataclass(frozen=True)
class MappingConfig:
    lr_means: float = 2e-4
    lr_log_scales: float = 5e-3
    lr_quats: float = 1e-3
    lr_opacity_logits: float = 5e-2
    lr_colors: float = 5e-3
    lr_features: float = 1e-3
    w_depth: float = 0.2
    #: Gaussians more transparent than this are pruned
    prune_opacity: float = 0.005
    #: Gaussians larger than this fraction of their distance to the camera are pruned
    prune_relative_size: float = 0.2

    def learning_rates(self) -> dict[str, float]:
        return {f.name: getattr(self, f"lr_{f.name}") for f in dataclasses.fields(Gaussians)}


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
        z = dep[v, u]
        cam = np.asarray(backproject(np.stack([u, v], -1).astype(np.float32), z, K))
        pts.append(cam @ pose[:3, :3].T + pose[:3, 3])
        cols.append(img[v, u] / 255.0)
        sizes.append(z / K[0, 0] * stride * SEED_SIZE_FACTOR)
        feats.append(np.zeros((len(z), feature_dim)) if features is None else features[i][v, u])
    pts, cols, sizes, feats = map(np.concatenate, (pts, cols, sizes, feats))
    n = len(pts)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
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
    tol = np.log1p(tolerance)
    return ((depth > 0) & (map_depth > 0) & static
            & (np.abs(np.log(np.maximum(map_depth, 1e-9) / np.maximum(depth, 1e-9))) > tol))


@jax.jit
def in_free_space(means: Float[Array, "M 3"], w2c: Float[Array, "4 4"], K: Float[Array, "3 3"],
                  depth: Float[Array, "H W"], margin) -> Bool[Array, " M"]:
    """Space carving: Gaussians whose centre projects onto a pixel of the view ``w2c`` with an
    observed depth d > 0 (``depth`` (H, W), 0: none) and lies nearer than (1 - margin) x d, i.e.
    in the free space between the camera and the surface the view saw."""
    u, v, z, inside = centre_pixels(means, w2c, K, depth.shape)
    d = depth[v, u]
    return inside & (d > 0) & (z < (1.0 - margin) * d)


def in_free_space_reference(means, w2c, K, depth, margin) -> np.ndarray:
    """Slow per-Gaussian reference of :func:`in_free_space` (numpy, float64)."""
    out = np.zeros(len(means), bool)
    T = np.asarray(w2c, np.float64)
    for i, m in enumerate(np.asarray(means, np.float64)):
        x, y, z = T[:3, :3] @ m + T[:3, 3]
        if z <= 1e-6:
            continue
        u, v = int(np.round(K[0, 0] * x / z + K[0, 2])), int(np.round(K[1, 1] * y / z + K[1, 2]))
        if 0 <= u < depth.shape[1] and 0 <= v < depth.shape[0]:
            out[i] = depth[v, u] > 0 and z < (1.0 - margin) * depth[v, u]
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
    see the background through (measured on one teddy_walker_dev map: the walker rebuilt at 0.2-0.3x
    the depth of the background behind it); a static surface is seen through by no view."""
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


def concat(a: Gaussians, b: Gaussians) -> Gaussians:
    return jax.tree_util.tree_map(lambda x, y: jnp.concatenate([x, y]), a, b)


def select(g: Gaussians, keep: np.ndarray) -> Gaussians:
    idx = np.nonzero(np.asarray(keep))[0]
    return jax.tree_util.tree_map(lambda x: x[idx], g)


def prune_mask(g: Gaussians, c2w_list, cfg: MappingConfig) -> np.ndarray:
    """Gaussians to keep: opaque enough, and not huge relative to their nearest camera distance."""
    opacity = np.asarray(jax.nn.sigmoid(g.opacity_logits))
    size = np.exp(np.asarray(g.log_scales)).max(1)
    means = np.asarray(g.means)
    centres = np.asarray([c[:3, 3] for c in c2w_list])
    dist = np.min(np.linalg.norm(means[:, None, :] - centres[None], axis=-1), axis=1)
    return (opacity >= cfg.prune_opacity) & (size <= cfg.prune_relative_size * np.maximum(dist, 1e-6))


def densify_mask(render_alpha, render_depth, depth, invalid, *, tau_sil: float = 0.5,
                 depth_ratio: float = 0.8) -> np.ndarray:
    """Pixels that need new Gaussians: the map is transparent there (alpha < tau_sil), or the
    observed depth is well in front of what the map renders (depth < depth_ratio x rendered)."""
    alpha = np.asarray(render_alpha)
    rdepth = np.asarray(render_depth) / np.maximum(alpha, 1e-6)
    d = np.asarray(depth)
    front = (d > 0) & (alpha >= tau_sil) & (d < depth_ratio * rdepth)
    return ((alpha < tau_sil) | front) & (d > 0) & ~np.asarray(invalid)


def _mapping_loss(g, w2c, rgb, depth, static, camera: Camera, capacity: int, w_depth: float):
    out = render_with_capacity(g, w2c, camera, capacity=capacity)
    l_color = weighted_l1(out.color, rgb, static)
    l_depth = weighted_l1(out.depth, depth, static * (depth > 0))
    return l_color + w_depth * l_depth, out.overflow


def fit(g: Gaussians, views, camera: Camera, iters: int, log=None, cfg: MappingConfig = MappingConfig()) -> Gaussians:
    """Adam on every Gaussian field, cycling through ``views`` = [(w2c, rgb, depth, static)].

    The intersection buffer is sized for the initial map (x2) and doubles, with one
    re-compile, whenever a step reports overflow; that step is then redone.
    """
    labels = Gaussians(*(f.name for f in dataclasses.fields(Gaussians)))
    opt = optax.multi_transform({k: optax.adam(lr) for k, lr in cfg.learning_rates().items()}, labels)
    state = opt.init(g)
    cap = capacity_for(2 * max(int(required_capacity(g, v[0], camera)) for v in views))

    def make_step(capacity):
        @jax.jit
        def step(g, state, w2c, rgb, depth, static):
            (loss, overflow), grads = jax.value_and_grad(_mapping_loss, has_aux=True)(
                g, w2c, rgb, depth, static, camera, capacity, cfg.w_depth)
            updates, state = opt.update(grads, state, g)
            return optax.apply_updates(g, updates), state, loss, overflow
        return step

    step = make_step(cap)
    t0 = time.perf_counter()
    it = 0
    while it < iters:
        w2c, rgb, depth, static = views[it % len(views)]
        new_g, new_state, loss, overflow = step(g, state, w2c, rgb, depth, static)
        if bool(overflow):
            cap *= 2
            step = make_step(cap)
            continue
        g, state = new_g, new_state
        if log is not None and (it % 20 == 0 or it == iters - 1):
            log(f"  iter {it:4d}  loss {float(loss):.4f}  ({time.perf_counter() - t0:.1f} s)")
        it += 1
    return g
