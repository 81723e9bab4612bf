"""Photometric, depth and semantic losses (paper Eq. 10-14), masked and normalised.

Every loss takes a per-pixel weight map ``w (H, W)`` that already folds in the silhouette
mask (alpha > tau_sil), the motion mask (dynamic pixels get 0) and, for depth, the pseudo-depth
confidence W; losses are weighted means over it, so they do not change scale with the mask.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

#: keeps the weighted means finite when a mask is empty
EPS: float = 1e-8


def weighted_l1(pred: Float[Array, "H W *C"], target: Float[Array, "H W *C"], w: Float[Array, "H W"]) -> Float[Array, ""]:
    err = jnp.abs(pred - target)
    if err.ndim == 3:
        err = jnp.mean(err, -1)
    return jnp.sum(err * w) / (jnp.sum(w) + EPS)


def exposure(color: Float[Array, "H W 3"], affine: Float[Array, "2"]) -> Float[Array, "H W 3"]:
    """Per-frame affine exposure compensation exp(a) * I + b (MonoGS-style)."""
    return jnp.exp(affine[0]) * color + affine[1]


def silhouette_weight(alpha: Float[Array, "H W"], tau_sil: float) -> Float[Array, "H W"]:
    """1 where the map is opaque enough to trust its render (alpha > tau_sil), else 0."""
    return (alpha > tau_sil).astype(jnp.float32)


def tracking_loss(
    render,  # RenderOutput of the map at the candidate pose
    rgb: Float[Array, "H W 3"],
    depth: Float[Array, "H W"] | None,
    depth_conf: Float[Array, "H W"] | None,
    features: Float[Array, "H W d"] | None,
    static: Float[Array, "H W"],  # 1 off the motion mask
    affine: Float[Array, "2"],
    *,
    tau_sil: float,
    w_color: float,
    w_depth: float,
    w_sem: float,
) -> Float[Array, ""]:
    """Paper Eq. 14: l_c L_color + l_d L_depth + l_s L_sem on the silhouette, off the motion mask."""
    w = silhouette_weight(render.alpha, tau_sil) * static
    loss = w_color * weighted_l1(exposure(render.color, affine), rgb, w)
    if depth is not None and w_depth > 0:
        wd = w * (depth > 0) * (1.0 if depth_conf is None else depth_conf)
        loss = loss + w_depth * weighted_l1(render.depth, depth, wd)
    if features is not None and w_sem > 0:
        loss = loss + w_sem * weighted_l1(render.features, features, w)
    return loss
