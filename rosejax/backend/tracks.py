"""Multi-view tracks from direct flows: the geometry of one frame pair and the "stars" built from it.

A pair (a -> b) is a DIS flow with its forward-backward check, a RANSAC fundamental matrix on
confident grid points and two parallax measures (:func:`pair_geometry`). Every pair of one image
size samples the same regular grid (:func:`rosejax.geometry.epipolar.sample_correspondences`), so
pairs that share a reference frame share points: grouped by reference they form a *star*
(:class:`Star`), one reference frame's grid points followed by direct (not chained, so
drift-free) flow into several other frames. Stars are what the bundle adjustments of
:mod:`rosejax.backend.ba` solve on: for the focal self-calibration (:func:`build_stars` over
frame pairs) and for the keyframes of a run (:func:`keyframe_stars`, with the other frames
observed on the same grid through :func:`grid_observations` / :func:`grid_index`).

Conventions: pixel (row v, col u) centre at (u, v); points are (u, v) float64 pixels.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from rosejax.errors import InputError
from rosejax.frontend import flow as flowmod
from rosejax.geometry import epipolar

#: flow confidence a correspondence needs to be sampled for RANSAC or used in a track. Fixed: a
#: property of DIS's forward-backward error, not of the scene
MIN_FLOW_CONFIDENCE: float = 0.3
#: points per star in the bundle adjustment (random subset of the multi-view grid tracks).
#: Fixed: f and the poses are determined well before this, more points only cost solve time
STAR_POINTS: int = 400
#: a star (or one of its views) needs this many usable points to take part. Fixed: the fewest
#: that pin a relative pose (5 DoF) with a wide margin for the robust loss
MIN_POINTS_PER_STAR: int = 30


# --- pair geometry ---------------------------------------------------------------------------


@dataclass(frozen=True)
class PairGeometry:
    """Flow, RANSAC F and parallax measures of one frame pair (a -> b)."""

    pair: tuple[int, int]
    flow: flowmod.FlowResult
    fundamental: epipolar.FundamentalResult
    median_flow: float  # px, over valid (fb-consistent) pixels
    homography_parallax: float  # px, median |p_b - H p_a| over the F inliers

    @property
    def inlier_pts(self) -> tuple[np.ndarray, np.ndarray]:
        m = self.fundamental.inliers
        return self.fundamental.pts0[m], self.fundamental.pts1[m]


def homography_parallax(pts0: np.ndarray, pts1: np.ndarray, seed: int = epipolar.RNG_SEED) -> float:
    """Median residual (px) of a RANSAC homography: ~flow noise for pure rotation or a plane."""
    cv2.setRNGSeed(seed)
    H, _ = cv2.findHomography(pts0, pts1, cv2.USAC_MAGSAC, epipolar.RANSAC_THRESHOLD_PX)
    if H is None:
        return float("inf")
    q = np.c_[pts0, np.ones(len(pts0))] @ H.T
    return float(np.median(np.linalg.norm(q[:, :2] / q[:, 2:3] - pts1, axis=1)))


def pair_geometry(rgb_a: np.ndarray, rgb_b: np.ndarray, pair: tuple[int, int] = (0, 1), *,
                  preset: str = flowmod.DEFAULT_PRESET, dis=None) -> PairGeometry:
    """Flow a -> b (with fb check), RANSAC F on confident grid points, parallax measures."""
    fr = flowmod.flow_with_check(rgb_a, rgb_b, preset=preset, dis=dis)
    fund = epipolar.estimate_fundamental(fr.flow, fr.confidence, min_confidence=MIN_FLOW_CONFIDENCE)
    med = float(np.median(np.linalg.norm(fr.flow[fr.valid], axis=-1))) if fr.valid.any() else 0.0
    m = fund.inliers
    hpar = homography_parallax(fund.pts0[m], fund.pts1[m]) if m.sum() >= 8 else 0.0
    return PairGeometry(tuple(pair), fr, fund, med, hpar)


# --- stars -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Star:
    """Grid points of one reference frame followed by flow into V other frames.

    Direct flows ref -> view (not chained) give multi-view tracks without drift; the views of one
    star share the points' depths, which is what makes the bundle adjustment constrain f far
    better than independent two-view fits (a scale-consistent three-or-more-view geometry).
    """

    ref: int
    views: tuple[int, ...]  # V frame indices
    pts: np.ndarray  # (N, 2) float64 pixels (u, v) in the reference frame
    obs: np.ndarray  # (V, N, 2) float64 pixels in each view
    mask: np.ndarray  # (V, N) bool: fb-consistent and an F inlier of that pair
    Fs: np.ndarray  # (V, 3, 3) each pair's RANSAC F (ref -> view)


def pair_observations(geo: PairGeometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All grid points of a pair: (pts (N, 2), obs (N, 2), usable (N,) bool).

    Usable: flow confidence above MIN_FLOW_CONFIDENCE and within the RANSAC threshold of the
    pair's F. The grid is the same for every pair of one size, so pairs sharing a reference frame
    share points.
    """
    h, w = geo.flow.flow.shape[:2]
    pts, obs, conf = epipolar.sample_correspondences(geo.flow.flow, geo.flow.confidence,
                                                     max_points=h * w, min_confidence=-1.0)
    hom = lambda x: np.c_[x, np.ones(len(x))]  # noqa: E731
    res = epipolar.signed_sampson(geo.fundamental.F, hom(pts), hom(obs))
    usable = (conf > MIN_FLOW_CONFIDENCE) & (np.abs(res) < epipolar.RANSAC_THRESHOLD_PX)
    return pts, obs, usable


def build_stars(observations: dict, max_points: int = STAR_POINTS,
                seed: int = epipolar.RNG_SEED, wide: set | None = None) -> list[Star]:
    """Group pair observations {(i, j): (pts, obs, usable, F)} by reference frame i into stars.

    Keeps points usable in at least min(2, V) views (multi-view tracks first), at most
    max_points per star (random subset, fixed seed). wide: the pairs with enough parallax to
    initialise a star (default: all); a reference frame without one is dropped, and the widest
    such pair becomes the star's view 0 (the one that sets its initial scale).
    """
    rng = np.random.default_rng(seed)
    wide = set(observations) if wide is None else set(wide)
    by_ref: dict[int, list] = {}
    for (i, j), item in sorted(observations.items()):
        by_ref.setdefault(i, []).append((j, *item))
    stars = []
    for ref, items in by_ref.items():
        wide_views = [it[0] for it in items if (ref, it[0]) in wide]
        if not wide_views:
            continue
        first = max(wide_views)
        items = sorted(items, key=lambda it: it[0] != first)
        pts = items[0][1]
        obs = np.stack([it[2] for it in items])  # (V, N, 2)
        mask = np.stack([it[3] for it in items])  # (V, N)
        keep = np.flatnonzero(mask.sum(0) >= min(2, len(items)))
        if keep.size > max_points:
            keep = np.sort(rng.choice(keep, max_points, replace=False))
        if keep.size < MIN_POINTS_PER_STAR:
            continue
        stars.append(Star(ref, tuple(it[0] for it in items), pts[keep], obs[:, keep],
                          mask[:, keep], np.stack([it[4] for it in items])))
    return stars


# --- keyframe stars --------------------------------------------------------------------------


def grid_observations(flow: flowmod.FlowResult) -> tuple[np.ndarray, np.ndarray]:
    """(obs (N, 2), usable (N,)) of a flow on the grid of :func:`pair_observations` (same
    points, same order): what a frame contributes to its reference keyframe's star."""
    h, w = flow.flow.shape[:2]
    _, obs, conf = epipolar.sample_correspondences(flow.flow, flow.confidence, max_points=h * w,
                                                   min_confidence=-1.0)
    return obs.astype(np.float32), conf > MIN_FLOW_CONFIDENCE


def grid_index(pts: np.ndarray, width: int) -> np.ndarray:
    """Index of grid pixels (N, 2) in the order of :func:`grid_observations`."""
    step = epipolar.grid_step(width)
    off = step // 2
    n_u = len(range(off, width, step))
    u, v = np.round(pts[:, 0]).astype(int), np.round(pts[:, 1]).astype(int)
    return ((v - off) // step) * n_u + (u - off) // step


def point_in_mask(mask: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(N,) bool: whether (u, v) points fall on True pixels of an (H, W) mask (outside: False)."""
    h, w = mask.shape
    u, v = np.round(pts[:, 0]).astype(int), np.round(pts[:, 1]).astype(int)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    out = np.zeros(len(pts), bool)
    out[inside] = mask[v[inside], u[inside]]
    return out


def keyframe_stars(images: Sequence[np.ndarray], frame_ids: Sequence[int], span: int, *,
                   extra_views: dict | None = None, views_per_star: int = 7,
                   preset: str = flowmod.DEFAULT_PRESET, max_points: int = STAR_POINTS,
                   seed: int = epipolar.RNG_SEED, masks: Sequence[np.ndarray] | None = None) -> list[Star]:
    """Stars of a keyframe sequence: keyframe i as reference, the next ``span`` keyframes as
    views (direct flows, so tracks do not drift). images[i] is keyframe frame_ids[i].
    masks[i] (H, W) bool, True = dynamic: observations on a mover in either view are unusable.

    extra_views: {keyframe frame id: [(frame, obs (N, 2), usable (N,))]} — the other frames,
    observed on the grid of :func:`grid_observations` by the flow from that keyframe. A star
    with more than ``views_per_star`` views is split into several stars of the same reference,
    each with the keyframe views (they fix the points' depths) and a share of the others.
    """
    dis = flowmod.make_dis(preset)
    extra_views = extra_views or {}
    stars = []
    for a in range(len(images)):
        observations = {}
        for b in range(a + 1, min(len(images), a + span + 1)):
            pair = (frame_ids[a], frame_ids[b])
            try:
                geo = pair_geometry(images[a], images[b], pair, preset=preset, dis=dis)
            except InputError:
                continue
            pts, obs, usable = pair_observations(geo)
            if masks is not None:
                usable = usable & ~point_in_mask(masks[a], pts) & ~point_in_mask(masks[b], obs)
            observations[pair] = (pts, obs, usable, geo.fundamental.F)
        if not observations:
            continue
        pts = next(iter(observations.values()))[0]
        others = extra_views.get(frame_ids[a], [])
        room = max(1, views_per_star - len(observations))
        chunks = [others[i:i + room] for i in range(0, len(others), room)] or [[]]
        for c, chunk in enumerate(chunks):
            obs = dict(observations)
            for frame, o, usable in chunk:
                obs[(frame_ids[a], int(frame))] = (pts, np.asarray(o, np.float64), np.asarray(usable), np.zeros((3, 3)))
            stars += build_stars(obs, max_points, seed + c)
    return stars
