"""Mover tracks: the previous mask's strength carried along the flow t -> t-1.

A track fades by ``track_decay`` per frame without evidence, except where it has had evidence
in ``permanent_after`` frames: a confirmed mover stays masked (a chair put down is movable),
near fb-consistent flow only, and not where a static map's render agrees with it, unless
(``masks.rest``) the map disagreed with it in BACKFILL_MOVER_FRAMES frames of its evidence and it
still looks as it did then (:func:`at_rest`: the map absorbed the mover where it came to rest).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from rosejax.frontend import flow as flowmod
from rosejax.frontend.masks.backfill import BACKFILL_MOVER_FRAMES
from rosejax.frontend.masks.config import MaskConfig, MaskGeometry
from rosejax.frontend.masks.maskops import carry, drop_small

#: a confirmed track pixel that the map has disagreed with in BACKFILL_MOVER_FRAMES frames of
#: evidence stays permanent where the map agrees with it later, while its track component's
#: (REST_BLUR-smoothed) Lab colour stays within this median distance of its colour at its last
#: evidence: a mover come to rest that the map absorbed (the chair put down); a mover that
#: walked on leaves its track on background, which looks different. Fixed: a colour distance
#: within which a surface looks the same, whatever the scene
REST_MAX_LAB_DISTANCE: float = 15.0
#: ... box filter (px) of the Lab images it compares. Fixed: a smoothing against the flow's
#: sub-pixel errors, not a scene setting
REST_BLUR: int = 9
#: ... in a track component where at most this fraction has fresh evidence (it stopped). Fixed:
#: "stopped" means almost no evidence left, a property of the word, not of the scene
REST_MAX_FRESH: float = 0.1
#: a confirmed track stays permanent within this many pixels (at 320 wide) of fb-consistent flow.
#: Fixed: a margin for the flow's check at object borders, a property of DIS
TRACK_VALID_PX: float = 2.0


@dataclasses.dataclass
class TrackState:
    """The mover track as the last processed frame left it, carried along the flow into the next."""

    #: the frame it belongs to (None: none yet)
    frame: int | None = None
    #: (H, W) float32: 1 on fresh evidence, the decayed carried value elsewhere in the mask
    strength: np.ndarray | None = None
    #: (H, W) float32: frames of evidence per track pixel
    count: np.ndarray | None = None
    #: masks.rest: per track pixel, evidence frames in which the map disagreed ...
    moved: np.ndarray | None = None
    #: ... and its (REST_BLUR-smoothed) Lab at its last evidence, (H, W, 3) float32
    look: np.ndarray | None = None
    #: masks.rest: the movers' last whole-object snapshot (objects.object_snapshot)
    snapshot: np.ndarray | None = None


@dataclasses.dataclass
class CarriedTrack:
    """The previous frame's track carried into frame t (zeros where nothing is carried)."""

    #: (H, W) float32: the carried strength, decayed where not permanent
    strength: np.ndarray
    #: (H, W) float32: the carried evidence counts
    count: np.ndarray
    #: masks.rest: the carried ``moved`` and ``look`` of :class:`TrackState` (None without it)
    moved: np.ndarray | None
    look: np.ndarray | None
    #: (H, W) bool: confirmed movers come to rest that the map absorbed (masks.rest)
    rest: np.ndarray


def at_rest(track: np.ndarray, fresh: np.ndarray, mover: np.ndarray, change: np.ndarray) -> np.ndarray:
    """The 8-connected components of ``track`` that stopped: at most REST_MAX_FRESH of their
    pixels carry fresh evidence (a walking person's track is mostly fresh), and their ``mover``
    pixels look as they did at their last evidence (median ``change``, the Lab distance, at most
    REST_MAX_LAB_DISTANCE: where a mover walked on, its track lies on background). Per component:
    a textured mover's per-pixel colour changes under the flow's sub-pixel errors."""
    if not (track & mover).any():
        return np.zeros_like(track)
    n, lab = cv2.connectedComponents(track.astype(np.uint8), connectivity=8)
    area = np.bincount(lab.ravel(), minlength=n)
    hot = np.bincount(lab[fresh], minlength=n)
    keep = hot <= REST_MAX_FRESH * area
    keep[0] = False
    for i in np.flatnonzero(keep):
        sel = (lab == i) & mover
        keep[i] = sel.any() and float(np.median(change[sel])) <= REST_MAX_LAB_DISTANCE
    return keep[lab] & mover


def smoothed_lab(lab_img: np.ndarray) -> np.ndarray:
    """The (H, W, 3) float32 Lab image box-filtered by REST_BLUR, as masks.rest compares it."""
    return cv2.blur(lab_img.astype(np.float32), (REST_BLUR, REST_BLUR))


def permanent_track(cfg: MaskConfig, geom: MaskGeometry, prev: TrackState, fl: flowmod.FlowResult,
                    carried: CarriedTrack, fresh: np.ndarray, agree: np.ndarray | None, lab_s: np.ndarray | None):
    """Where the carried track does not fade -> (permanent, count, rest), (H, W) each: a confirmed
    mover (evidence in permanent_after frames) near fb-consistent flow, unless the map agrees with
    it (``agree``), except where it is a mover come to rest (masks.rest, ``rest``); ``count`` is the
    carried count, raised to permanent_after on the carried confirmed region with masks.rest."""
    count = carried.count
    th = cfg.permanent_after - 0.5
    keep_rest = cfg.rest and agree is not None
    rest = np.zeros((geom.h, geom.w), bool)
    # a confirmed mover (evidence in permanent_after frames) does not fade: a chair put
    # down is still movable
    # (the confirmed region is carried as a mask, not through the interpolated counts,
    # whose border falls below the threshold at every sub-pixel shift: a confirmed track
    # eroded away once its evidence stopped). With masks.rest only (the rounds'): it lowered
    # the final IoU end to end otherwise
    if cfg.permanent_after <= 0:
        permanent = count < 0
    elif not keep_rest:
        permanent = count >= th
    else:
        permanent = carry(prev.count >= th, fl.flow) >= 0.5
        count = np.where(permanent, np.maximum(count, cfg.permanent_after), count)
    # ... near flow that is forward-backward consistent: on the background a mover has just
    # uncovered it is not, and a permanent track carried there would stay behind on static
    # pixels (M3DGR: boxes and floor behind the walking person)
    r = max(1, int(round(TRACK_VALID_PX * geom.px)))
    permanent &= cv2.dilate(fl.valid.astype(np.uint8), np.ones((2 * r + 1,) * 2, np.uint8)) > 0
    if agree is not None:
        # ... unless the static map agrees with what is seen there (a false alarm that
        # got confirmed must not stay forever), except (masks.rest) on a mover come to
        # rest that the map absorbed: it disagreed with the map while it moved, and still
        # looks as it did then
        if keep_rest:
            rest = (carried.moved >= BACKFILL_MOVER_FRAMES - 0.5) & permanent
            rest &= at_rest(carried.strength >= cfg.track_fraction, fresh, rest,
                            np.linalg.norm(lab_s - carried.look, axis=-1))
        permanent &= ~agree | rest
    return permanent, count, rest


def carry_track(cfg: MaskConfig, geom: MaskGeometry, prev: TrackState, fl: flowmod.FlowResult | None,
                fresh: np.ndarray, agree: np.ndarray | None, lab_s: np.ndarray | None) -> CarriedTrack:
    """The track ``prev`` carried along the flow ``fl`` I_t -> I_{t-1} (None: the previous call
    was not on I_{t-1}, nothing is carried), fading by track_decay where it is not permanent
    (:func:`permanent_track`) and (masks.map_veto) cleared where the map agrees with the frame.
    ``lab_s``: the frame's :func:`smoothed_lab` (masks.rest), or None."""
    strength = np.zeros((geom.h, geom.w), np.float32)
    count = np.zeros((geom.h, geom.w), np.float32)
    moved = look = None
    if cfg.rest:
        moved, look = np.zeros((geom.h, geom.w), np.float32), lab_s
    rest = np.zeros((geom.h, geom.w), bool)
    if not (cfg.track and fl is not None and prev.strength is not None):
        return CarriedTrack(strength, count, moved, look, rest)
    strength = carry(prev.strength, fl.flow)
    count = carry(prev.count, fl.flow)
    if cfg.rest:
        moved = carry(prev.moved, fl.flow)
        # (as the confirmed count in permanent_track: the mover's pixels carried as a mask, or they erode)
        was = carry(prev.moved >= BACKFILL_MOVER_FRAMES - 0.5, fl.flow) >= 0.5
        moved = np.where(was, np.maximum(moved, BACKFILL_MOVER_FRAMES), moved)
        look = carry(prev.look, fl.flow)
    carried = CarriedTrack(strength, count, moved, look, rest)
    permanent, carried.count, carried.rest = permanent_track(cfg, geom, prev, fl, carried, fresh, agree, lab_s)
    if cfg.rest and agree is not None:
        # a permanent pixel is renewed (repeated bilinear carries blur a resting track away)
        strength = np.where(permanent & (strength >= cfg.track_fraction), 1.0, strength)
    strength = np.where(permanent, strength, strength * cfg.track_decay)
    if cfg.map_veto and agree is not None:
        strength = np.where(agree & ~carried.rest, 0.0, strength)  # ... nor is the track carried onto it
    carried.strength = strength
    return carried


def update_track(cfg: MaskConfig, geom: MaskGeometry, t: int, fresh: np.ndarray, carried: CarriedTrack,
                 agree: np.ndarray | None, lab_s: np.ndarray | None) -> tuple[np.ndarray, TrackState]:
    """Frame t's evidence mask before dilation and its track -> (mask, track without snapshot).
    The track adds pixels, not segments: a false positive must not grow from frame to frame."""
    mask = fresh | (carried.strength >= cfg.track_fraction)
    mask = drop_small(mask, geom.min_pixels)
    # strength: 1 where there is fresh evidence, the decayed carried value elsewhere in the mask
    strength = np.where(fresh & mask, 1.0, np.where(mask, carried.strength, 0.0)).astype(np.float32)
    count = np.where(mask, np.minimum(carried.count + fresh, 1e3), 0.0).astype(np.float32)
    moved, look = carried.moved, carried.look
    if cfg.rest:
        differs = fresh if agree is None else fresh & ~agree
        moved = np.where(mask, np.minimum(moved + differs, 1e3), 0.0).astype(np.float32)
        look = np.where((fresh & mask)[..., None], lab_s, look).astype(np.float32)
    return mask, TrackState(t, strength, count, moved, look)
