"""M_seg, whole objects (``masks.segments``), and the snapshot of a mover come to rest.

``'graphcut'`` (default): each mask component seeds a GrabCut colour model of the object against
its surroundings within ``seg_band_px``, and the graph cut decides the object's extent
(:func:`object_extent`: fills the patchy flow evidence inside a mover and trims the halo that is
coloured like the background). ``'superpixel'``: SLIC segments in which ``seg_fraction`` of the
textured pixels carry evidence (:func:`segment_vote`; superpixels straddle object borders).
With ``masks.rest``, a mover that stopped keeps the whole object as the graph cut last held it
while it moved (:func:`object_snapshot`, :func:`snapshot_at_rest`: the pixels that kept
evidence are a part).
"""

from __future__ import annotations

import functools

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from rosejax.core.constants import REFERENCE_WIDTH
from rosejax.frontend import flow as flowmod
from rosejax.frontend.masks.backfill import BACKFILL_MAX_LAB_DISTANCE
from rosejax.frontend.masks.config import MaskConfig, MaskGeometry
from rosejax.frontend.masks.maskops import carried_lab_distance, carry, dilate_disc, drop_small

#: superpixels are computed at this fraction of the working size (SLIC is the costliest part).
#: Fixed: a speed knob of the 'superpixel' mode only
SEGMENT_SCALE: float = 0.5
#: graph-cut M_seg: a mask component is closed by this many pixels (at 320 wide) before it
#: seeds the foreground colour model (flow evidence on a mover is patchy). Fixed: it bridges the
#: flow evidence's gaps, a property of the flow, not of the scene
OBJECT_CLOSE_PX: int = 9
#: ... components smaller than this many pixels (at the graph cut's scale) are kept as they are.
#: Fixed: too few pixels for a colour model, whatever the scene
OBJECT_MIN_PIXELS: int = 64
#: ... a cut that keeps less than this fraction of a closed component means that the colour
#: models cannot tell it from its surroundings: a small component is then dropped (mostly flow
#: false alarms), a component of at least OBJECT_KEEP_AREA of the image is kept as it was (a large
#: coherent region of motion evidence is a mover, if one coloured like its surroundings). Fixed:
#: guards on the graph cut's verdict, not scene settings
OBJECT_MIN_KEPT: float = 0.5
OBJECT_KEEP_AREA: float = 0.02
#: ... and a cut that grows a component beyond this factor of its area is not trusted either (a
#: patch of false evidence on a large static object would take all of it). Fixed: a guard as
#: OBJECT_MIN_KEPT; seg_band_px is the setting of the cut's reach
OBJECT_MAX_GROWTH: float = 3.0
#: masks.rest: the graph cut's object is the snapshot of a mover (kept, carried along the flow,
#: while the cut holds less) when it covers at least this fraction of the mover's evidence: a
#: mover that stops loses its evidence, and a camouflaged one the cut's hold on it, so what comes
#: to rest is the object as last seen whole, not the pixels that kept evidence. Fixed: a detail
#: of masks.rest, the setting
REST_SNAPSHOT_HELD: float = 0.8
#: ... and it comes to rest with a component whose evidence is at rest (at_rest) in this fraction.
#: Fixed: a majority of the mover, as REST_SNAPSHOT_HELD
REST_SNAPSHOT_MIN_REST: float = 0.5


@functools.partial(jax.jit, static_argnames=("n_labels",))
def segment_fractions(labels: Int[Array, "H W"], values: Float[Array, "H W"], weight: Float[Array, "H W"],
                      n_labels: int) -> Float[Array, " L"]:
    """Weighted mean of ``values`` over each segment label 0..n_labels-1 (0 where a segment
    has no weight)."""
    flat = labels.reshape(-1)
    wv = weight.reshape(-1)
    s = jax.ops.segment_sum(values.reshape(-1) * wv, flat, num_segments=n_labels)
    c = jax.ops.segment_sum(wv, flat, num_segments=n_labels)
    return jnp.where(c > 0, s / jnp.maximum(c, 1e-12), 0.0)


def segment_vote(labels: Int[Array, "H W"], evidence: Float[Array, "H W"], textured: Float[Array, "H W"],
                 track: Float[Array, "H W"], n_labels: int, seg_fraction: float,
                 track_fraction: float) -> Bool[Array, "H W"]:
    """M_seg: every pixel of a segment in which the motion evidence covers ``seg_fraction`` of
    the textured pixels (only they can carry evidence), or the mover track ``track_fraction``
    of all pixels."""
    fe = segment_fractions(labels, evidence, textured, n_labels)
    ft = segment_fractions(labels, track, jnp.ones_like(track), n_labels)
    return ((fe >= seg_fraction) | (ft >= track_fraction))[labels]


def segment_vote_reference(labels: np.ndarray, evidence: np.ndarray, textured: np.ndarray, track: np.ndarray,
                           seg_fraction: float, track_fraction: float) -> np.ndarray:
    """Slow reference of :func:`segment_vote`: one segment at a time."""
    out = np.zeros(labels.shape, bool)
    for lab in np.unique(labels):
        sel = labels == lab
        tex = textured[sel]
        fe = (evidence[sel] * tex).sum() / tex.sum() if tex.sum() > 0 else 0.0
        if fe >= seg_fraction or track[sel].mean() >= track_fraction:
            out[sel] = True
    return out


def superpixels(rgb: np.ndarray, n_segments: int) -> tuple[np.ndarray, int]:
    """SLIC superpixels of an (H, W, 3) uint8 image at SEGMENT_SCALE, labels upsampled to
    (H, W) int32 (nearest). -> (labels, number of labels)."""
    from skimage.segmentation import slic

    h, w = rgb.shape[:2]
    sw, sh = max(8, int(round(w * SEGMENT_SCALE))), max(8, int(round(h * SEGMENT_SCALE)))
    small = cv2.resize(rgb, (sw, sh), interpolation=cv2.INTER_AREA)
    lab = slic(small, n_segments=n_segments, compactness=10.0, start_label=0, max_num_iter=5)
    lab = cv2.resize(lab.astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST)
    return lab, int(lab.max()) + 1


def segment_evidence(cfg: MaskConfig, geom: MaskGeometry, rgb: np.ndarray, raw: np.ndarray,
                     tex: np.ndarray) -> tuple[np.ndarray, int]:
    """The fresh evidence of frame t -> (fresh, number of superpixels): the ``raw`` evidence,
    with masks.segments 'superpixel' or'ed with the SLIC segments that carry evidence on
    ``seg_fraction`` of their textured pixels ``tex``."""
    if cfg.segments != "superpixel":
        return raw, 0
    labels, n_seg = superpixels(rgb, cfg.n_segments)
    lab, rj, tj = jnp.asarray(labels), jnp.asarray(raw, jnp.float32), jnp.asarray(tex, jnp.float32)
    fresh = raw | np.asarray(segment_vote(lab, rj, tj, jnp.zeros((geom.h, geom.w), jnp.float32), n_seg,
                                          cfg.seg_fraction, 2.0))
    return fresh, n_seg


def object_extent(rgb: np.ndarray, seeds: np.ndarray, band_px: float, scale: float = 1.0,
                  iters: int = 1) -> np.ndarray:
    """M_seg by graph cut: the whole objects that the mask components ``seeds`` (H, W) bool lie
    on, (H, W) bool. Per component, at ``scale`` of the image: GrabCut with the closed, hole-filled
    component as probable foreground, the ``band_px`` band around it as probable background and
    everything beyond as background; the graph cut then takes the pixels whose colour fits the
    component's model (filling the patches flow evidence missed inside a mover) and drops those
    that fit the surroundings (the halo DIS smears onto them). The object cannot grow beyond the
    band, so a false alarm grows by at most ``band_px``. Where the cut drops most of a component
    (the colours cannot tell it from its surroundings), a small one is dropped and one of at least
    OBJECT_KEEP_AREA is kept as it was; a cut that grows a component beyond OBJECT_MAX_GROWTH times
    its area keeps the component as it was."""
    from scipy import ndimage

    if not seeds.any():
        return seeds
    h, w = seeds.shape
    sw, sh = max(8, int(round(w * scale))), max(8, int(round(h * scale)))
    s = sw / w
    img = cv2.cvtColor(cv2.resize(rgb, (sw, sh), interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2BGR)
    sm = cv2.resize(seeds.astype(np.uint8), (sw, sh), interpolation=cv2.INTER_AREA) > 0
    px = w / REFERENCE_WIDTH * s
    band = max(1, int(round(band_px * px)))
    close = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * max(1, int(round(OBJECT_CLOSE_PX * px / 2))) + 1,) * 2)
    grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * band + 1,) * 2)
    out = np.zeros((sh, sw), bool)
    big = OBJECT_KEEP_AREA * sw * sh
    n, lab, stats, _ = cv2.connectedComponentsWithStats(sm.astype(np.uint8), connectivity=8)
    for i in range(1, n):
        x, y, bw, bh, area = stats[i]
        x0, y0, x1, y1 = max(0, x - band), max(0, y - band), min(sw, x + bw + band), min(sh, y + bh + band)
        comp = lab[y0:y1, x0:x1] == i
        if area < OBJECT_MIN_PIXELS:
            out[y0:y1, x0:x1] |= comp
            continue
        core = ndimage.binary_fill_holes(cv2.morphologyEx(comp.astype(np.uint8), cv2.MORPH_CLOSE, close) > 0)
        gc = np.full(comp.shape, cv2.GC_BGD, np.uint8)
        gc[cv2.dilate(core.astype(np.uint8), grow) > 0] = cv2.GC_PR_BGD
        gc[core] = cv2.GC_PR_FGD
        if (gc == cv2.GC_BGD).sum() < OBJECT_MIN_PIXELS // 4:  # no surroundings to model: keep it
            out[y0:y1, x0:x1] |= core
            continue
        cv2.setRNGSeed(0)  # GrabCut's k-means initialisation draws from OpenCV's global RNG
        try:
            cv2.grabCut(np.ascontiguousarray(img[y0:y1, x0:x1]), gc, None, np.zeros((1, 65)), np.zeros((1, 65)),
                        iters, cv2.GC_INIT_WITH_MASK)
        except cv2.error:  # degenerate colour model (e.g. a flat image): keep the component
            out[y0:y1, x0:x1] |= core
            continue
        fg = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
        if area >= big and (fg & core).sum() < OBJECT_MIN_KEPT * core.sum():
            fg = comp  # camouflaged, but too large to be a flow false alarm: keep the evidence
        elif fg.sum() > OBJECT_MAX_GROWTH * comp.sum():
            fg = comp  # a patch of evidence on a larger object (a false alarm on the teddy) must not take all of it
        out[y0:y1, x0:x1] |= fg
    out = ndimage.binary_fill_holes(out)
    if s != 1.0:
        out = cv2.resize(out.astype(np.uint8) * 255, (w, h), interpolation=cv2.INTER_LINEAR) > 127
    return out


def object_snapshot(cut: np.ndarray, evidence: np.ndarray, carried: np.ndarray, band_px: float) -> np.ndarray:
    """The movers' whole-object snapshot, (H, W) bool: per evidence component, grown by ``band_px``
    (the graph cut's reach), the cut's object ``cut`` where it holds at least REST_SNAPSHOT_HELD of
    the component's ``evidence`` pixels and of its ``carried`` snapshot (of the previous frame),
    else that snapshot: it shrinks no faster than that per frame (a mover that stops loses its
    evidence, and the cut seeded by what is left holds less of it);
    nothing away from the evidence (a track that died takes its snapshot along)."""
    if not evidence.any():
        return np.zeros_like(evidence)
    r = max(1, int(round(band_px)))
    near = cv2.dilate(evidence.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2))
    n, lab = cv2.connectedComponents(near, connectivity=8)
    area = np.bincount(lab[cut], minlength=n)
    held = area >= REST_SNAPSHOT_HELD * np.maximum(np.bincount(lab[evidence], minlength=n),
                                                   np.bincount(lab[carried], minlength=n))
    return np.where(held[lab], cut, carried) & (lab > 0)


def snapshot_at_rest(snapshot: np.ndarray, evidence: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """The 8-connected components of ``snapshot`` in which the ``rest`` pixels make up at least
    REST_SNAPSHOT_MIN_REST of the ``evidence`` pixels: movers that stopped as a whole (a walker
    whose one foot rests does not bring back the whole of its last snapshot)."""
    if not (rest & snapshot).any():
        return np.zeros_like(snapshot)
    n, lab = cv2.connectedComponents(snapshot.astype(np.uint8), connectivity=8)
    keep = np.bincount(lab[rest & evidence], minlength=n) >= REST_SNAPSHOT_MIN_REST * np.maximum(
        np.bincount(lab[evidence], minlength=n), 1)
    keep[0] = False
    return keep[lab]


def rest_snapshot(cfg: MaskConfig, geom: MaskGeometry, cut: np.ndarray, evidence: np.ndarray,
                  snapshot: np.ndarray | None, fl: flowmod.FlowResult | None, lab_prev: np.ndarray | None,
                  lab_img: np.ndarray) -> np.ndarray:
    """masks.rest: the movers' snapshot of frame t (:func:`object_snapshot` of the cut's object
    ``cut``), given the previous frame's ``snapshot`` carried along the flow ``fl`` I_t -> I_{t-1}
    (None: not carried) where frame t still looks like the pixel it was carried from (Lab
    ``lab_prev`` of I_{t-1}, ``lab_img`` of I_t): a snapshot carried onto the background a mover
    just left would stay there."""
    carried = np.zeros((geom.h, geom.w), bool)
    if fl is not None and snapshot is not None:
        carried = carry(snapshot.astype(np.float32), fl.flow) >= 0.5
        if lab_prev is not None:
            carried &= carried_lab_distance(lab_prev, lab_img, fl.flow) <= BACKFILL_MAX_LAB_DISTANCE
    return object_snapshot(cut, evidence, carried, cfg.seg_band_px * geom.px)


def whole_objects(cfg: MaskConfig, geom: MaskGeometry, rgb: np.ndarray, evidence: np.ndarray, rest: np.ndarray,
                  snapshot: np.ndarray | None, fl: flowmod.FlowResult | None, lab_prev: np.ndarray | None,
                  lab_img: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """Frame t's mask from its (dilated) ``evidence`` mask -> (mask, the movers' new snapshot or
    None): with masks.segments 'graphcut' the whole objects (:func:`object_extent`), with
    masks.rest plus the snapshots of movers come to rest (``rest``; :func:`rest_snapshot`), and
    the resting evidence the cut dropped. The track and the backfill stay the evidence's, so the
    graph cut's growth is recomputed each frame and never compounds."""
    if not (cfg.segments == "graphcut" and evidence.any()):
        return evidence, None
    mask = drop_small(object_extent(rgb, evidence, cfg.seg_band_px, cfg.seg_scale, cfg.seg_iters), geom.min_pixels)
    new_snapshot = None
    if cfg.rest:
        # a mover come to rest keeps the whole object the cut last held while it moved
        new_snapshot = rest_snapshot(cfg, geom, mask, evidence, snapshot, fl, lab_prev, lab_img)
        mask |= snapshot_at_rest(new_snapshot, evidence, rest)
    # the cut drops components its colour models cannot tell from their surroundings
    # (flow false alarms); a mover come to rest that the map absorbed stays (the chair)
    mask |= evidence & rest
    return mask, new_snapshot


#: a pixel is on a person where the selfie segmenter's probability is at least this. Fixed: the
#: model's own decision boundary
PERSON_PROB: float = 0.5
#: a moving person is masked whole only where the mask already holds this fraction of their
#: segment: the segmenter also outlines person-shaped static things (a teddy bear), on which a
#: few frames of false evidence must not mask the whole object; a walker's mask holds most of
#: them, and the segment fills its holes. Fixed: a majority, the segment's own test
PERSON_FILL: float = 0.5
#: the segmenter's outline is a few pixels off at 256x256 (a leg's edge, a hand): evidence this
#: close to a moving person segment (pixels at 320 wide) is the person's. Fixed: the model's
#: resolution, not the scene's
PERSON_EDGE_PX: float = 4.0
#: a mask component beside a moving person, and larger than them, is a mover in its own right
#: when the frame's own motion evidence covers this fraction of it (fringe_components). Fixed: a
#: majority, as PERSON_FILL; measured 0.00-0.33 on m3dgr's uncovered foam-tile wall, 0.59-0.90 on
#: teddy_walker_dev's walker beside a 200-1800 pixel segment on it
MOVER_EVIDENCE: float = 0.5


def person_segments(geom: MaskGeometry, prob: np.ndarray, evidence: np.ndarray, mask: np.ndarray,
                    fraction: float, min_pixels: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The moving people of a frame -> (movers, their edge zone, the movers to fill), (H, W) bool
    each: the 8-connected segments of ``prob >= PERSON_PROB`` (at least ``min_pixels``) on which
    the motion ``evidence`` covers ``fraction`` of the pixels, those grown by PERSON_EDGE_PX, and
    those of them that ``mask`` covers by PERSON_FILL."""
    persons = drop_small(prob >= PERSON_PROB, min_pixels)
    if not persons.any():
        return persons, persons, persons
    n, lab = cv2.connectedComponents(persons.astype(np.uint8), connectivity=8)
    area = np.maximum(np.bincount(lab.ravel(), minlength=n), 1)
    moving = np.bincount(lab[evidence & persons], minlength=n) >= fraction * area
    moving[0] = False
    fill = moving & (np.bincount(lab[mask & persons], minlength=n) >= PERSON_FILL * area)
    movers = moving[lab]
    return movers, dilate_disc(movers, int(round(PERSON_EDGE_PX * geom.px))), fill[lab]


def with_people(cfg: MaskConfig, geom: MaskGeometry, mask: np.ndarray, prob: np.ndarray | None,
                evidence: np.ndarray) -> tuple[np.ndarray, float]:
    """M_seg's people (masks.person_segments): every mask component outside a moving person's
    edge zone that reaches into the band of seg_band_px around them is dropped, unless it is a
    mover in its own right (:func:`fringe_components`): the background a walker uncovers or
    passes in front of is what the flow tests flag (and the track carries) there, not a mover; a
    moving person that the mask already holds by PERSON_FILL is masked whole. -> (mask, fraction
    of the image that the filled people cover)."""
    if prob is None or not cfg.person_segments:
        return mask, 0.0
    movers, edge, fill = person_segments(geom, prob, evidence, mask, cfg.person_fraction, geom.min_pixels)
    if not movers.any():
        return mask, 0.0
    band = dilate_disc(movers, int(round(cfg.seg_band_px * geom.px))) & ~edge
    rest = mask & ~edge
    n, lab = cv2.connectedComponents(rest.astype(np.uint8), connectivity=8)
    fringe = fringe_components(lab, n, band & rest, movers, evidence)
    return (rest & ~fringe[lab]) | (mask & edge) | fill, float(fill.mean())


def fringe_components(lab: np.ndarray, n: int, touch: np.ndarray, movers: np.ndarray,
                      evidence: np.ndarray) -> np.ndarray:
    """(n,) bool: which of the n labelled mask components (``lab``, 0 = none) are a moving
    person's fringe: those that reach into a person's band (``touch``: their pixels there), but
    for a mover in its own right, which is larger than the person segments (``movers``) nearest to
    those pixels together AND carries the frame's motion ``evidence`` on MOVER_EVIDENCE of its
    pixels. The segmenter fires on a few hundred pixels of a textured walker, or of a second
    person beside the first: dropping the mask around them would drop the mover. The background
    a walker uncovers is mostly what the track carries and the graph cut grows there, and a
    fringe smaller than its person is dropped whatever its evidence (occlusion fires the tests)."""
    if not touch.any():
        return np.zeros(n, bool)
    # each pixel's nearest person segment (distanceTransform labels the zero pixels' components)
    _, nearest = cv2.distanceTransformWithLabels((~movers).astype(np.uint8), cv2.DIST_L2, 5,
                                                 labelType=cv2.DIST_LABEL_CCOMP)
    person_area = np.bincount(nearest[movers], minlength=int(nearest.max()) + 1)
    area = np.bincount(lab.ravel(), minlength=n)
    m = len(person_area)
    pairs = np.unique(lab[touch].astype(np.int64) * m + nearest[touch])  # (component, person), one key
    beside = np.bincount(pairs // m, weights=person_area[pairs % m], minlength=n)
    held = np.bincount(lab[evidence], minlength=n) >= MOVER_EVIDENCE * np.maximum(area, 1)
    fringe = (beside > 0) & ~((area > beside) & held)
    fringe[0] = False  # label 0: no component
    return fringe
