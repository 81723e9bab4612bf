"""The long-term case: a mover that stood still, then moved, is masked in the frames before its move.

When a mover is confirmed, its mask component is carried BACK through the stored frame-to-frame
flows (:func:`carry_back`), so the frames before the move mask it too (with
``masks.backfill_extent`` the graph cut's object, carried back again from the next frames while
the cut's object grows fast: at first it may hold only a part of it); the host then removes the
Gaussians that keyframes among them had seeded on it (:func:`anchored_in_mask`).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from rosejax.frontend import flow as flowmod
from rosejax.frontend.masks.config import MaskConfig, MaskGeometry
from rosejax.frontend.masks.maskops import carry, carry_mismatch, components_touching, drop_small, new_regions
from rosejax.geometry.warp import centre_pixels

#: the backfill stops where the carried pixels stop matching (median CIE Lab distance, OpenCV's
#: 8-bit Lab) the pixels they were carried from. Fixed: a colour distance beyond which two
#: pixels are not the same surface, whatever the scene
BACKFILL_MAX_LAB_DISTANCE: float = 25.0
#: ... or where the carried region's mean Lab colour drifted this far from the mover's at
#: confirmation. Fixed: as BACKFILL_MAX_LAB_DISTANCE, for the region's mean
BACKFILL_MAX_MEAN_DRIFT: float = 12.0
#: ... or (masks.backfill_map) where the static map's render agrees with more than this fraction
#: of the carried region: the map holds it, so it is static scene there. Fixed: a majority vote
BACKFILL_MAX_MAP_AGREEMENT: float = 0.5
#: ... unless the map did not hold the carried region in this many frames before: a region that
#: the map has not held for that long is a mover, and a map that holds it further back absorbed
#: it where it stood still (the long-term case: a chair the online masks missed before its
#: move); a pose error's disagreement is shorter. Fixed: longer than a pose error lasts, which is
#: the tracker's property, not the scene's (masks.rest's at-rest test counts the same frames)
BACKFILL_MOVER_FRAMES: int = 5
#: masks.backfill_extent: within BACKFILL_REGROW_FRAMES frames of a mover's confirmation its
#: graph-cut object is carried back again once it has grown by more than this factor over what was
#: carried back (or the cut had dropped it), and again within as many frames of that regrowth:
#: the cut holds a part of a just-lifted camouflaged object, or nothing. Fixed: tuned once with
#: BACKFILL_REGROW_FRAMES on replays of the last mask round; a detail of backfill_extent, the setting
BACKFILL_REGROW: float = 1.15
#: ... within this many frames of the confirmation (or of the last regrowth). Fixed: how many frames
#: the graph cut takes to find a just-lifted object, as BACKFILL_REGROW
BACKFILL_REGROW_FRAMES: int = 2
#: a new mover region must be this many times min_region to be carried back. Fixed: a multiple of
#: masks.min_region, the setting it scales with
BACKFILL_MIN_REGIONS: int = 4


@dataclasses.dataclass
class BackfillHistory:
    """What the backfill keeps of the last max_backfill frames, and the movers just confirmed."""

    #: frame t -> (the previous processed frame, flow from t to it, float16)
    back_flows: dict[int, tuple[int, np.ndarray]] = dataclasses.field(default_factory=dict)
    #: frame -> its CIE Lab image (uint8), for the appearance checks
    lab: dict[int, np.ndarray] = dataclasses.field(default_factory=dict)
    #: frame -> where the static map's render agreed with it (masks.backfill_map)
    map_agree: dict[int, np.ndarray] = dataclasses.field(default_factory=dict)
    #: masks.backfill_extent: (frames left, region, area carried back) of the movers just confirmed
    regrow: tuple[int, np.ndarray, int] | None = None


def record_frame(cfg: MaskConfig, history: BackfillHistory, t: int, prev: tuple[int, flowmod.FlowResult] | None,
                 lab_img: np.ndarray, agree: np.ndarray | None) -> None:
    """Store frame t in ``history`` (in place): the flow t -> the previous frame ``prev`` (frame,
    flow; None without one), which carries a mask of t back to it, its Lab image and (with
    masks.backfill_map) where the map agreed with it; frames more than max_backfill back are dropped."""
    if prev is not None:
        f_prev, fl = prev
        history.back_flows[t] = (f_prev, fl.flow_bw.astype(np.float16))
        for old in [f for f in history.back_flows if f < t - cfg.max_backfill]:
            del history.back_flows[old]
            history.lab.pop(old, None)
            history.map_agree.pop(old, None)
    history.lab[t] = lab_img
    if cfg.backfill_map and agree is not None:
        history.map_agree[t] = agree


def carry_back(cfg: MaskConfig, geom: MaskGeometry, history: BackfillHistory, frame_masks: dict[int, np.ndarray],
               t: int, region: np.ndarray) -> dict[int, np.ndarray]:
    """Carry ``region`` (a mask of frame t) back through the stored frame-to-frame flows and
    add it to the earlier masks ``frame_masks`` (in place), until it leaves the image, shrinks
    below min_region, stops looking like the mover, or max_backfill frames are done. -> {frame:
    its updated mask}."""
    changed = {}
    cur, f = region.astype(np.float32), t
    look = history.lab[t][region].mean(0) if t in history.lab else None
    unheld = 0  # frames so far in which the map did not hold the carried region
    for _ in range(cfg.max_backfill):
        if f not in history.back_flows:
            break
        f_prev, fw = history.back_flows[f]
        fw = fw.astype(np.float32)
        cur = carry(cur, fw)
        m = drop_small(cur >= 0.5, geom.min_pixels)
        if not m.any() or f_prev not in frame_masks:
            break
        # the object must still be there. Each carried pixel must look like the pixel of the later
        # frame it was carried from (stops at the frame where a mover appeared), and the region
        # must keep the mover's mean colour (stops where a mover that walked in has slid out of
        # the carried region, which then lies on background); a chair that stood still passes both.
        # With backfill_map, the static map must not reproduce the region there either
        lab = history.lab
        if f_prev in lab:
            if f in lab and carry_mismatch(lab[f_prev], lab[f], fw, m) > BACKFILL_MAX_LAB_DISTANCE:
                break
            if look is not None and np.linalg.norm(lab[f_prev][m].mean(0) - look) > BACKFILL_MAX_MEAN_DRIFT:
                break
        if f_prev in history.map_agree and unheld < BACKFILL_MOVER_FRAMES:
            if history.map_agree[f_prev][m].mean() > BACKFILL_MAX_MAP_AGREEMENT:
                break
            unheld += 1
        old = frame_masks[f_prev]
        if (m & ~old).sum() > 0.02 * m.sum():  # frames where the mover was masked already pass
            frame_masks[f_prev] = old | m
            changed[f_prev] = frame_masks[f_prev]
        cur, f = m.astype(np.float32), f_prev
    return changed


def confirmed_movers(cfg: MaskConfig, geom: MaskGeometry, evidence: np.ndarray, fresh: np.ndarray,
                     carried: np.ndarray, count: np.ndarray, count_before: np.ndarray) -> np.ndarray:
    """The components of the ``evidence`` mask that hold a mover just confirmed: a track pixel
    whose evidence ``count`` reached permanent_after this frame (``count_before``: before it) in
    a component without an older confirmed one, or, when permanence is off, a large region of
    ``fresh`` evidence away from the ``carried`` track (a mover seen for the first time)."""
    if cfg.permanent_after > 0:
        th = cfg.permanent_after - 0.5
        born = (count >= th) & (count_before < th)
        return (components_touching(evidence, born)
                & ~components_touching(evidence, count_before >= th))
    return new_regions(fresh & evidence, carried >= 0.5, BACKFILL_MIN_REGIONS * geom.min_pixels)


def regrow_objects(cfg: MaskConfig, geom: MaskGeometry, history: BackfillHistory, frame_masks: dict[int, np.ndarray],
                   t: int, mask: np.ndarray, new: np.ndarray, flow: flowmod.FlowResult | None):
    """masks.backfill_extent: the whole objects of ``mask`` (the graph cut's) that the movers
    ``new`` lie on, and the regrowth of the movers confirmed in the last BACKFILL_REGROW_FRAMES
    frames (``history.regrow``, carried along ``flow`` to the previous frame, None: the previous
    call was not on it) -> (the region to carry back, {frame: updated mask} of the regrowth's
    backfill, the new ``regrow``)."""
    # the whole object the graph cut found, not the patchy evidence: the first detection of a
    # chair lifted off the floor is its leading part. Where the cut dropped the component (its
    # colours match the surroundings: most flow false alarms) nothing is carried back, unless it
    # appears within BACKFILL_REGROW_FRAMES frames; while it keeps growing BACKFILL_REGROW-fold it
    # is carried back again (an entering walker's backfill still stops at the frames it was not
    # there in: the Lab checks in carry_back())
    changed, regrow = {}, None
    if history.regrow is not None and flow is not None:
        left, region, area = history.regrow
        region = carry(region.astype(np.float32), flow.flow) >= 0.5
        grown = components_touching(mask, region)
        if grown.sum() > BACKFILL_REGROW * area:
            changed = carry_back(cfg, geom, history, frame_masks, t, grown)
            regrow = (BACKFILL_REGROW_FRAMES, grown | region, int(grown.sum()))
        elif left > 1:
            regrow = (left - 1, region, area)
    if new.any():
        obj = components_touching(mask, new)
        if regrow is None:
            regrow = (BACKFILL_REGROW_FRAMES, obj | new, int(obj.sum()))
        else:  # a regrown object and a new one: the two must grow
            regrow = (BACKFILL_REGROW_FRAMES, regrow[1] | obj | new, int((regrow[1] | obj).sum()))
        new = obj
    return new, changed, regrow


def backfill_movers(cfg: MaskConfig, geom: MaskGeometry, history: BackfillHistory, frame_masks: dict[int, np.ndarray],
                    t: int, mask: np.ndarray, evidence: np.ndarray, fresh: np.ndarray, carried: np.ndarray,
                    count: np.ndarray, count_before: np.ndarray,
                    flow: flowmod.FlowResult | None) -> dict[int, np.ndarray]:
    """A mover just confirmed (:func:`confirmed_movers`) was there before, still (the long-term
    case) or entering: carry its whole mask component back through the earlier frames (updating
    ``frame_masks`` and ``history.regrow`` in place) -> {frame: its updated mask}."""
    new = confirmed_movers(cfg, geom, evidence, fresh, carried, count, count_before)
    changed, regrow = {}, None
    if cfg.backfill_extent and cfg.segments == "graphcut":
        new, changed, regrow = regrow_objects(cfg, geom, history, frame_masks, t, mask, new, flow)
    history.regrow = regrow
    if new.any():
        changed.update(carry_back(cfg, geom, history, frame_masks, t, new))
    return changed


@jax.jit
def anchored_in_mask(means: Float[Array, "M 3"], anchor: Int[Array, " M"], frame: Int[Array, ""],
                     w2c: Float[Array, "4 4"], K: Float[Array, "3 3"], mask: Bool[Array, "H W"]) -> Bool[Array, " M"]:
    """Gaussians spawned by keyframe ``frame`` whose centre projects into its motion mask: they
    were seeded on a mover (the mask of that keyframe grew after it was mapped)."""
    u, v, _, inside = centre_pixels(means, w2c, K, mask.shape)
    return (anchor == frame) & inside & mask[v, u]
