"""Photometric, depth and semantic losses (paper Eq. 8-14), masked and normalised.

Every loss takes a per-pixel weight map ``w (H, W)`` that already folds in the silhouette
mask (alpha > tau_sil), the motion mask (dynamic pixels get 0) and, for depth, the pseudo-depth
confidence W; losses are weighted means over it, so they do not change scale with the mask.

- Eq. 8 ``occlusion_loss`` (L_occ): colour and confidence-weighted depth L1 of keyframe k on its
  pixels that are static in k and hidden behind a mover in a later keyframe;
- Eq. 9 ``semantic_consistency_loss`` (L_sc): rendered features of view t warped into view j
  with t's rendered depth, against j's rendered features there (``semantic_consistency_terms``
  gives the per-pixel error and weight; ``semantic_consistency_reference`` is the slow numpy
  reference of the warp and the sampling);
- Eq. 11 L_sem and the colour / depth terms are ``weighted_l1`` with the right weights;
- Eq. 14 ``tracking_loss``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from rosejax.geometry.warp import (
    MIN_DEPTH,
    inside_image,
    pixel_grid,
    sample_bilinear,
    transfer_pixels,
)

#: keeps the weighted means finite when a mask is empty
EPS: float = 1e-8


def abs0(x: Float[Array, "*shape"]) -> Float[Array, "*shape"]:
    """|x| with the subgradient 0 at x = 0 (jnp.abs has 1 there): a residual that is exactly 0,
    such as an all-zero feature target rendered by all-zero features, pushes nothing."""
    return jnp.where(x == 0, 0.0, jnp.abs(x))


def weighted_l1(pred: Float[Array, "H W *C"], target: Float[Array, "H W *C"], w: Float[Array, "H W"]) -> Float[Array, ""]:
    err = abs0(pred - target)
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


def occlusion_loss(color: Float[Array, "H W 3"], depth: Float[Array, "H W"], rgb: Float[Array, "H W 3"],
                   depth_target: Float[Array, "H W"], confidence: Float[Array, "H W"],
                   occluded: Float[Array, "H W"], static: Float[Array, "H W"], w_depth: float) -> Float[Array, ""]:
    """Paper Eq. 8: L1 of the rendered colour (and, weighted by the confidence, the rendered depth)
    against keyframe k on its pixels that are static in k and occluded by a mover elsewhere
    (``occluded``: 1 on those pixels). 0 when there are none."""
    w = occluded * static
    loss = weighted_l1(color, rgb, w)
    if w_depth > 0:
        loss = loss + w_depth * weighted_l1(depth, depth_target, w * confidence * (depth_target > 0))
    return loss


def _landing_scale(size_from: tuple[int, int], size_to: tuple[int, int]):
    """Pixel-coordinate map between two resolutions of one image (centres at integers)."""
    sx, sy = size_to[0] / size_from[0], size_to[1] / size_from[1]
    return lambda uv: (uv + 0.5) * jnp.array([sx, sy], uv.dtype) - 0.5


def semantic_consistency_terms(
    feat_t: Float[Array, "H W d"],  # rendered features of view t
    depth_t: Float[Array, "H W"],  # rendered expected depth of view t (not normalised)
    alpha_t: Float[Array, "H W"],
    static_t: Float[Array, "H W"],  # 1 off t's motion mask
    K_t: Float[Array, "3 3"],
    feat_j: Float[Array, "h w d"],  # rendered features of view j (any resolution)
    alpha_j: Float[Array, "h w"],
    static_j: Float[Array, "Hj Wj"],  # 1 off j's motion mask, at the resolution K_j describes
    K_j: Float[Array, "3 3"],
    T_jt: Float[Array, "4 4"],  # camera t -> camera j
    tau_sil: float,
) -> tuple[Float[Array, "H W"], Float[Array, "H W"]]:
    """Per-pixel error |f_t(p) - f_j(p_t->j)| (mean over d) and its weight, for Eq. 9.

    p_t->j is Eq. 5 with t's rendered depth D_t / alpha_t; f_j, alpha_j are sampled bilinearly
    there (``feat_j``/``alpha_j`` may be rendered at a lower resolution than ``static_j``: the
    landing point is rescaled). The weight is 1 where p is static in t and on t's silhouette
    (alpha_t > tau_sil), p_t->j lands inside j in front of it, on j's silhouette, and every
    pixel of j's motion mask around it is static (the warped motion mask); else 0. The landing
    points and the weight carry no gradient; the error is differentiable in both renders.
    """
    h, w = depth_t.shape
    hj, wj = static_j.shape
    d = jax.lax.stop_gradient(depth_t / jnp.maximum(alpha_t, 1e-6))
    on_t = (alpha_t > tau_sil) & (static_t > 0.5) & (d > MIN_DEPTH)
    uv, z = transfer_pixels(pixel_grid(h, w, d.dtype), jnp.where(on_t, d, 1.0), K_t, K_j, T_jt)
    uv = jax.lax.stop_gradient(uv)
    inside = inside_image(uv, (wj, hj)) & (z > MIN_DEPTH)
    uv_r = _landing_scale((wj, hj), (feat_j.shape[1], feat_j.shape[0]))(uv)
    sampled = sample_bilinear(jnp.concatenate([feat_j, alpha_j[..., None]], -1), uv_r)
    f_j, a_j = sampled[..., :-1], jax.lax.stop_gradient(sampled[..., -1])
    s_j = sample_bilinear(static_j.astype(jnp.float32), uv)
    weight = (on_t & inside & (a_j > tau_sil) & (s_j > 0.999)).astype(jnp.float32)
    err = jnp.mean(abs0(feat_t - f_j), -1)
    return err, weight


def semantic_consistency_loss(feat_t, depth_t, alpha_t, static_t, K_t, feat_j, alpha_j, static_j, K_j, T_jt, *,
                              tau_sil: float) -> Float[Array, ""]:
    """Paper Eq. 9 (L_sc): the weighted mean of :func:`semantic_consistency_terms` (0 when no
    pixel qualifies)."""
    err, weight = semantic_consistency_terms(feat_t, depth_t, alpha_t, static_t, K_t, feat_j, alpha_j, static_j,
                                             K_j, T_jt, tau_sil)
    return jnp.sum(err * weight) / (jnp.sum(weight) + EPS)


def semantic_consistency_reference(feat_t, depth_t, alpha_t, static_t, K_t, feat_j, alpha_j, static_j, K_j, T_jt,
                                   tau_sil: float) -> tuple[np.ndarray, np.ndarray]:
    """Slow, obvious per-pixel numpy reference of :func:`semantic_consistency_terms`."""
    from rosejax.geometry.warp import sample_bilinear_reference

    def f(a):
        return np.asarray(a, np.float64)

    feat_t, depth_t, alpha_t, static_t, K_t = f(feat_t), f(depth_t), f(alpha_t), f(static_t), f(K_t)
    feat_j, alpha_j, static_j, K_j, T_jt = f(feat_j), f(alpha_j), f(static_j), f(K_j), f(T_jt)
    h, w = depth_t.shape
    hj, wj = static_j.shape
    hr, wr = feat_j.shape[:2]
    err, weight = np.zeros((h, w)), np.zeros((h, w))
    for v in range(h):
        for u in range(w):
            d = depth_t[v, u] / max(alpha_t[v, u], 1e-6)
            X = T_jt[:3, :3] @ (d * np.linalg.solve(K_t, [u, v, 1.0])) + T_jt[:3, 3]
            p = K_j @ (X / max(X[2], MIN_DEPTH))
            q = np.array([(p[0] + 0.5) * wr / wj - 0.5, (p[1] + 0.5) * hr / hj - 0.5])
            fj = sample_bilinear_reference(feat_j, q[None])[0]
            aj = sample_bilinear_reference(alpha_j, q[None])[0]
            sj = sample_bilinear_reference(static_j, p[None, :2])[0]
            err[v, u] = np.mean(np.abs(feat_t[v, u] - fj))
            ok = (alpha_t[v, u] > tau_sil and static_t[v, u] > 0.5 and d > MIN_DEPTH and X[2] > MIN_DEPTH
                  and -0.5 <= p[0] <= wj - 0.5 and -0.5 <= p[1] <= hj - 0.5 and aj > tau_sil and sj > 0.999)
            weight[v, u] = float(ok)
    return err, weight
