"""The settings of the motion masks: :class:`MaskConfig` (the ``masks`` config section), its
validation, and :class:`MaskGeometry`, the sizes a masker derives from its camera once."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from rosejax.core.constants import REFERENCE_WIDTH
from rosejax.errors import InputError
from rosejax.frontend import flow as flowmod

#: robust estimators of F for the masks (masks.f_method; 5 fits per frame). Fixed: the table of
#: the OpenCV flags a config name stands for, not a setting
F_METHODS: dict[str, int] = {"ransac": cv2.FM_RANSAC, "usac_fast": cv2.USAC_FAST, "magsac": cv2.USAC_MAGSAC}
#: overlap is computed on depth maps subsampled by this factor (it is a ratio: coarse is enough).
#: Fixed: only the long-term selection's cost depends on it, not its choice
OVERLAP_SUBSAMPLE: int = 4


@dataclasses.dataclass(frozen=True)
class MaskConfig:
    """Settings of the motion mask (the ``masks`` section of the config)."""

    enabled: bool = True
    #: Eq. 6 against the long-term keyframe I* (ablation (a) switches it off)
    long_term: bool = True
    #: frames of the local window (0: no M_local)
    window: int = 4
    #: a pixel carries evidence when this many references (I* and the window) flag it: single
    #: flows flag the halo that DIS smears around a mover
    min_votes: int = 2
    #: Sampson threshold e_th, as a distance in pixels (sqrt of the squared-pixel Sampson)
    e_th_px: float = 1.5
    #: λ of Eq. 4
    overlap_weight: float = 0.5
    #: keyframes that overlap less than this are no long-term candidates (their flow fails)
    min_overlap: float = 0.6
    #: candidates at most this many frames back (DIS fails on very wide baselines)
    max_age: int = 60
    #: M_seg: 'graphcut' (object extent by a colour graph cut seeded by the mask), 'superpixel'
    #: (SLIC segments that carry evidence) or 'none'
    segments: str = "graphcut"
    #: graphcut: the object may extend this far (pixels at 320 wide) beyond its mask component
    seg_band_px: float = 30.0
    #: graphcut: it runs at this fraction of the working size (cost ~ area)
    seg_scale: float = 0.75
    #: graphcut: GrabCut iterations
    seg_iters: int = 1
    #: person segments (the selfie segmenter, rosejax.features.person) are M_seg's segments of
    #: people: a person segment on which the frame's fresh motion evidence covers ``person_fraction`` of the
    #: pixels is masked whole, and evidence in the band around it (seg_band_px) outside it is
    #: dropped: the background a walker uncovers or passes in front of is not motion. Off, or the
    #: model unavailable: the colour segments of ``segments`` alone
    person_segments: bool = True
    person_fraction: float = 0.3
    #: superpixel: segments, and the fraction of a segment that must carry motion evidence
    n_segments: int = 250
    seg_fraction: float = 0.5
    #: a pixel stays in the mask while its carried track strength is at least this
    track_fraction: float = 0.5
    #: carry the previous mask along the flow (mover tracks) ...
    track: bool = True
    #: ... losing this factor of strength per frame without fresh evidence (0.8: ~3 frames)
    track_decay: float = 0.8
    #: ... except where the track saw fresh evidence in this many frames: a confirmed mover stays
    #: masked while the flow carries it (0: always fade)
    permanent_after: int = 5
    #: also test the rigid-flow residual against the static map's depth (sees motion along
    #: epipolar lines, which the Sampson distance cannot)
    rigid: bool = True
    #: a residual counts above max(rigid_px, rigid_factor x the frame's median residual)
    rigid_px: float = 2.0
    rigid_factor: float = 3.0
    #: ... and only where the frame's colour disagrees with the rigid warp of the reference by
    #: this many standard deviations of the grey image (kills the flow's halo around movers)
    photo_th: float = 0.3
    #: ... or with the static map's render at the frame's pose. The reference frame shows the
    #: mover too: inside a slow mover with coarse texture its colour at the rigid landing spot is
    #: still the mover's, the map's is the background's. For a map that is good where the mover
    #: is not (the offline rounds'); the online map is not (more false alarms, see README)
    map_photo: bool = False
    #: the backfill also stops at frames whose static-map render reproduces the carried region
    #: (a static object flagged after a pose error is not painted onto the frames before it),
    #: unless the map had not held it in BACKFILL_MOVER_FRAMES frames before (a mover, which the
    #: map absorbed where it stood still); like map_photo, for a map that holds the static scene
    #: (the rounds', not the online one)
    backfill_map: bool = False
    #: no evidence, and no track carried, where the static map's render reproduces the frame:
    #: background that a mover has just uncovered (the local references show the mover at its
    #: rigid landing spot, so their colour test fires there) is static when the map holds it.
    #: For a map cleared of the mover (the rounds' after the first: the first one's map still
    #: holds the mover's remnants, and the veto then takes the mover too, see README)
    map_veto: bool = False
    #: the pipeline renders the static map for these tests at this fraction of the working size
    #: (the masker takes the map's depth and colour at any size and resizes them)
    map_scale: float = 0.5
    #: ... but not where a static point whose inverse depth differs from the map's by at most
    #: this fraction explains the flow (0: off)
    depth_tolerance: float = 0.0
    #: drop local evidence on pixels that the long-term keyframe saw as static background
    reveal: bool = True
    #: evidence regions and mask components smaller than this fraction of the image are noise
    min_region: float = 0.002
    #: dilate the final mask by this many pixels (at 320 wide): flow blurs object borders
    dilate_px: int = 1
    #: robust estimator of each reference's fundamental matrix (F_METHODS)
    f_method: str = "usac_fast"
    #: OpenCV DIS preset for the mask flows ('fast' is too coarse for the Sampson and rigid tests'
    #: pixel thresholds; see flow_chain)
    flow_preset: str = "medium"
    #: the local window's flows I_t -> I_{t-k}, k > 1, chained from the flow I_t -> I_{t-1} and
    #: I_{t-1}'s flow to I_{t-k} (:func:`rosejax.frontend.flow.chain_flows`) instead of computed
    #: directly: a direct flow over k frames aliases on periodic texture that moves about a period
    #: in between. Its links' errors are shared by the older references, which min_votes counts as
    #: independent (see README, Known limits)
    flow_chain: bool = True
    #: propagate new movers backward through earlier frames (the long-term case) ...
    backfill: bool = True
    #: ... at most this many frames
    max_backfill: int = 120
    #: a confirmed mover that stops stays masked where the static map's render agrees with it, if
    #: the map disagreed with it while it moved (:func:`at_rest`: the map absorbed the chair where
    #: it was put down), as the whole object the graph cut last held (:func:`object_snapshot`);
    #: for a map that holds the static scene (the rounds: masks_rounds.rest)
    rest: bool = False
    #: ... carrying back the new mover's whole object (segments: 'graphcut'), not its evidence
    #: component, and nothing where the graph cut dropped it unless the cut finds it within
    #: BACKFILL_REGROW_FRAMES frames (again while it keeps growing; the rounds: masks_rounds.backfill_extent)
    backfill_extent: bool = False


def validate_mask_config(cfg: MaskConfig) -> None:
    """InputError naming the first ``masks.*`` setting that is out of range."""
    def need(ok, key, what):
        if not ok:
            raise InputError(f"config masks.{key} = {getattr(cfg, key)!r}: expected {what}")
    need(cfg.window >= 0 and cfg.window <= 16, "window", "an integer in 0..16")
    need(np.isfinite(cfg.e_th_px) and cfg.e_th_px > 0, "e_th_px", "a positive distance in pixels")
    need(0.0 <= cfg.overlap_weight <= 1.0, "overlap_weight", "a number in [0, 1]")
    need(0.0 <= cfg.min_overlap <= 1.0, "min_overlap", "a number in [0, 1]")
    need(cfg.max_age >= 1, "max_age", "an integer >= 1")
    need(cfg.segments in ("graphcut", "superpixel", "none"), "segments", "graphcut, superpixel or none")
    need(np.isfinite(cfg.seg_band_px) and 1.0 <= cfg.seg_band_px <= 200.0, "seg_band_px", "pixels in [1, 200]")
    need(np.isfinite(cfg.seg_scale) and 0.1 <= cfg.seg_scale <= 1.0, "seg_scale", "a fraction in [0.1, 1]")
    need(1 <= cfg.seg_iters <= 10, "seg_iters", "an integer in 1..10")
    need(np.isfinite(cfg.map_scale) and 0.1 <= cfg.map_scale <= 1.0, "map_scale", "a fraction in [0.1, 1]")
    need(8 <= cfg.n_segments <= 5000, "n_segments", "an integer in 8..5000")
    need(0.0 < cfg.seg_fraction <= 1.0, "seg_fraction", "a fraction in (0, 1]")
    need(0.0 < cfg.person_fraction <= 1.0, "person_fraction", "a fraction in (0, 1]")
    need(0.0 < cfg.track_fraction <= 1.0, "track_fraction", "a fraction in (0, 1]")
    need(np.isfinite(cfg.depth_tolerance) and 0.0 <= cfg.depth_tolerance <= 10.0, "depth_tolerance",
         "a fraction in [0, 10] (0: off)")
    need(0.0 <= cfg.min_region < 0.5, "min_region", "a fraction of the image in [0, 0.5)")
    need(0 <= cfg.dilate_px <= 32, "dilate_px", "an integer in 0..32")
    need(cfg.flow_preset in flowmod.PRESETS, "flow_preset", ", ".join(flowmod.PRESETS))
    need(cfg.f_method in F_METHODS, "f_method", ", ".join(F_METHODS))
    need(isinstance(cfg.map_photo, bool), "map_photo", "true or false")
    need(isinstance(cfg.backfill_map, bool), "backfill_map", "true or false")
    need(isinstance(cfg.map_veto, bool), "map_veto", "true or false")
    need(isinstance(cfg.flow_chain, bool), "flow_chain", "true or false")


@dataclasses.dataclass(frozen=True, eq=False)
class MaskGeometry:
    """What a masker derives once from its camera and config: the working size, the pixel scale of
    the pixel settings (given at REFERENCE_WIDTH), the smallest region kept, and the camera of the
    subsampled keyframe depths that the long-term overlap is measured on."""

    K: np.ndarray  # (3, 3) float64
    w: int
    h: int
    #: working width / REFERENCE_WIDTH: pixel settings are multiplied by it
    px: float
    #: evidence regions and mask components below this many pixels are noise (masks.min_region)
    min_pixels: int
    #: K and (width, height) at 1 / OVERLAP_SUBSAMPLE of the working size
    K_small: np.ndarray
    small: tuple[int, int]

    @classmethod
    def of(cls, K: np.ndarray, size: tuple[int, int], cfg: MaskConfig) -> MaskGeometry:
        K = np.asarray(K, np.float64)
        w, h = size
        s = OVERLAP_SUBSAMPLE
        K_small = K.copy()
        K_small[:2] /= s
        K_small[:2, 2] = (K[:2, 2] + 0.5) / s - 0.5
        return cls(K, w, h, w / REFERENCE_WIDTH, int(round(cfg.min_region * w * h)), K_small,
                   (max(1, w // s), max(1, h // s)))
