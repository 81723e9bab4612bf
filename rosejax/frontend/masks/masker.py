"""The masker: frame by frame, the motion mask ``M_t = M_global ∪ M_local ∪ M_seg`` (paper Eq. 7)
plus mover tracks and the backfill of the long-term case, as a short sequence of stages.

:class:`MotionMasker` holds the settings (:class:`~rosejax.frontend.masks.config.MaskConfig`,
:class:`~rosejax.frontend.masks.config.MaskGeometry`), the DIS flow engine and a
:class:`MaskerState`, all that it remembers between frames; each stage is a function of the
settings, that state and the frame's inputs (references, evidence, segments, tracks, objects,
backfill), in the modules of this package.
"""

from __future__ import annotations

import dataclasses
import time

import cv2
import numpy as np

from rosejax.frontend import flow as flowmod
from rosejax.frontend.masks.backfill import BackfillHistory, backfill_movers, record_frame
from rosejax.frontend.masks.config import MaskConfig, MaskGeometry, validate_mask_config
from rosejax.frontend.masks.evidence import WindowFlows, frame_evidence, map_agrees, reference_evidence
from rosejax.frontend.masks.maskops import dilate_disc
from rosejax.frontend.masks.objects import segment_evidence, whole_objects, with_people
from rosejax.frontend.masks.references import KeyframeView, WindowFrame, choose_references, keyframe_view
from rosejax.frontend.masks.store import MaskStore
from rosejax.frontend.masks.tracks import TrackState, carry_track, smoothed_lab, update_track
from rosejax.geometry.epipolar import FundamentalMemo


@dataclasses.dataclass
class MaskerState:
    """Everything a :class:`MotionMasker` remembers between frames."""

    #: the long-term candidates (:meth:`MotionMasker.add_keyframe`)
    keyframes: list[KeyframeView] = dataclasses.field(default_factory=list)
    #: the last max(window, 1) frames: the local window
    recent: list[WindowFrame] = dataclasses.field(default_factory=list)
    #: masks.flow_chain: the previous call's flows to its local references, by reference frame
    prev_flows: dict[int, flowmod.FlowResult] = dataclasses.field(default_factory=dict)
    #: the mover track of the last processed frame
    track: TrackState = dataclasses.field(default_factory=TrackState)
    #: the stored flows, Lab images and map agreement of the backfill, and its regrowth
    backfill: BackfillHistory = dataclasses.field(default_factory=BackfillHistory)
    #: frame -> its mask (the backfill extends earlier ones), held packed (a long clip has many)
    masks: MaskStore = dataclasses.field(default_factory=MaskStore)


@dataclasses.dataclass
class MaskResult:
    """What the masker says about frame t."""

    mask: np.ndarray  # (H, W) bool, True = dynamic
    long_term: int  # frame of I* (-1: none)
    stats: dict
    #: earlier frames whose masks the backfill extended -> their new mask
    changed: dict = dataclasses.field(default_factory=dict)


def resized_map(geom: MaskGeometry, depth: np.ndarray | None,
             map_rgb: np.ndarray | None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The static map's depth and colour resized to the working size (depth: nearest, so that
    the map's edges and holes stay where they are)."""
    if depth is not None and depth.shape != (geom.h, geom.w):
        depth = cv2.resize(np.asarray(depth, np.float32), (geom.w, geom.h), interpolation=cv2.INTER_NEAREST)
    if map_rgb is not None and map_rgb.shape[:2] != (geom.h, geom.w):
        map_rgb = cv2.resize(map_rgb, (geom.w, geom.h), interpolation=cv2.INTER_LINEAR)
    return depth, map_rgb


class MotionMasker:
    """Per-frame motion masks of a sequence, fed frame by frame (host side).

    ``masker(t, rgb, w2c)`` -> :class:`MaskResult` for frame t; ``masker.add_keyframe(...)``
    makes a frame a long-term candidate; ``masker.masks``: frame -> mask so far (the backfill
    extends earlier ones).
    """

    def __init__(self, K: np.ndarray, size: tuple[int, int], cfg: MaskConfig):
        validate_mask_config(cfg)
        self.cfg = cfg
        self.geom = MaskGeometry.of(K, size, cfg)
        self.dis = flowmod.make_dis(cfg.flow_preset)
        self.state = MaskerState()

    @property
    def masks(self) -> dict[int, np.ndarray]:
        return self.state.masks

    def add_keyframe(self, frame: int, rgb: np.ndarray, depth: np.ndarray, w2c: np.ndarray) -> None:
        """Make a frame (rgb, its depth, 0 = unknown, and pose) a long-term candidate (Eq. 4)."""
        self.state.keyframes.append(keyframe_view(self.geom, frame, rgb, depth, w2c))

    def __call__(self, t: int, rgb: np.ndarray, w2c_t: np.ndarray, depth: np.ndarray | None = None,
                 map_rgb: np.ndarray | None = None, person: np.ndarray | None = None,
                 fits: FundamentalMemo | None = None, ahead: WindowFlows | None = None) -> MaskResult:
        """The mask of frame t (rgb (H, W, 3) uint8, pose w2c_t; depth (h, w) of the static map
        at t, 0 = unknown, or None; map_rgb (h, w, 3) uint8 its colour, where depth > 0; person
        (H, W) float32 the person probability of the segmenter, or None). A map view of another
        size than the frame's is resized to it (:func:`resized_map`). ``fits``: the run's memo of
        F fits, which its mask rounds share (they fit the same frame pairs' flows again), or None.
        ``ahead``: this frame's window flows made ahead (``evidence.window_flows``, e.g. by the
        mask rounds' worker thread), used when made for exactly this call's inputs, else ignored."""
        cfg, geom, st = self.cfg, self.geom, self.state
        t0 = time.perf_counter()
        depth, map_rgb = resized_map(geom, depth, map_rgb)
        if not cfg.enabled:
            blank = np.zeros((geom.h, geom.w), bool)
            st.masks[t] = blank
            return MaskResult(blank, -1, {"dynamic": 0.0, "ms": 0.0})
        # where the static map's render matches the frame: once per frame for the colour evidence
        # (map_photo), the backfill's stop (backfill_map) and the permanent-track check
        agree = map_agrees(rgb, map_rgb, depth > 0, cfg.photo_th) if map_rgb is not None and depth is not None else None
        refs = choose_references(cfg, geom, st.keyframes, st.recent, st.masks, st.track.frame, st.prev_flows, t, w2c_t)
        local_chain = None if refs.chain is None else refs.chain[len(refs.chain) - len(refs.window):]
        known = ahead if ahead is not None and ahead.made_for(t, rgb, refs.window, local_chain) else None
        flows, ev = reference_evidence(cfg, geom, self.dis, rgb, refs.views, depth, w2c_t, refs.masks,
                                       refs.has_global, agree, refs.chain, fits, known)
        if cfg.flow_chain:
            st.prev_flows = refs.window_flows(flows)
        tex, raw, m_global = frame_evidence(cfg, geom, rgb, ev, refs.has_global)
        prev = refs.previous(flows)  # (I_{t-1}, the flow I_t -> I_{t-1}) or None
        # the previous call was on I_{t-1}: its state carries along that flow
        fl = prev[1] if prev is not None and st.track.frame == prev[0] else None
        lab_img = cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB) if cfg.backfill or cfg.rest else None
        if cfg.backfill:
            record_frame(cfg, st.backfill, t, prev, lab_img, agree)
        fresh, n_seg = segment_evidence(cfg, geom, rgb, raw, tex)
        lab_s = smoothed_lab(lab_img) if cfg.rest else None
        carried = carry_track(cfg, geom, st.track, fl, fresh, agree, lab_s)
        mask, track = update_track(cfg, geom, t, fresh, carried, agree, lab_s)
        evidence_mask = dilate_disc(mask, int(round(cfg.dilate_px * geom.px)))
        lab_prev = st.backfill.lab.get(prev[0]) if fl is not None else None
        mask, track.snapshot = whole_objects(cfg, geom, rgb, evidence_mask, carried.rest, st.track.snapshot, fl,
                                             lab_prev, lab_img)
        # this frame's own evidence votes, not the carried track: a static object the track once
        # confirmed (a pose error) must not make a person-shaped one (the teddy) a mover for good
        mask, people = with_people(cfg, geom, mask, person, fresh)
        st.track = track
        changed = backfill_movers(cfg, geom, st.backfill, st.masks, t, mask, evidence_mask, fresh, carried.strength,
                                  track.count, carried.count, fl) if cfg.backfill else {}
        st.recent = (st.recent + [(t, rgb, np.asarray(w2c_t, np.float64))])[-max(cfg.window, 1):]
        st.masks[t] = mask
        stats = {"dynamic": float(mask.mean()), "global": float(m_global.mean()), "evidence": float(raw.mean()),
                 "track": float((carried.strength >= 0.5).mean()), "refs": len(refs.views),
                 "long_term": refs.long_term, "ahead": known is not None, "segments": n_seg, "people": people,
                 "backfilled": len(changed), "ms": 1000 * (time.perf_counter() - t0)}
        return MaskResult(mask, refs.long_term, stats, changed)
