"""The references frame t is compared with: the long-term keyframe I* and the local window.

I* (paper Eq. 4) is the keyframe maximising ``λ·O(I_t, I_i) + (1-λ)·ΔT(i, t)``, O the overlap
of Eq. 5 warping, ΔT the time gap normalised over the candidates (``masks.long_term`` switches
it off, ablation (a)); the local window is the ``window`` previous frames, newest first.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from rosejax.frontend import flow as flowmod
from rosejax.frontend.masks.config import MaskConfig, MaskGeometry
from rosejax.geometry.warp import overlap_ratio

#: a frame of the local window: (frame, rgb (H, W, 3) uint8, w2c (4, 4) float64)
WindowFrame = tuple[int, np.ndarray, np.ndarray]


@dataclasses.dataclass
class KeyframeView:
    """A long-term candidate: a keyframe with its depth subsampled for the overlap test."""

    frame: int
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (h, w) subsampled pseudo-depth (0 unknown)
    w2c: np.ndarray  # (4, 4)


def long_term_scores(overlap: Float[Array, " K"], gap: Float[Array, " K"], candidate: Bool[Array, " K"],
                     lam: float) -> Float[Array, " K"]:
    """Eq. 4: λ·O(I_t, I_i) + (1-λ)·ΔT(i, t), ΔT the time gap normalised by the largest gap of
    the candidates; non-candidates score -inf (argmax picks I*)."""
    g = jnp.where(candidate, gap, 0.0)
    dt = g / jnp.maximum(jnp.max(g), 1e-12)
    return jnp.where(candidate, lam * overlap + (1.0 - lam) * dt, -jnp.inf)


@functools.partial(jax.jit, static_argnames=("lam", "min_overlap", "size"))
def _long_term(depths: Float[Array, "K h w"], K: Float[Array, "3 3"], T_ti: Float[Array, "K 4 4"],
               gap: Float[Array, " K"], real: Bool[Array, " K"], min_overlap: float, lam: float,
               size: tuple[int, int]):
    """Overlaps of K keyframes with I_t and their Eq. 4 scores (padded rows: real = False)."""
    ov = jax.vmap(lambda d, T: overlap_ratio(d, K, K, T, size))(depths, T_ti)
    return ov, long_term_scores(ov, gap, real & (ov >= min_overlap), lam)


def keyframe_view(geom: MaskGeometry, frame: int, rgb: np.ndarray, depth: np.ndarray, w2c: np.ndarray) -> KeyframeView:
    """A keyframe as a long-term candidate: its depth resized (nearest) to ``geom.small``."""
    d = cv2.resize(np.asarray(depth, np.float32), geom.small, interpolation=cv2.INTER_NEAREST)
    return KeyframeView(frame, rgb, d, np.asarray(w2c, np.float64))


def select_long_term(cfg: MaskConfig, geom: MaskGeometry, keyframes: list[KeyframeView], recent: list[WindowFrame],
                     t: int, w2c_t: np.ndarray):
    """Eq. 4 over the keyframes outside the ``recent`` frames -> (index, candidates, overlaps) or None."""
    window = {f for f, _, _ in recent}
    cands = [k for k in keyframes if k.frame < t and t - k.frame <= cfg.max_age and k.frame not in window]
    if not cands:
        return None
    n = len(cands)
    pad = 1 << (n - 1).bit_length()  # a few padded shapes: one compile each
    depths = np.zeros((pad,) + cands[0].depth.shape, np.float32)
    T = np.tile(np.eye(4, dtype=np.float32), (pad, 1, 1))
    gap = np.zeros(pad, np.float32)
    for i, k in enumerate(cands):
        depths[i], T[i], gap[i] = k.depth, w2c_t @ np.linalg.inv(k.w2c), t - k.frame
    # O(I_t, I_i) measured from the keyframe's side: its pixels (it carries the depth) that
    # land in I_t
    ov, scores = _long_term(jnp.asarray(depths), jnp.asarray(geom.K_small, jnp.float32), jnp.asarray(T),
                            jnp.asarray(gap), jnp.asarray(np.arange(pad) < n), cfg.min_overlap,
                            cfg.overlap_weight, geom.small)
    ov, scores = np.asarray(ov)[:n], np.asarray(scores)[:n]
    if not np.isfinite(scores).any():
        return None
    return int(np.argmax(scores)), cands, ov


@dataclasses.dataclass
class References:
    """The references of frame t, I* first when there is one, then the local window newest first."""

    #: (rgb, w2c) per reference
    views: list[tuple[np.ndarray, np.ndarray]]
    #: their masks so far (None: not masked yet)
    masks: list[np.ndarray | None]
    #: views[0] is the long-term keyframe I*
    has_global: bool
    #: frame of I* (-1: none)
    long_term: int
    #: the local window, oldest first
    window: list[WindowFrame]
    #: masks.flow_chain: per reference, the previous frame's flow to chain with (None: computed
    #: directly), or None
    chain: list[flowmod.FlowResult | None] | None

    @property
    def first_local(self) -> int:
        """Index of the newest window frame I_{t-1} among the references."""
        return len(self.views) - len(self.window)

    def previous(self, flows: list[flowmod.FlowResult]) -> tuple[int, flowmod.FlowResult] | None:
        """(frame, flow I_t -> it) of the newest window frame, or None without a window."""
        return (self.window[-1][0], flows[self.first_local]) if self.window else None

    def window_flows(self, flows: list[flowmod.FlowResult]) -> dict[int, flowmod.FlowResult]:
        """The flows to the window frames, by frame (what the next frame chains with)."""
        return {f: flows[self.first_local + i] for i, (f, _, _) in enumerate(reversed(self.window))}


def choose_references(cfg: MaskConfig, geom: MaskGeometry, keyframes: list[KeyframeView], recent: list[WindowFrame],
                      masks: dict[int, np.ndarray], prev_frame: int | None,
                      prev_flows: dict[int, flowmod.FlowResult], t: int, w2c_t: np.ndarray) -> References:
    """I* (with masks.long_term) and the last ``window`` of the ``recent`` frames; with
    masks.flow_chain, when the previous call (``prev_frame``) was on I_{t-1}, the flow I_t -> I_{t-1}
    is computed and chained with I_{t-1}'s flows ``prev_flows`` to the older window frames."""
    views, ref_masks = [], []
    lt, has_global = -1, False
    if cfg.long_term:
        sel = select_long_term(cfg, geom, keyframes, recent, t, w2c_t)
        if sel is not None:
            k, cands, _ = sel
            lt, has_global = cands[k].frame, True
            views.append((cands[k].rgb, cands[k].w2c))
            ref_masks.append(masks.get(lt))
    window, local_chain = local_window(cfg, recent, prev_frame, prev_flows)
    for f, im, T in reversed(window):
        views.append((im, T))
        ref_masks.append(masks.get(f))
    chain = None if local_chain is None else [None] * (len(views) - len(window)) + local_chain
    return References(views, ref_masks, has_global, lt, window, chain)


def local_window(cfg: MaskConfig, recent: list[WindowFrame], prev_frame: int | None,
                 prev_flows: dict[int, flowmod.FlowResult]):
    """The local window of the next frame: the last ``window`` of the ``recent`` frames (oldest
    first) and, with masks.flow_chain when the previous call was on I_{t-1}, per window frame
    newest first, the previous frame's flow to chain with (None: computed directly); else None.
    -> (window, chain)."""
    window = recent[-cfg.window:] if cfg.window > 0 else []
    if not (cfg.flow_chain and window and prev_frame == window[-1][0]):
        return window, None
    return window, [None] + [prev_flows.get(f) for f, _, _ in reversed(window[:-1])]
