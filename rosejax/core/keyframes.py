"""Occlusion-aware keyframe bookkeeping (paper Sec. "occlusion-aware keyframe selection", Eq. 8):
which ring keyframes see background that a mover hides in the newest keyframe, and how often the
mapper samples each ring slot. Pure JAX (inside the jitted step), with numpy references.

    new = occlusion_transfer(mask_t, depth_t, w2c_t, ring_w2c, ring_masks, targets, K)

``mask_t`` is the newest keyframe's motion mask and ``depth_t`` the depth of the background
behind it (the map's rendered depth, see :func:`background_depth`); each masked pixel is moved
into every target slot k with Eq. 5 and marks the pixel of k it lands on (nearest pixel) when
that pixel is static in k: k shows there what t cannot see. The step ORs ``new`` into the ring's
``occluded`` buffer; :func:`slot_probabilities` favours slots with a large such area.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from rosejax.geometry.warp import MIN_DEPTH, pixel_grid, transfer_pixels


def background_depth(render_depth: Float[Array, "H W"], render_alpha: Float[Array, "H W"],
                     pseudo_depth: Float[Array, "H W"], static: Float[Array, "H W"],
                     min_alpha: float = 0.5) -> Float[Array, "H W"]:
    """Depth of what the map shows at each pixel: the rendered depth D / alpha where alpha >=
    min_alpha; elsewhere the median of that over the frame, or, when the map covers none of it,
    the median pseudo-depth of the static pixels (0: no depth at all)."""
    rd = render_depth / jnp.maximum(render_alpha, 1e-6)
    good = (render_alpha >= min_alpha) & jnp.isfinite(rd) & (rd > MIN_DEPTH)
    med_map = jnp.nanmedian(jnp.where(good, rd, jnp.nan))
    pd_ok = (pseudo_depth > 0) & (static > 0.5)
    med_pd = jnp.nanmedian(jnp.where(pd_ok, pseudo_depth, jnp.nan))
    fill = jnp.where(jnp.any(good), med_map, jnp.where(jnp.any(pd_ok), med_pd, 0.0))
    return jnp.where(good, rd, fill)


def occlusion_transfer(mask_t: Bool[Array, "H W"], depth_t: Float[Array, "H W"], w2c_t: Float[Array, "4 4"],
                       ring_w2c: Float[Array, "K 4 4"], ring_masks: Bool[Array, "K H W"],
                       targets: Bool[Array, " K"], K: Float[Array, "3 3"]) -> Bool[Array, "K H W"]:
    """Pixels of each target slot that show what ``mask_t`` hides in view t (see module doc).

    A masked pixel with depth > 0 lands (Eq. 5) at camera-k depth > MIN_DEPTH on the nearest
    pixel of k inside the image; that pixel is marked when it is static in k. Non-target slots
    get nothing. (Forward splatting: where k is much closer to the background than t, the
    landing points can leave one-pixel gaps.)
    """
    h, w = mask_t.shape
    c2w_t = jnp.linalg.inv(w2c_t)
    src = mask_t & (depth_t > 0)
    grid = pixel_grid(h, w, depth_t.dtype)
    d = jnp.where(src, depth_t, 1.0)

    def one(w2c_k, mask_k, target):
        uv, z = transfer_pixels(grid, d, K, K, w2c_k @ c2w_t)
        ui = jnp.round(uv[..., 0]).astype(jnp.int32)
        vi = jnp.round(uv[..., 1]).astype(jnp.int32)
        ok = src & (z > MIN_DEPTH) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h) & target
        lin = jnp.where(ok, vi * w + ui, h * w)  # out of range: dropped
        hit = jnp.zeros(h * w, bool).at[lin.reshape(-1)].set(True, mode="drop").reshape(h, w)
        return hit & ~mask_k

    return jax.vmap(one)(ring_w2c, ring_masks, targets)


def occlusion_transfer_reference(mask_t, depth_t, w2c_t, ring_w2c, ring_masks, targets, K) -> np.ndarray:
    """Slow, obvious per-pixel numpy reference of :func:`occlusion_transfer`."""
    mask_t, depth_t = np.asarray(mask_t, bool), np.asarray(depth_t, np.float64)
    K = np.asarray(K, np.float64)
    c2w_t = np.linalg.inv(np.asarray(w2c_t, np.float64))
    ring_masks = np.asarray(ring_masks, bool)
    h, w = mask_t.shape
    out = np.zeros(ring_masks.shape, bool)
    for k in range(ring_masks.shape[0]):
        if not targets[k]:
            continue
        T = np.asarray(ring_w2c[k], np.float64) @ c2w_t
        for v in range(h):
            for u in range(w):
                if not mask_t[v, u] or depth_t[v, u] <= 0:
                    continue
                X = T[:3, :3] @ (depth_t[v, u] * np.linalg.solve(K, [u, v, 1.0])) + T[:3, 3]
                if X[2] <= MIN_DEPTH:
                    continue
                p = K @ (X / X[2])
                ui, vi = int(np.round(p[0])), int(np.round(p[1]))
                if 0 <= ui < w and 0 <= vi < h and not ring_masks[k, vi, ui]:
                    out[k, vi, ui] = True
    return out


def previous_slot(frame_ids: Int[Array, " K"], slot) -> tuple[Int[Array, ""], Bool[Array, ""]]:
    """The filled slot holding the latest keyframe before ``slot``'s (and whether there is one)."""
    before = jnp.where((frame_ids >= 0) & (frame_ids < frame_ids[slot]), frame_ids, -1)
    j = jnp.argmax(before)
    return j.astype(jnp.int32), before[j] >= 0


def slot_weights(frame_ids: Int[Array, " K"], occluded_area: Float[Array, " K"], n_pixels: int,
                 occ_gain: float) -> Float[Array, " K"]:
    """Probabilities of the mapper's non-newest draw: filled slots, each in proportion to
    1 + occ_gain x (fraction of its pixels in the occlusion buffer). occ_gain = 0: uniform."""
    wgt = (frame_ids >= 0) * (1.0 + occ_gain * occluded_area / n_pixels)
    return wgt / jnp.maximum(jnp.sum(wgt), 1e-12)


def slot_probabilities(frame_ids: Int[Array, " K"], occluded_area: Float[Array, " K"], head, n_pixels: int,
                       newest_fraction: float, occ_gain: float) -> Float[Array, " K"]:
    """Probability that one mapping iteration works on each ring slot: the newest keyframe (slot
    head - 1) with probability newest_fraction, else a draw from :func:`slot_weights`."""
    newest = (head - 1) % frame_ids.shape[0]
    other = slot_weights(frame_ids, occluded_area, n_pixels, occ_gain)
    return (1.0 - newest_fraction) * other + newest_fraction * (jnp.arange(frame_ids.shape[0]) == newest)
