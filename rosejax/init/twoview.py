"""Uncalibrated two-view start: relative pose and dense pseudo-depth D~ of the first keyframe.

1. **Partner frame** (:func:`select_second_frame`): the first frame after the start whose pair
   with it has enough median flow, inliers and parallax (:func:`rosejax.init.focal.pair_rejection`).
   A clip whose camera waits or only turns at first starts where the parallax is
   (:func:`find_start_pair`): candidate first frames in turn, each searched at growing gaps and
   the gap then narrowed by bisection (a few pairs, not one per frame).
2. **Focal** (when K is not given): self-calibrated from many pairs by
   :func:`rosejax.init.focal.estimate_focal` (:func:`initialize_from_video`).
3. **Relative pose** (:func:`relative_pose`): 5-point essential matrix (USAC) and ``K^T F K`` as
   two candidates, ``cv2.recoverPose`` for the cheirality choice, robust Sampson refinement on
   each candidate's inliers (:func:`refine_pose`), lower MSAC cost wins.
4. **Dense depth** (:func:`initialize_two_view`): every pixel triangulated with its confidence W
   (:mod:`rosejax.init.triangulate`), depths beyond MAX_DEPTH_BASELINES at confidence 0.

Scale (monocular, so a gauge choice): the depth of view 0 is divided by its median over confident
pixels (W >= SCALE_CONF_MIN), so **median(D~) = 1** there, and ``T_10``'s translation is scaled by
the same factor (the pair's geometry is unchanged). ``scale="unit_baseline"`` keeps ``|t_10| = 1``
instead. The median-depth gauge makes the map's scale independent of how far the camera moved
between the two chosen frames.

Conventions: OpenCV camera frame; pixel (row v, col u) centre at (u, v); ``T_10`` (4, 4) maps
camera-0 coordinates to camera-1 coordinates; flow ``[v, u] = (du, dv)`` from image 0 to image 1.
The principal point of a W x H image is its centre ``((W - 1) / 2, (H - 1) / 2)`` in this
pixel-centre convention.

Host-side parts (flow, RANSAC, the pose refinement) are numpy/OpenCV/scipy; the dense
triangulation and its confidence are JAX.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Sequence

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

from rosejax.backend.ba import REFINE_LOSS_SCALE_PX, rodrigues
from rosejax.backend.tracks import (MIN_FLOW_CONFIDENCE, PairGeometry, build_stars, pair_geometry,
                                    pair_observations)
from rosejax.errors import InputError
from rosejax.frontend import flow as flowmod
from rosejax.geometry import epipolar
from rosejax.geometry.epipolar import fundamental_from_pose, intrinsics, signed_sampson
from rosejax.init.focal import (MIN_INLIERS, MIN_MEDIAN_FLOW, SEARCH_MAX_FAILURES, FocalEstimate,
                                estimate_focal, focal_from_stars, pair_rejection, search_gaps)
from rosejax.init.triangulate import depth_confidence, triangulate_flow

#: most residual evaluations of the robust pose refinement. Fixed: a bound on time; the 5
#: unknowns converge in far fewer from the RANSAC start
REFINE_MAX_NFEV: int = 200
#: forward-backward error scale (px) of the flow term of W (fb_confidence: exp(-(e / s)^2),
#: 0 beyond s); see the measured coverage / accuracy trade-off in the issue note. Fixed: a
#: property of DIS's error, not of the scene
DEPTH_FB_THRESHOLD_PX: float = 2.0
#: pixels with W at least this set the median-depth scale. Fixed: a gauge choice (the median is
#: insensitive to it), not a tuning
SCALE_CONF_MIN: float = 0.5
#: depths (in the pair's unit-baseline units) beyond this many baselines are treated as at
#: infinity (confidence 0): they carry no depth information. Fixed: geometry (their parallax is
#: below the flow noise), not a property of the scene
MAX_DEPTH_BASELINES: float = 1000.0


# --- relative pose ---------------------------------------------------------------------------


def _tangent_basis(t: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal basis of the plane orthogonal to the unit vector t."""
    a = np.eye(3)[int(np.argmin(np.abs(t)))]
    b1 = np.cross(t, a)
    b1 /= np.linalg.norm(b1)
    return np.stack([b1, np.cross(t, b1)])


def refine_pose(pts0: np.ndarray, pts1: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                loss_scale: float = REFINE_LOSS_SCALE_PX, max_nfev: int = REFINE_MAX_NFEV,
                ) -> tuple[np.ndarray, np.ndarray, float]:
    """Robust (soft-L1) least squares of a relative pose on Sampson residuals, K fixed.

    pts0, pts1 (N, 2) pixels; (R, t) the start (x1 = R x0 + t). Parameters: a rotation-vector
    update (3) and a unit-translation update in its tangent plane (2). Returns (R, unit t,
    final robust cost).
    """
    x0, x1 = np.c_[pts0, np.ones(len(pts0))], np.c_[pts1, np.ones(len(pts1))]
    t = np.asarray(t, np.float64) / np.linalg.norm(t)
    basis = _tangent_basis(t)

    def pose(p):
        t2 = t + p[3:] @ basis
        return rodrigues(p[:3]) @ R, t2 / np.linalg.norm(t2)

    def residuals(p):
        return signed_sampson(fundamental_from_pose(K, K, *pose(p)), x0, x1)

    sol = scipy.optimize.least_squares(residuals, np.zeros(5), loss="soft_l1", f_scale=loss_scale,
                                       x_scale="jac", max_nfev=max_nfev, method="trf")
    R2, t2 = pose(sol.x)
    return R2, t2, float(sol.cost)


def _pose_from_essential(E: np.ndarray, pts0, pts1, K) -> tuple[np.ndarray, np.ndarray]:
    """Cheirality choice among E's four decompositions (cv2.recoverPose): (R, unit t)."""
    U, _, Vt = np.linalg.svd(E)
    E = U @ np.diag([1.0, 1.0, 0.0]) @ Vt  # nearest essential matrix
    _, R, t, _ = cv2.recoverPose(E, pts0, pts1, K)
    return R, t.ravel() / np.linalg.norm(t)


def _msac_score(pts0, pts1, K, R, t, threshold: float) -> tuple[float, np.ndarray]:
    """Truncated-quadratic (MSAC) Sampson cost of a pose, and its inliers (|r| < threshold)."""
    r = signed_sampson(fundamental_from_pose(K, K, R, t), np.c_[pts0, np.ones(len(pts0))],
                       np.c_[pts1, np.ones(len(pts1))])
    return float(np.sum(np.minimum(r ** 2, threshold ** 2))), np.abs(r) < threshold


def relative_pose(pts0: np.ndarray, pts1: np.ndarray, K: np.ndarray, *,
                  F: np.ndarray | None = None, refine: bool = True,
                  threshold: float = epipolar.RANSAC_THRESHOLD_PX,
                  seed: int = epipolar.RNG_SEED) -> tuple[np.ndarray, np.ndarray]:
    """Relative pose of view 1 w.r.t. view 0 from (N, 2) pixel correspondences and a shared K.

    Candidates: the 5-point USAC essential matrix and, when given, ``K^T F K`` of the pair's
    fundamental matrix, each decomposed with cv2.recoverPose and (refine) refined by robust
    Sampson least squares on its own inliers; the candidate with the lower MSAC cost on all
    correspondences wins. A second candidate matters: on low-resolution pairs the 5-point
    RANSAC sometimes returns a wrong solution. Refining on inliers only matters too: outliers
    under a soft-L1 loss still move the pose enough to spoil the triangulated depth.
    Returns (T_10 (4, 4) with unit translation, inliers of the chosen pose (N,) bool).
    """
    K = np.asarray(K, np.float64)
    R, t, _ = epipolar.essential_pose(pts0, pts1, K, seed)
    candidates = [(R, t)]
    if F is not None:
        candidates.append(_pose_from_essential(K.T @ np.asarray(F, np.float64) @ K, pts0, pts1, K))
    best = None
    for R, t in candidates:
        _, inl = _msac_score(pts0, pts1, K, R, t, threshold)
        if refine and inl.sum() >= 8:
            R, t, _ = refine_pose(pts0[inl], pts1[inl], K, R, t)
        score, inl = _msac_score(pts0, pts1, K, R, t, threshold)
        if best is None or score < best[2]:
            best = (R, t, score, inl)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = best[0], best[1]
    return T, best[3]


# --- dense depth -----------------------------------------------------------------------------


@jax.jit
def _dense_depth(flow, flow_conf, K, T_10, F):
    """Depth (0 behind a camera), confidence W and Sampson map of a flow at a known pose."""
    depth, angle, in_front = triangulate_flow(flow, K, K, T_10)
    sampson = epipolar.sampson_map(F, flow)
    near_inf = depth > MAX_DEPTH_BASELINES * jnp.linalg.norm(T_10[:3, 3])
    conf = depth_confidence(angle, in_front & ~near_inf, flow_conf, sampson)
    return jnp.where(in_front, depth, 0.0), conf, sampson


# --- two-view initialisation -----------------------------------------------------------------


@dataclass(frozen=True)
class TwoViewResult:
    """Two-view initialisation of frames 0 and 1 (arrays at the images' resolution)."""

    K: np.ndarray  # (3, 3) intrinsics (estimated unless given)
    T_10: np.ndarray  # (4, 4) camera-0 -> camera-1, translation in the depth's units
    depth0: np.ndarray  # (H, W) float32 pseudo-depth D~ of frame 0 (0 where not triangulated)
    conf0: np.ndarray  # (H, W) float32 confidence W in [0, 1]
    F: np.ndarray  # (3, 3) RANSAC fundamental matrix (x1^T F x0 = 0)
    inlier_ratio: float  # F inlier fraction of the sampled confident correspondences
    median_flow: float  # px
    homography_parallax: float  # px
    scale: float  # the factor the unit-baseline depths were divided by
    focal_estimated: bool
    flow: np.ndarray  # (H, W, 2) float32 forward flow 0 -> 1
    sampson: np.ndarray  # (H, W) float32 Sampson distance (px^2) to the F of (K, T_10)


def initialize_two_view(rgb0: np.ndarray, rgb1: np.ndarray, K: np.ndarray | None = None, *,
                        focal: float | None = None, preset: str = flowmod.DEFAULT_PRESET,
                        scale: Literal["median_depth", "unit_baseline"] = "median_depth",
                        seed: int = epipolar.RNG_SEED, check_parallax: bool = True,
                        depth_fb_threshold: float = DEPTH_FB_THRESHOLD_PX) -> TwoViewResult:
    """Pose, pseudo-depth D~ and confidence W of frame 0 from frames 0 and 1.

    K: known intrinsics; else ``focal`` (px, principal point at the centre), else the focal is
    self-calibrated from this single pair. That last path is unreliable (one pair's focal is off
    by tens of percent): use :func:`rosejax.init.focal.estimate_focal` over many pairs, as
    :func:`initialize_from_video` does. Raises InputError when the pair has no parallax
    (check_parallax) or too few consistent correspondences.
    """
    rgb0, rgb1 = np.asarray(rgb0), np.asarray(rgb1)
    height, width = rgb0.shape[:2]
    geo = pair_geometry(rgb0, rgb1, (0, 1), preset=preset)
    why = pair_rejection(geo, width)
    if check_parallax and why is not None:
        raise InputError(f"initialize_two_view: the frame pair cannot be initialised: {why}")
    pts0, pts1 = geo.inlier_pts
    estimated = K is None and focal is None
    if K is None:
        if focal is None:
            stars = build_stars({(0, 1): (*pair_observations(geo), geo.fundamental.F)},
                                seed=seed)
            focal, *_ = focal_from_stars(stars, width, height)
        K = intrinsics(float(focal), width, height)
    K = np.asarray(K, np.float64)
    T, _ = relative_pose(pts0, pts1, K, F=geo.fundamental.F, seed=seed)
    # the depth's own flow weight (wider than the 1 px gate of the RANSAC sampling) and its
    # epipolar term against the F of the final pose, so that W measures consistency with the
    # geometry the depth was triangulated in
    _, flow_conf = flowmod.fb_confidence(geo.flow.fb_error, depth_fb_threshold)
    F_pose = fundamental_from_pose(K, K, T[:3, :3], T[:3, 3])
    depth, conf, sampson = _dense_depth(jnp.asarray(geo.flow.flow), jnp.asarray(flow_conf),
                                        jnp.asarray(K, jnp.float32), jnp.asarray(T, jnp.float32),
                                        jnp.asarray(F_pose / np.linalg.norm(F_pose), jnp.float32))
    depth, conf = np.asarray(depth, np.float64), np.asarray(conf, np.float32)
    s = 1.0
    if scale == "median_depth":
        good = conf >= SCALE_CONF_MIN
        if good.sum() < MIN_INLIERS:
            raise InputError(f"initialize_two_view: only {int(good.sum())} confident depths")
        s = float(np.median(depth[good]))
    elif scale != "unit_baseline":
        raise InputError(f"scale: expected 'median_depth' or 'unit_baseline', got {scale!r}")
    T = T.copy()
    T[:3, 3] /= s
    return TwoViewResult(K, T, (depth / s).astype(np.float32), conf, geo.fundamental.F,
                         geo.fundamental.inlier_ratio, geo.median_flow, geo.homography_parallax,
                         s, estimated, geo.flow.flow, np.asarray(sampson, np.float32))


def select_second_frame(frames: Sequence[np.ndarray], first: int = 0, *,
                        min_median_flow: float = MIN_MEDIAN_FLOW,
                        max_gap: int | None = None, preset: str = flowmod.DEFAULT_PRESET,
                        ) -> tuple[int, PairGeometry]:
    """The first frame after ``first`` whose pair with it has enough median flow, inliers and
    parallax (see :func:`pair_rejection`). Raises InputError naming the best candidate when none
    qualifies."""
    width = np.asarray(frames[first]).shape[1]
    last = len(frames) - 1 if max_gap is None else min(len(frames) - 1, first + max_gap)
    dis = flowmod.make_dis(preset)
    reasons = []
    for j in range(first + 1, last + 1):
        try:
            geo = pair_geometry(frames[first], frames[j], (first, j), preset=preset, dis=dis)
        except InputError as err:
            reasons.append((j, str(err)))
            continue
        why = pair_rejection(geo, width, min_median_flow)
        if why is None:
            return j, geo
        reasons.append((j, why))
    detail = f"; last tried frame {reasons[-1][0]}: {reasons[-1][1]}" if reasons else ""
    raise InputError(f"no frame in {first + 1}..{last} forms a pair with frame {first} that has "
                     f"enough parallax{detail}")


def rotation_from_homography(H: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The rotation R of a pure-rotation homography H = K R K^-1 (pixels of view 0 -> view 1;
    R: camera 0 -> camera 1), projected onto SO(3) (H is known up to scale and noise)."""
    M = np.linalg.inv(K) @ np.asarray(H, np.float64) @ K
    U, _, Vt = np.linalg.svd(M / np.cbrt(np.linalg.det(M)))
    R = U @ Vt
    return R if np.linalg.det(R) > 0 else U @ np.diag([1.0, 1.0, -1.0]) @ Vt


def rotation_between(rgb0: np.ndarray, rgb1: np.ndarray, K: np.ndarray, *,
                     preset: str = flowmod.DEFAULT_PRESET, dis=None,
                     seed: int = epipolar.RNG_SEED) -> np.ndarray | None:
    """Rotation (3, 3) of camera 0 -> camera 1 for a camera that only turns, from the RANSAC
    homography of the flow 0 -> 1 (None: too few confident correspondences or no model)."""
    fl = flowmod.flow_with_check(rgb0, rgb1, preset=preset, dis=dis)
    pts0, pts1, _ = epipolar.sample_correspondences(fl.flow, fl.confidence,
                                                    min_confidence=MIN_FLOW_CONFIDENCE)
    if len(pts0) < MIN_INLIERS:
        return None
    cv2.setRNGSeed(seed)
    H, _ = cv2.findHomography(pts0, pts1, cv2.USAC_MAGSAC, epipolar.RANSAC_THRESHOLD_PX)
    return None if H is None else rotation_from_homography(H, np.asarray(K, np.float64))


def find_start_pair(frames: Sequence[np.ndarray | None], candidates: Sequence[int], *,
                    max_gap: int | None = None, min_median_flow: float = MIN_MEDIAN_FLOW,
                    preset: str = flowmod.DEFAULT_PRESET, dis=None,
                    ) -> tuple[int, int, PairGeometry]:
    """The first candidate frame (in the order given) with a partner within ``max_gap`` frames
    whose pair has enough median flow, inliers and parallax: (first, second, its geometry).

    Per candidate i: gaps from :func:`rosejax.init.focal.search_gaps` until a pair qualifies,
    then bisection between the last gap that did not and the one that did, so the partner is
    near the first frame that qualifies (the shortest baseline: the most overlap) in
    O(log max_gap) pairs. A candidate is given up after SEARCH_MAX_FAILURES failed pairs in a
    row (no model or too few inliers) after one with a model: no overlap left. ``frames[i]`` may be
    None (unreadable). Raises InputError (one line) when no candidate qualifies.
    """
    n = len(frames)
    dis = flowmod.make_dis(preset) if dis is None else dis
    tried = 0

    def test(i: int, j: int) -> tuple[str, PairGeometry | None]:
        nonlocal tried
        tried += 1
        a, b = frames[i], frames[j]
        if a is None or b is None:
            return "skip", None
        try:
            geo = pair_geometry(a, b, (i, j), preset=preset, dis=dis)
        except InputError:
            return "failed", None
        why = pair_rejection(geo, np.asarray(a).shape[1], min_median_flow)
        if why is None:
            return "ok", geo
        return ("failed" if int(geo.fundamental.inliers.sum()) < MIN_INLIERS else "no"), geo

    for i in candidates:
        if not 0 <= i < n - 1 or frames[i] is None:
            continue
        last = n - 1 - i if max_gap is None else min(int(max_gap), n - 1 - i)
        lo, found, failures, moved = 0, None, 0, False  # lo: the longest gap known not to qualify
        for g in search_gaps(last, min_gap=1):
            kind, geo = test(i, i + g)
            if kind == "ok":
                found = (g, geo)
                break
            failures = failures + 1 if kind == "failed" else 0
            moved = moved or kind == "no"
            if moved and failures >= SEARCH_MAX_FAILURES:
                break
            if kind == "no":
                lo = g
        if found is None:
            continue
        hi, geo_hi = found
        while hi - lo > 1:
            mid = (lo + hi) // 2
            kind, geo = test(i, i + mid)
            if kind == "ok":
                hi, geo_hi = mid, geo
            else:
                lo = mid
        return i, i + hi, geo_hi
    raise InputError(f"no frame pair has enough parallax to start the map ({tried} pairs from "
                     f"{len(candidates)} start frames): the camera must move, not only turn, to start a map")


def initialize_from_video(frames: Sequence[np.ndarray], K: np.ndarray | None = None, *,
                          first: int = 0, focal_pairs: Sequence[tuple[int, int]] | None = None,
                          preset: str = flowmod.DEFAULT_PRESET,
                          scale: Literal["median_depth", "unit_baseline"] = "median_depth",
                          ) -> tuple[int, TwoViewResult, FocalEstimate | None]:
    """Pick the baseline partner of frame ``first``, self-calibrate f from many pairs of
    ``frames`` when K is None, and initialise. Returns (second index, result, focal estimate)."""
    second, _ = select_second_frame(frames, first, preset=preset)
    est = None
    if K is None:
        est = estimate_focal(frames, focal_pairs, preset=preset)
        K = est.K
    res = initialize_two_view(frames[first], frames[second], K, preset=preset, scale=scale)
    return second, res, est
