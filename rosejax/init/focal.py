"""Focal self-calibration of one camera from frame pairs of a video.

No depth/pose network exists offline (MODELS.md), so the paper's coarse initialisation (CUT3R +
PromptDA) is replaced by classic geometry on dense DIS flow, and the focal is calibrated first
(:func:`estimate_focal`). Model: principal point at the image centre, square pixels, zero skew,
one focal f for the whole video (:func:`rosejax.geometry.epipolar.intrinsics`).

Frame pairs (i, i + gap) share reference frames: all pairs of one reference form a *star* of
direct-flow tracks (:mod:`rosejax.backend.tracks`). (a) For each pair a RANSAC fundamental
matrix F is fitted to confident flow correspondences (:mod:`rosejax.geometry.epipolar`); with
the right f, ``E = K^T F K`` has two equal singular values, so the Mendonca-Cipolla cost
``(s1 - s2) / s1`` summed over the wide pairs (each capped, so one bad F cannot dominate) is
minimised over a log grid of f in [0.3, 3] x width and refined by a bounded Brent search
(:func:`focal_from_fundamentals`). (b) That seeds a bundle adjustment of f and the poses of all
frames on the reprojection errors of all tracks (:func:`rosejax.backend.ba.bundle_adjust_stars`):
frames shared between stars tie them into one trajectory, and the multi-view constraints fix f
far better than the pairs' F. Pairs are rejected (:func:`pair_rejection`) when they have too few
inliers or no parallax (a homography explains the flow: pure rotation or a plane); pairs with
little median flow still join as extra views of a star whose reference has a wide pair.

Which pairs (the default): the first START_FRAMES frames at AUTO_PAIR_GAPS first. A video may
start with the camera at rest or turning on the spot (a robot that waits, a hand-held clip that
pans): when its start has no pair with parallax, :func:`search_pairs` covers the whole clip: reference frames spread evenly over it, visited coarse to fine
(:func:`coarse_to_fine`), each paired with frames at gaps that grow geometrically
(:func:`search_gaps`) until two pairs have parallax or the overlap is lost, under a budget of
pairs. The gaps a reference needed steer where the next ones start. When no pair of the whole
clip has parallax the error says what to do: give a calibration file.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import scipy.optimize

from rosejax.backend.ba import FOCAL_RANGE_W, BundleResult, bundle_adjust_stars
from rosejax.backend.tracks import (STAR_POINTS, PairGeometry, Star, build_stars, pair_geometry,
                                    pair_observations)
from rosejax.core.constants import REFERENCE_WIDTH
from rosejax.errors import InputError
from rosejax.frontend import flow as flowmod
from rosejax.geometry import epipolar
from rosejax.geometry.epipolar import intrinsics, principal_point

# --- focal search ----------------------------------------------------------------------------
#: log-spaced grid points of the 1D search (about 1.2 % apart: Brent refines within a cell).
#: Fixed: fine enough that the best cell holds the minimum, whatever the scene
FOCAL_GRID: int = 200
#: cap on one pair's Mendonca-Cipolla cost: a badly conditioned F adds at most this to the sum.
#: Fixed: a robustness bound on the cost itself (good pairs stay far below it)
MC_COST_CAP: float = 0.05

# --- pair selection --------------------------------------------------------------------------
#: median flow (px at REFERENCE_WIDTH wide, scaled with the width) a pair needs: with DIS
#: MEDIUM's ~0.2 px error, 12.5 px of motion keeps the epipolar geometry well conditioned.
#: Fixed: a property of DIS's error, not of the scene
MIN_MEDIAN_FLOW: float = 12.5
#: median residual (px at REFERENCE_WIDTH wide, scaled with the width) of the RANSAC homography
#: on the F inliers below which a pair counts as pure rotation / planar (no parallax: F, focal
#: and depth are undetermined). Fixed: a few times DIS's error, not a property of the scene
MIN_HOMOGRAPHY_PARALLAX: float = 1.0
#: fewest F inliers a pair needs to take part in focal estimation / initialisation. Fixed: the
#: fewest that condition F (8 unknowns) and a median depth reliably
MIN_INLIERS: int = 150
#: default pairs of estimate_focal: (i, i + gap) for every AUTO_PAIR_STRIDE-th frame i. Gaps are
#: multiples of the stride, so the views of one star are the references of others and the bundle
#: adjustment ties them into one trajectory per residue class; 4-16 frames at ~30 Hz span
#: short (rotation-dominated, still informative about f) to wide baselines; stride 2 keeps f
#: markedly tighter than stride 4. Fixed: they follow the video rate, not the scene
AUTO_PAIR_GAPS: tuple[int, ...] = (4, 8, 16)
AUTO_PAIR_STRIDE: int = 2

# --- the pair search over a whole clip (search_pairs) -----------------------------------------
#: shortest gap (frames) of the search, and the factor its gaps grow by: 4, 6, 9, 14, 20, 30, 46,
#: 68, 103, 154, ... A slow camera needs a long gap for parallax and a fast one a short gap
#: (before the overlap is lost); a factor of 1.5 finds either within ~12 pairs per reference,
#: and the first wide gap is at most 1.5x the shortest one that would do. Fixed: they follow the
#: video rate and a geometric search, not the scene
SEARCH_MIN_GAP: int = 4
SEARCH_GAP_RATIO: float = 1.5
#: a reference frame stops growing its gap after this many pairs with parallax: its star then
#: holds views at two baselines (which ties its scale), and the budget goes to other references
WIDE_PER_REF: int = 2
#: the shorter gaps below a reference's first pair with parallax that later references still
#: try: short, rotation-dominated views constrain f through the star's shared depths; the
#: gaps below them, in a clip that needs long baselines, would only spend the budget
VIEWS_BELOW_WIDE: int = 2
#: consecutive failed pairs (no model or too few inliers) after a pair that had a model, after
#: which a reference is given up: the overlap is lost. Before any model a failure means no
#: motion yet (a camera at rest), and the gaps keep growing. Fixed: one failure may be a
#: blurred frame, two are not
SEARCH_MAX_FAILURES: int = 2
#: the search stops when its first this many references (spread over the clip, coarse to fine:
#: 0, 1/2, 1/4, 3/4, 1/8, 3/8 of it, each paired up to the clip's end) found no pair with
#: parallax: the clip has none (e.g. one image repeated), and the rest of the budget would
#: only say the same more slowly
SEARCH_STILL_REFS: int = 6
#: default reference frames and pair budget of the search (each pair is one DIS flow and two
#: RANSAC fits, ~0.1-0.3 s at 640x480; today's 60-frame default used ~84 pairs): the
#: self-calibration's cost is bounded whatever the clip's length
SEARCH_REFS: int = 60
SEARCH_PAIRS: int = 150
#: the clip's first this many frames are tried first at AUTO_PAIR_GAPS (84 pairs), with views
#: that need parallax themselves: on a camera that moves from the start (tum_fr3_teddy) this
#: measured the focal 0.68 % off, the whole-clip search with rotation-only views +2.3 %. Fixed:
#: the start-up window of a video, not a scene setting
START_FRAMES: int = 60


# --- Mendonca-Cipolla focal from fundamental matrices ----------------------------------------


def essential_cost(Fs: np.ndarray, focals: np.ndarray, pp: tuple[float, float]) -> np.ndarray:
    """Mendonca-Cipolla cost (s1 - s2) / s1 of E = K^T F K.

    Fs (P, 3, 3), focals (G,) -> (P, G) costs in [0, 1]; 0 when E is an exact essential matrix.
    """
    Fs = np.asarray(Fs, np.float64).reshape(-1, 3, 3)
    focals = np.atleast_1d(np.asarray(focals, np.float64))
    K = np.zeros((focals.size, 3, 3))
    K[:, 0, 0] = K[:, 1, 1] = focals
    K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = pp[0], pp[1], 1.0
    E = np.einsum("gji,pjk,gkl->pgil", K, Fs, K)  # (P, G, 3, 3) K^T F K
    s = np.linalg.svd(E, compute_uv=False)  # (P, G, 3) descending
    return (s[..., 0] - s[..., 1]) / np.maximum(s[..., 0], 1e-300)


def focal_from_fundamentals(Fs: np.ndarray, width: int, height: int,
                            weights: np.ndarray | None = None,
                            focal_range_w: tuple[float, float] = FOCAL_RANGE_W,
                            cost_cap: float = MC_COST_CAP) -> tuple[float, np.ndarray]:
    """Robust Mendonca-Cipolla focal of P fundamental matrices (P, 3, 3) of one camera.

    Minimises sum_p w_p min(cost_p(f), cost_cap) over a log grid of f in focal_range_w x width,
    then refines with a bounded Brent search in the best grid cell's neighbourhood.
    Returns (focal, per-pair grid argmin (P,)), the latter for diagnostics.
    """
    Fs = np.asarray(Fs, np.float64).reshape(-1, 3, 3)
    w = np.ones(len(Fs)) if weights is None else np.asarray(weights, np.float64)
    pp = principal_point(width, height)
    grid = np.geomspace(focal_range_w[0] * width, focal_range_w[1] * width, FOCAL_GRID)

    def total(f: float | np.ndarray) -> np.ndarray:
        return (w[:, None] * np.minimum(essential_cost(Fs, f, pp), cost_cap)).sum(0)

    curve = total(grid)
    k = int(np.argmin(curve))
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, FOCAL_GRID - 1)]
    res = scipy.optimize.minimize_scalar(lambda f: float(total(f)[0]), bounds=(lo, hi),
                                         method="bounded", options={"xatol": 1e-3})
    focal = float(res.x) if res.fun <= curve[k] else float(grid[k])
    per_pair = grid[np.argmin(essential_cost(Fs, grid, pp), axis=1)]
    return focal, per_pair


# --- pair selection ---------------------------------------------------------------------------


def pair_rejection(geo: PairGeometry, width: int, min_median_flow: float = MIN_MEDIAN_FLOW,
                   require_flow: bool = True) -> str | None:
    """Why a pair cannot initialise depth / seed the focal (None when it can).

    require_flow=False skips the median-flow test: such a pair still serves as an extra view in
    the bundle adjustment, where its pose is pinned by wider pairs and its (mostly rotational)
    flow still constrains f. min_median_flow is in px at REFERENCE_WIDTH wide (scaled with width).
    """
    s = width / REFERENCE_WIDTH
    n_inl = int(geo.fundamental.inliers.sum())
    if n_inl < MIN_INLIERS:
        return f"{n_inl} F inliers (< {MIN_INLIERS})"
    if require_flow and geo.median_flow < min_median_flow * s:
        return f"median flow {geo.median_flow:.1f} px (< {min_median_flow * s:.1f})"
    if geo.homography_parallax < MIN_HOMOGRAPHY_PARALLAX * s:
        return (f"homography explains the flow to {geo.homography_parallax:.2f} px "
                f"(< {MIN_HOMOGRAPHY_PARALLAX * s:.2f}): pure rotation or planar scene")
    return None


def auto_pairs(n_frames: int, gaps: Sequence[int] = AUTO_PAIR_GAPS,
               stride: int = AUTO_PAIR_STRIDE) -> list[tuple[int, int]]:
    """Pairs (i, i + gap) for i every ``stride`` frames and each gap, within n_frames."""
    return [(i, i + g) for i in range(0, n_frames, stride) for g in gaps if i + g < n_frames]


def search_gaps(max_gap: int, min_gap: int = SEARCH_MIN_GAP,
                ratio: float = SEARCH_GAP_RATIO) -> list[int]:
    """Gaps min_gap, min_gap * ratio, ... (rounded, distinct) up to max_gap frames."""
    gaps, k = [], 0
    while True:
        g = int(round(min_gap * ratio ** k))
        if g > max_gap:
            return gaps
        if not gaps or g > gaps[-1]:
            gaps.append(g)
        k += 1


def coarse_to_fine(n: int) -> list[int]:
    """0..n-1 in coarse-to-fine order (0, the middle, the quarters, ...): any prefix of it is
    spread over the whole range, so a budget spent early still covers the clip."""
    if n <= 0:
        return []
    order, seen, step = [], set(), 1 << max(0, math.ceil(math.log2(n)))
    while step >= 1:
        for k in range(0, n, step):
            if k not in seen:
                seen.add(k)
                order.append(k)
        step //= 2
    return order


def reference_frames(n_frames: int, refs: int = SEARCH_REFS, min_gap: int = SEARCH_MIN_GAP) -> list[int]:
    """At most ``refs`` reference frames spread evenly over a clip of n_frames (each with room
    for its shortest gap), in :func:`coarse_to_fine` order."""
    last = n_frames - 1 - min_gap
    if last < 0:
        return []
    pos = np.unique(np.round(np.linspace(0, last, max(1, min(refs, last + 1)))).astype(int))
    return [int(pos[k]) for k in coarse_to_fine(len(pos))]


# --- focal estimation ------------------------------------------------------------------------


@dataclass(frozen=True)
class FocalEstimate:
    """Result of :func:`estimate_focal` (focal in pixels at the frames' resolution)."""

    focal: float  # bundle-adjusted; == focal_mc when refine=False
    focal_mc: float  # robust Mendonca-Cipolla estimate (the bundle adjustment's start)
    width: int
    height: int
    pairs: tuple[tuple[int, int], ...]  # pairs used
    per_pair_focal: np.ndarray  # (P,) each wide pair's own Mendonca-Cipolla argmin (diagnostic)
    rejected: dict = field(default_factory=dict)  # pair -> reason
    bundle: BundleResult | None = None
    stars: tuple[Star, ...] = ()
    wide: tuple[tuple[int, int], ...] = ()  # pairs with enough median flow and parallax
    searched: int = 0  # pairs measured

    @property
    def K(self) -> np.ndarray:
        return intrinsics(self.focal, self.width, self.height)

    @property
    def rms_px(self) -> float:
        return self.bundle.rms_px if self.bundle is not None else float("nan")

    def relative_poses(self) -> dict:
        """{(i, j): (4, 4) T_ji with unit translation} of the used pairs, from the bundle
        adjustment (pairs whose frames ended in different components are left out)."""
        out = {}
        if self.bundle is None:
            return out
        for i, j in self.pairs:
            T = self.bundle.relative_pose(i, j)
            if T is not None and np.linalg.norm(T[:3, 3]) > 0:
                T[:3, 3] /= np.linalg.norm(T[:3, 3])
                out[(i, j)] = T
        return out


def focal_from_stars(stars: Sequence[Star], width: int, height: int, *,
                     Fs: np.ndarray | None = None, refine: bool = True,
                     ) -> tuple[float, float, np.ndarray, BundleResult | None]:
    """Focal of one camera from stars: Mendonca-Cipolla on the fundamental matrices Fs (P, 3, 3)
    (default: every view's), then (refine) the bundle adjustment from there.
    Returns (focal, focal_mc, per-pair MC argmin, bundle)."""
    if not stars:
        raise InputError("focal estimation: no usable frame pairs")
    Fs = np.concatenate([s.Fs for s in stars]) if Fs is None else np.asarray(Fs)
    f_mc, per_pair = focal_from_fundamentals(Fs, width, height)
    if not refine:
        return f_mc, f_mc, per_pair, None
    ba = bundle_adjust_stars(stars, f_mc, width, height)
    return ba.focal, f_mc, per_pair, ba


@dataclass
class PairSearch:
    """What the pair measurements of :func:`estimate_focal` found (filled in place)."""

    width: int
    min_median_flow: float = MIN_MEDIAN_FLOW
    #: whether an extra view (a pair of a star whose reference has a wide pair) needs parallax
    #: itself. False: a view that a homography explains still joins: the star's wide views fix
    #: its points' depths, and its rotation-dominated flow constrains f (rotation
    #: self-calibration); a slow camera (M3DGR's robot) has parallax only at its longest gaps,
    #: so with True its stars keep one or two views and f was measured 59 % off
    view_parallax: bool = False
    #: (i, j) -> (pts, obs, usable, F): the grid observations of the pairs kept
    observations: dict = field(default_factory=dict)
    wide: set = field(default_factory=set)  # pairs with enough median flow and parallax
    rejected: dict = field(default_factory=dict)  # pair -> reason
    searched: int = 0  # pairs measured (flow + RANSAC)
    #: why the pairs without parallax have none, by class (a one-line summary, not per pair)
    reasons: Counter = field(default_factory=Counter)
    gaps: set = field(default_factory=set)  # the gaps (frames) measured

    def measure(self, frames, i: int, j: int, preset: str, dis) -> str:
        """Measure pair (i, j): 'wide', 'view' (kept as an extra view), 'rejected' or 'failed'
        (no model: no motion or no overlap)."""
        self.searched += 1
        self.gaps.add(abs(j - i))
        try:
            geo = pair_geometry(frames[i], frames[j], (i, j), preset=preset, dis=dis)
        except InputError as err:  # too few confident correspondences / RANSAC failure / unreadable
            self.rejected[(i, j)] = str(err)
            self.reasons["no motion or no overlap"] += 1
            return "failed"
        few = int(geo.fundamental.inliers.sum()) < MIN_INLIERS
        why = pair_rejection(geo, self.width, self.min_median_flow, require_flow=False)
        wide = why is None and pair_rejection(geo, self.width, self.min_median_flow) is None
        if not wide:
            self.reasons["too few consistent matches" if few else
                         "too little motion" if geo.median_flow < self.min_median_flow * self.width / REFERENCE_WIDTH
                         else "pure rotation or a plane"] += 1
        if why is not None and (self.view_parallax or not why.startswith("homography")):
            self.rejected[(i, j)] = why
            return "failed" if few else "rejected"
        if wide:
            self.wide.add((i, j))
        # keep only the grid observations: the dense flows of ~100 pairs would not fit in memory
        self.observations[(i, j)] = (*pair_observations(geo), geo.fundamental.F)
        return "wide" if wide else "view"


def search_pairs(frames: Sequence[np.ndarray], search: PairSearch, *, refs: int = SEARCH_REFS,
                 max_pairs: int = SEARCH_PAIRS, max_gap: int | None = None,
                 preset: str = flowmod.DEFAULT_PRESET, dis=None) -> PairSearch:
    """Measure pairs over the whole clip (see the module docstring): references from
    :func:`reference_frames`, each paired at :func:`search_gaps` until WIDE_PER_REF pairs have
    parallax, SEARCH_MAX_FAILURES pairs in a row fail, or the gaps leave the clip; a reference
    starts VIEWS_BELOW_WIDE gaps below the median first wide gap of the references before it.
    Stops after max_pairs pairs. ``frames`` may load lazily (only the pairs' frames are read)."""
    n = len(frames)
    gaps = search_gaps(n - 1 if max_gap is None else min(int(max_gap), n - 1))
    first_wide: list[int] = []  # per reference with a wide pair, the index of its first wide gap
    for r, i in enumerate(reference_frames(n, refs)):
        if search.searched >= max_pairs or (r >= SEARCH_STILL_REFS and not search.wide):
            break
        start = max(0, int(np.median(first_wide)) - VIEWS_BELOW_WIDE) if first_wide else 0
        n_wide = failures = 0
        moved = False
        for k in range(start, len(gaps)):
            j = i + gaps[k]
            if j >= n or search.searched >= max_pairs:
                break
            kind = search.measure(frames, i, j, preset, dis)
            failures = failures + 1 if kind == "failed" else 0
            moved = moved or kind != "failed"
            if kind == "wide":
                if n_wide == 0:
                    first_wide.append(k)
                n_wide += 1
            if n_wide >= WIDE_PER_REF or (moved and failures >= SEARCH_MAX_FAILURES):
                break
    return search


def no_parallax_message(search: PairSearch, n_frames: int) -> str:
    """One line (< 200 characters) for a clip without parallax: what was searched, the most
    common reason once, and what to do."""
    gaps = sorted(search.gaps)
    span = f", gaps {gaps[0]}-{gaps[-1]}" if gaps else ""
    why = f": {search.reasons.most_common(1)[0][0]}" if search.reasons else ""
    return (f"self-calibration: no frame pair has parallax ({search.searched} pairs of {n_frames} frames{span}"
            f"{why}); give the intrinsics: --set data.calibration=PATH")


def estimate_focal(frames: Sequence[np.ndarray], pairs: Sequence[tuple[int, int]] | None = None, *,
                   preset: str = flowmod.DEFAULT_PRESET, refine: bool = True,
                   min_median_flow: float = MIN_MEDIAN_FLOW,
                   max_points_per_star: int = STAR_POINTS,
                   seed: int = epipolar.RNG_SEED, refs: int = SEARCH_REFS,
                   max_pairs: int = SEARCH_PAIRS, max_gap: int | None = None) -> FocalEstimate:
    """Self-calibrate one focal length (px) from frame pairs of a video.

    frames: RGB (H, W, 3) uint8 images of one size (any indexable sequence; a lazy one is read
    only where pairs need it); pairs: (i, j) indices into frames, default :func:`auto_pairs` of
    the first START_FRAMES frames, and when none of those has parallax :func:`search_pairs` over
    the whole clip (``refs`` reference frames, at most ``max_pairs`` pairs, gaps up to
    ``max_gap``). Pairs sharing a first index form a star (multi-view tracks); stars that share
    frames are tied together in the bundle adjustment. Pairs with enough median flow and
    parallax ("wide") seed the Mendonca-Cipolla estimate and the stars; pairs that only lack
    median flow join as extra views; the rest are rejected (reasons in the result). InputError
    (one line, :func:`no_parallax_message`) when no wide pair is found.
    """
    if len(frames) < 2:
        raise InputError("frames: need at least 2 images to estimate a focal length, "
                         f"got {len(frames)}")
    height, width = np.asarray(frames[0]).shape[:2]
    dis = flowmod.make_dis(preset)
    search = PairSearch(width, min_median_flow)
    if pairs is None:
        # the clip's start first, as a camera that moves from the first frame needs (short gaps,
        # views with parallax only); only a start without parallax is searched over the whole clip
        start = PairSearch(width, min_median_flow, view_parallax=True)
        for i, j in auto_pairs(min(len(frames), START_FRAMES)):
            start.measure(frames, i, j, preset, dis)
        if start.wide:
            search = start
        else:
            search.searched, search.reasons, search.gaps = start.searched, start.reasons, start.gaps
            search_pairs(frames, search, refs=refs, max_pairs=max_pairs + start.searched, max_gap=max_gap,
                         preset=preset, dis=dis)
    else:
        for i, j in (tuple(map(int, p)) for p in pairs):
            if not (0 <= i < len(frames) and 0 <= j < len(frames)) or i == j:
                raise InputError(f"pairs: ({i}, {j}) is not a pair of distinct indices below "
                                 f"{len(frames)}")
            search.measure(frames, i, j, preset, dis)
    observations, rejected, wide = search.observations, search.rejected, search.wide
    if not wide:
        raise InputError(no_parallax_message(search, len(frames)))
    wide_refs = {i for i, _ in wide}
    for p in sorted(observations):
        if p[0] not in wide_refs:
            rejected[p] = "its first frame has no pair with enough median flow"
            del observations[p]
    stars = build_stars(observations, max_points_per_star, seed, wide=wide)
    Fs = np.stack([observations[p][3] for p in sorted(wide)])
    f, f_mc, per_pair, ba = focal_from_stars(stars, width, height, Fs=Fs, refine=refine)
    used = tuple(sorted(observations))
    return FocalEstimate(f, f_mc, width, height, used, per_pair, rejected, ba, tuple(stars),
                         wide=tuple(sorted(wide)), searched=search.searched)
