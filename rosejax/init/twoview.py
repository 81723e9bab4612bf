"""Uncalibrated two-view initialisation: focal self-calibration, relative pose, dense depth D~.

No depth/pose network exists offline (MODELS.md), so the coarse initialisation of the paper
(CUT3R + PromptDA) is replaced by classic geometry on dense DIS flow:

1. **Focal length** (:func:`estimate_focal`). Principal point at the image centre, square pixels,
   zero skew, one focal f for the whole video. Frame pairs (i, i + gap) share reference frames:
   all pairs of one reference form a *star* of direct-flow tracks (grid points of frame i seen in
   frames i + gap). (a) For each pair a RANSAC fundamental matrix F is fitted to confident flow
   correspondences (:mod:`rosejax.geometry.epipolar`); with the right f, ``E = K^T F K`` has two
   equal singular values, so the Mendonca-Cipolla cost ``(s1 - s2) / s1`` summed over the wide
   pairs (each capped, so one bad F cannot dominate) is minimised over a log grid of f in
   [0.3, 3] x width and refined by a bounded Brent search. (b) That seeds a bundle adjustment
   (:func:`bundle_adjust_stars`) of f and the poses of all frames on the reprojection errors of
   all tracks, point depths eliminated in closed form, robust loss, exact Jacobians from JAX.
   Frames shared between stars tie them into one trajectory: the multi-view constraints fix f
   far better than the pairs' F (measured on TUM teddy, 640x480: Mendonca-Cipolla alone +4..+7 %,
   the bundle adjustment within 1.5 %). Pairs are rejected when they have too few inliers or no
   parallax (a homography explains the flow: pure rotation or a plane); pairs with little median
   flow still join as extra views of a star whose reference has a wide pair.
2. **Relative pose** (:func:`relative_pose`): 5-point essential matrix (USAC) and ``K^T F K`` as
   two candidates, ``cv2.recoverPose`` for the cheirality choice, robust Sampson refinement on
   each candidate's inliers, lower MSAC cost wins.
3. **Dense depth** (:func:`triangulate_flow`, pure JAX): every pixel's flow correspondence is
   triangulated along the ray of view 0 (linear least squares on the two projection equations of
   view 1). Confidence ``W in [0, 1]`` (:func:`depth_confidence`) multiplies the forward-backward
   flow confidence, a triangulation-angle term ``1 - exp(-(angle / ANGLE_REF)^2)`` (depth error
   grows as 1 / angle) and a Sampson term ``exp(-d_sampson / (2 SIGMA^2))`` (flow off its epipolar
   line: moving object or bad flow); pixels behind either camera get 0.

Scale (monocular, so a gauge choice): the depth of view 0 is divided by its median over confident
pixels (W >= SCALE_CONF_MIN), so **median(D~) = 1** there, and ``T_10``'s translation is scaled by
the same factor (the pair's geometry is unchanged). ``scale="unit_baseline"`` keeps ``|t_10| = 1``
instead. The median-depth gauge makes the map's scale independent of how far the camera moved
between the two chosen frames.

Conventions: OpenCV camera frame; pixel (row v, col u) centre at (u, v); ``T_10`` (4, 4) maps
camera-0 coordinates to camera-1 coordinates; flow ``[v, u] = (du, dv)`` from image 0 to image 1.
The principal point of a W x H image is its centre ``((W - 1) / 2, (H - 1) / 2)`` in this
pixel-centre convention.

Host-side parts (flow, RANSAC, the bundle adjustment's outer loop) are numpy/OpenCV/scipy; the
bundle adjustment's residuals and Jacobians, the dense triangulation and its confidence are JAX
(the latter two pure and jit-compatible, so the SLAM core can re-triangulate with refined poses).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, NamedTuple, Sequence

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
import scipy.sparse
import scipy.sparse.linalg
from jaxtyping import Array, Bool, Float

from rosejax.errors import InputError
from rosejax.geometry import epipolar
from rosejax.frontend import flow as flowmod
from rosejax.geometry.warp import apply3, backproject, pixel_grid

# --- focal search ----------------------------------------------------------------------------
#: focal search range as multiples of the image width: 0.3 W (~117 deg horizontal field of view)
#: to 3 W (~19 deg) covers phone, action and webcam lenses
FOCAL_RANGE_W: tuple[float, float] = (0.3, 3.0)
#: log-spaced grid points of the 1D search (about 1.2 % apart: Brent refines within a cell)
FOCAL_GRID: int = 200
#: cap on one pair's Mendonca-Cipolla cost: a badly conditioned F adds at most this to the sum
MC_COST_CAP: float = 0.05
#: residual scale (px) of the soft-L1 loss of the pose refinement and the bundle adjustment
#: (~ 3-5 x the DIS flow noise: inliers are weighted almost quadratically, outliers linearly)
REFINE_LOSS_SCALE_PX: float = 1.0
REFINE_MAX_NFEV: int = 200
#: points per star in the bundle adjustment (random subset of the multi-view grid tracks)
STAR_POINTS: int = 400
#: bundle-adjustment shapes are padded to multiples of these (stars, points per star)
STAR_BUCKET: int = 8
POINT_BUCKET: int = 100
#: a star (or one of its views) needs this many usable points to take part
MIN_POINTS_PER_STAR: int = 30
#: observations with a reprojection residual above this (px) are dropped before the final solve
BA_OUTLIER_PX: float = 3.0
#: relative cost / step tolerance of the bundle adjustment: 1e-6 stops once f moves < ~0.01 %
BA_FTOL: float = 1e-6
#: Levenberg-Marquardt iterations per solve, initial / largest damping
BA_MAX_ITERS: int = 50
LM_LAMBDA0: float = 1e-3
LM_LAMBDA_MAX: float = 1e8
#: Gauss-Newton steps of the closed-form per-point inverse depth
INV_DEPTH_GN_STEPS: int = 2
#: smallest inverse depth (unit-baseline units): points at most 1e6 baselines away
RHO_MIN: float = 1e-6

# --- pair selection --------------------------------------------------------------------------
#: median flow (px, at 640 wide) a pair needs: with DIS MEDIUM's ~0.2 px error, 25 px of motion
#: keeps the epipolar geometry well conditioned; scaled with the image width
MIN_MEDIAN_FLOW_640: float = 25.0
#: median residual (px at 640 wide) of the RANSAC homography on the F inliers below which a pair
#: counts as pure rotation / planar (no parallax: F, focal and depth are undetermined)
MIN_HOMOGRAPHY_PARALLAX_640: float = 2.0
#: fewest F inliers a pair needs to take part in focal estimation / initialisation
MIN_INLIERS: int = 150
#: flow confidence a correspondence needs to be sampled for RANSAC
MIN_FLOW_CONFIDENCE: float = 0.3
#: default pairs of estimate_focal: (i, i + gap) for every AUTO_PAIR_STRIDE-th frame i. Gaps are
#: multiples of the stride, so the views of one star are the references of others and the bundle
#: adjustment ties them into one trajectory per residue class; 4-16 frames at ~30 Hz span
#: short (rotation-dominated, still informative about f) to wide baselines. Measured on TUM
#: teddy (640x480, 60-100 frames): stride 2 keeps f within ~1.5 %, stride 4 drifts to 2-4 %
AUTO_PAIR_GAPS: tuple[int, ...] = (4, 8, 16)
AUTO_PAIR_STRIDE: int = 2

# --- depth confidence ------------------------------------------------------------------------
#: triangulation angle (degrees) at which the angle term reaches 1 - 1/e; depth error ~ flow
#: error / angle, so 1 degree with ~0.2 px / 535 px flow noise is ~2 % relative depth error
ANGLE_REF_DEG: float = 1.0
#: forward-backward error scale (px) of the flow term of W (fb_confidence: exp(-(e / s)^2),
#: 0 beyond s); see the measured coverage / accuracy trade-off in the issue note
DEPTH_FB_THRESHOLD_PX: float = 2.0
#: Sampson distance scale (px) of the epipolar term
SAMPSON_SIGMA_PX: float = 1.0
#: pixels with W at least this set the median-depth scale
SCALE_CONF_MIN: float = 0.5
#: depths (in the pair's unit-baseline units) beyond this many baselines are treated as at
#: infinity (confidence 0): they carry no depth information
MAX_DEPTH_BASELINES: float = 1000.0


# --- intrinsics ------------------------------------------------------------------------------


def principal_point(width: int, height: int) -> tuple[float, float]:
    """Image centre in the pixel-centre convention: ((W - 1) / 2, (H - 1) / 2)."""
    return (width - 1) / 2.0, (height - 1) / 2.0


def intrinsics(focal: float, width: int, height: int) -> np.ndarray:
    """(3, 3) K with square pixels, zero skew and the principal point at the image centre."""
    cx, cy = principal_point(width, height)
    return np.array([[focal, 0.0, cx], [0.0, focal, cy], [0.0, 0.0, 1.0]])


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


# --- calibrated Sampson refinement (host, scipy) ---------------------------------------------


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def _tangent_basis(t: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal basis of the plane orthogonal to the unit vector t."""
    a = np.eye(3)[int(np.argmin(np.abs(t)))]
    b1 = np.cross(t, a)
    b1 /= np.linalg.norm(b1)
    return np.stack([b1, np.cross(t, b1)])


def fundamental_from_pose(K0: np.ndarray, K1: np.ndarray, R: np.ndarray, t: np.ndarray
                          ) -> np.ndarray:
    """F with x1^T F x0 = 0 for x1 = K1 (R X + t), x0 = K0 X: K1^-T [t]x R K0^-1."""
    return np.linalg.inv(K1).T @ _skew(t) @ R @ np.linalg.inv(K0)


def _signed_sampson(F: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """Signed Sampson residual (px) of (N, 3) homogeneous points: x1^T F x0 / sqrt(den).

    numpy float64 twin of epipolar.sampson_distance (sign kept for least squares): it runs inside
    scipy's host-side solver, where float64 finite differences matter and device round trips
    would dominate.
    """
    fx0 = x0 @ F.T
    ftx1 = x1 @ F
    num = np.sum(x1 * fx0, axis=1)
    den = fx0[:, 0] ** 2 + fx0[:, 1] ** 2 + ftx1[:, 0] ** 2 + ftx1[:, 1] ** 2
    return num / np.sqrt(np.maximum(den, epipolar.SAMPSON_EPS))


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
        return _rodrigues(p[:3]) @ R, t2 / np.linalg.norm(t2)

    def residuals(p):
        return _signed_sampson(fundamental_from_pose(K, K, *pose(p)), x0, x1)

    sol = scipy.optimize.least_squares(residuals, np.zeros(5), loss="soft_l1", f_scale=loss_scale,
                                       x_scale="jac", max_nfev=max_nfev, method="trf")
    R2, t2 = pose(sol.x)
    return R2, t2, float(sol.cost)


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


def pair_rejection(geo: PairGeometry, width: int, min_median_flow_640: float = MIN_MEDIAN_FLOW_640,
                   require_flow: bool = True) -> str | None:
    """Why a pair cannot initialise depth / seed the focal (None when it can).

    require_flow=False skips the median-flow test: such a pair still serves as an extra view in
    the bundle adjustment, where its pose is pinned by wider pairs and its (mostly rotational)
    flow still constrains f.
    """
    s = width / 640.0
    n_inl = int(geo.fundamental.inliers.sum())
    if n_inl < MIN_INLIERS:
        return f"{n_inl} F inliers (< {MIN_INLIERS})"
    if require_flow and geo.median_flow < min_median_flow_640 * s:
        return f"median flow {geo.median_flow:.1f} px (< {min_median_flow_640 * s:.1f})"
    if geo.homography_parallax < MIN_HOMOGRAPHY_PARALLAX_640 * s:
        return (f"homography explains the flow to {geo.homography_parallax:.2f} px "
                f"(< {MIN_HOMOGRAPHY_PARALLAX_640 * s:.2f}): pure rotation or planar scene")
    return None


def auto_pairs(n_frames: int, gaps: Sequence[int] = AUTO_PAIR_GAPS,
               stride: int = AUTO_PAIR_STRIDE) -> list[tuple[int, int]]:
    """Pairs (i, i + gap) for i every ``stride`` frames and each gap, within n_frames."""
    return [(i, i + g) for i in range(0, n_frames, stride) for g in gaps if i + g < n_frames]


# --- multi-view "star" bundle adjustment -----------------------------------------------------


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
    res = _signed_sampson(geo.fundamental.F, hom(pts), hom(obs))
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


def _rodrigues(r, xp=np):
    """(..., 3) rotation vectors -> (..., 3, 3) rotations (numpy or jax.numpy via ``xp``).

    Written in theta^2 with a series below 1e-8 so that it is exact and differentiable at 0,
    where every bundle-adjustment update starts.
    """
    th2 = xp.sum(r * r, axis=-1)[..., None, None]
    small = th2 < 1e-8
    th = xp.sqrt(xp.where(small, 1.0, th2))
    a = xp.where(small, 1.0 - th2 / 6.0, xp.sin(th) / th)
    b = xp.where(small, 0.5 - th2 / 24.0, (1.0 - xp.cos(th)) / xp.where(small, 1.0, th2))
    z = xp.zeros_like(r[..., 0])
    k = xp.stack([xp.stack([z, -r[..., 2], r[..., 1]], -1),
                  xp.stack([r[..., 2], z, -r[..., 0]], -1),
                  xp.stack([-r[..., 1], r[..., 0], z], -1)], -2)
    return xp.eye(3) + a * k + b * (k @ k)


def _project_star(f, pp, pts, obs, mask, R, t, xp=np, gn_steps: int = INV_DEPTH_GN_STEPS):
    """Per-point inverse depth (variable projection) and reprojection residuals of one star.

    pts (N, 2), obs (V, N, 2), mask (V, N), R (V, 3, 3), t (V, 3) -> (rho (N,) inverse depth
    along each reference ray, residuals (V, N, 2) px, 0 off mask). With X = ray / rho the view
    point is proportional to R ray + rho t, so each projection is linear in rho up to the
    division: a linear least-squares start plus a few Gauss-Newton steps gives the
    reprojection-optimal rho in closed form, which removes the N point parameters from the
    outer solver. Works for numpy and jax.numpy (``xp``).
    """
    c = xp.asarray(pp)
    ray = xp.concatenate([(pts - c) / f, xp.ones(pts.shape[:-1] + (1,))], -1)  # (N, 3)
    a = xp.einsum("vij,nj->vni", R, ray)  # (V, N, 3) ray direction in each view
    tt = t[:, None, :]  # (V, 1, 3)
    nrm = (obs - c) / f  # (V, N, 2) normalised observed coordinates
    m = mask[..., None]
    A = nrm * tt[..., 2:3] - tt[..., :2]
    B = a[..., :2] - nrm * a[..., 2:3]
    rho = xp.sum(xp.where(m, A * B, 0.0), (0, 2)) / xp.maximum(
        xp.sum(xp.where(m, A * A, 0.0), (0, 2)), 1e-20)
    rho = xp.maximum(rho, RHO_MIN)

    def residual(rho):
        q = a + rho[None, :, None] * tt  # (V, N, 3)
        z = q[..., 2:3]
        z = xp.where(xp.abs(z) < 1e-9, 1e-9, z)
        return q, z, f * q[..., :2] / z + c - obs

    for _ in range(gn_steps):
        q, z, r = residual(rho)
        J = f * (tt[..., :2] * z - q[..., :2] * tt[..., 2:3]) / z ** 2  # d residual / d rho
        step = xp.sum(xp.where(m, J * r, 0.0), (0, 2)) / xp.maximum(
            xp.sum(xp.where(m, J * J, 0.0), (0, 2)), 1e-20)
        rho = xp.maximum(rho - step, RHO_MIN)
    return rho, xp.where(m, residual(rho)[2], 0.0)


def _init_star(star: Star, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Initial (R (V, 3, 3), t (V, 3), usable views (V,) bool) of a star at intrinsics K.

    Each view's pose comes from its own essential matrix (unit t); the translations of views
    1..V-1 are then scaled to view 0's gauge by the median ratio of their two-view inverse depths
    on shared points.
    """
    V = len(star.views)
    Rs, ts, ok = np.tile(np.eye(3), (V, 1, 1)), np.tile([0.0, 0.0, 1.0], (V, 1)), np.zeros(V, bool)
    for v in range(V):
        mk = star.mask[v]
        if mk.sum() < MIN_POINTS_PER_STAR:
            continue
        try:
            Rs[v], ts[v], _ = _essential_pose(star.pts[mk], star.obs[v][mk], K)
            ok[v] = True
        except InputError:
            continue
    if not ok[0]:
        return Rs, ts, np.zeros(V, bool)
    pp = (K[0, 2], K[1, 2])
    rhos = [_project_star(K[0, 0], pp, star.pts, star.obs[v:v + 1], star.mask[v:v + 1],
                          Rs[v:v + 1], ts[v:v + 1])[0] for v in range(V)]
    for v in range(1, V):
        both = star.mask[0] & star.mask[v]
        if not ok[v] or both.sum() < MIN_POINTS_PER_STAR:
            ok[v] = False
            continue
        ts[v] *= float(np.median(rhos[v][both] / rhos[0][both]))
    return Rs, ts, ok


def _init_graph(stars: Sequence[Star], inits: Sequence[tuple], link: bool = True):
    """Chain the stars' relative poses inits[k] = (R (V, 3, 3), t (V, 3), ok (V,)) into
    absolute poses of frame nodes.

    Stars are taken in reference-frame order. With ``link``, a star whose reference frame already
    has a pose gets its scale from the views that also have one (median ratio of translation
    lengths) and poses its other views; a star that cannot be linked (or every star, without
    ``link``) starts a new component with its reference frame at the origin and its own scale.
    Nodes are (frame, component) pairs with world-to-camera poses in their component's frame.

    Returns (nodes [(frame, comp)], R0 (K, 3, 3), t0 (K, 3), ref_node (S,), view_nodes
    (S, V) (padding: the ref node), views_ok (S, V) bool, kept star indices).
    """
    node_of: dict = {}
    R0: list = []
    t0: list = []

    def add(frame, comp, R, t):
        node_of[(frame, comp)] = len(R0)
        R0.append(R)
        t0.append(t)

    n_comp = 0
    refs, views, oks, kept = [], [], [], []
    for k in sorted(range(len(stars)), key=lambda k: stars[k].ref):
        star = stars[k]
        Rs, ts, ok = inits[k]
        if not ok[0]:
            continue
        comp, lam = None, None
        # link into the first component that poses the reference and one of the views
        for c in range(n_comp if link else 0):
            if (star.ref, c) not in node_of:
                continue
            Ri, ti = R0[node_of[(star.ref, c)]], t0[node_of[(star.ref, c)]]
            ratios = []
            for v, j in enumerate(star.views):
                if ok[v] and (j, c) in node_of:
                    Rj, tj = R0[node_of[(j, c)]], t0[node_of[(j, c)]]
                    t_ji = tj - Rj @ Ri.T @ ti
                    ratios.append(np.linalg.norm(t_ji) / max(np.linalg.norm(ts[v]), 1e-12))
            if ratios:
                comp, lam = c, float(np.median(ratios))
                break
        if comp is None:
            comp, lam = n_comp, 1.0
            n_comp += 1
            add(star.ref, comp, np.eye(3), np.zeros(3))
        Ri, ti = R0[node_of[(star.ref, comp)]], t0[node_of[(star.ref, comp)]]
        for v, j in enumerate(star.views):
            if ok[v] and (j, comp) not in node_of:
                add(j, comp, Rs[v] @ Ri, Rs[v] @ ti + lam * ts[v])
        refs.append(node_of[(star.ref, comp)])
        views.append([node_of[(j, comp)] if ok[v] else node_of[(star.ref, comp)]
                      for v, j in enumerate(star.views)])
        oks.append(ok)
        kept.append(k)
    if not kept:
        raise InputError("bundle adjustment: no frame pair could be initialised")
    nodes = sorted(node_of, key=node_of.get)
    V = max(len(v) for v in views)
    view_nodes = np.array([v + [r] * (V - len(v)) for v, r in zip(views, refs)])
    views_ok = np.array([np.r_[o, np.zeros(V - len(o), bool)] for o in oks])
    return nodes, np.stack(R0), np.stack(t0), np.array(refs), view_nodes, views_ok, kept


class _Problem(NamedTuple):
    """A bundle-adjustment problem: S stars padded to V views and N points, K frame nodes."""

    pts: np.ndarray  # (S, N, 2) reference pixels
    obs: np.ndarray  # (S, V, N, 2) observations
    mask: np.ndarray  # (S, V, N) bool
    ref_node: np.ndarray  # (S,) int
    view_nodes: np.ndarray  # (S, V) int (padding: the ref node, masked out)
    R0: np.ndarray  # (K, 3, 3) initial world-to-camera rotations of the nodes
    t0: np.ndarray  # (K, 3)
    free: np.ndarray  # (1 + 6 K,) bool: [log f, per node (rotation 3, translation 3)]


def _make_problem(stars: Sequence[Star], inits: Sequence[tuple], fix_focal: bool, link: bool):
    """Chain (see _init_graph) and pad stars; fix each component's gauge (root pose and one
    scale coordinate). Returns (problem, nodes, kept star indices)."""
    nodes, R0, t0, refs, view_nodes, views_ok, kept = _init_graph(stars, inits, link)
    # pad to bucketed shapes: each new (S, V, N) costs a ~10 s XLA compile of the Jacobian, so
    # problems of similar size (and both stages of one solve) share one; padded stars observe
    # nothing and touch node 0 only
    V = view_nodes.shape[1]
    S = -(-len(kept) // STAR_BUCKET) * STAR_BUCKET
    N = max(max(len(stars[k].pts) for k in kept), STAR_POINTS)
    N = -(-N // POINT_BUCKET) * POINT_BUCKET
    refs = np.r_[refs, np.zeros(S - len(kept), int)]
    view_nodes = np.concatenate([view_nodes, np.zeros((S - len(kept), V), int)])
    pts, obs, mask = np.zeros((S, N, 2)), np.zeros((S, V, N, 2)), np.zeros((S, V, N), bool)
    for s, k in enumerate(kept):
        v_n, n_n = stars[k].obs.shape[:2]
        pts[s, :n_n], obs[s, :v_n, :n_n] = stars[k].pts, stars[k].obs
        mask[s, :v_n, :n_n] = stars[k].mask & views_ok[s, :v_n, None]
    free = np.ones(1 + 6 * len(nodes), bool)
    free[0] = not fix_focal
    comps = np.array([c for _, c in nodes])
    for c in np.unique(comps):
        members = np.flatnonzero(comps == c)
        root = members[0]
        free[1 + 6 * root: 7 + 6 * root] = False  # the component's frame
        far = members[np.argmax(np.linalg.norm(t0[members], axis=1))]
        if np.linalg.norm(t0[far]) > 0:  # the component's scale: its largest translation entry
            free[4 + 6 * far + int(np.argmax(np.abs(t0[far])))] = False
    return _Problem(pts, obs, mask, refs, view_nodes, R0, t0, free), nodes, kept


def _node_pose(q, R0, t0, xp=np):
    """Node pose parameters q (..., 6) -> (R (..., 3, 3), t (..., 3)): left rotation update and
    additive translation update of (R0, t0)."""
    return _rodrigues(q[..., :3], xp) @ R0, t0 + q[..., 3:]


def _star_residuals_jax(log_f, q_ref, q_views, R0_ref, t0_ref, R0_views, t0_views, pts, obs,
                        mask, pp):
    """One star's residuals (V, N, 2) from log f and the pose parameters of its ref (6) and
    view (V, 6) nodes: relative poses T_ji = T_j T_i^-1, closed-form depths, reprojection."""
    R_i, t_i = _node_pose(q_ref, R0_ref, t0_ref, jnp)
    R_j, t_j = _node_pose(q_views, R0_views, t0_views, jnp)
    R_ji = R_j @ R_i.T
    t_ji = t_j - jnp.einsum("vij,j->vi", R_ji, t_i)
    return _project_star(jnp.exp(log_f), pp, pts, obs, mask, R_ji, t_ji, jnp)[1]


def _soft_l1(r2, c):
    """scipy's soft-L1 loss of squared residuals r2 at scale c: 2 c^2 (sqrt(1 + r2 / c^2) - 1)."""
    return 2.0 * c * c * (jnp.sqrt(1.0 + r2 / (c * c)) - 1.0)


def _star_normal_equations(log_f, q_ref, q_views, *consts_and_c):
    """IRLS Gauss-Newton blocks of one star over [log f, q_ref (6), q_views (6 V)]:
    (H (7+6V, 7+6V), g (7+6V,), cost). Soft-L1 as reweighted least squares: each observation
    (2 residuals) gets the weight rho'(|r|^2) = 1 / sqrt(1 + |r|^2 / c^2)."""
    *consts, c = consts_and_c
    r = _star_residuals_jax(log_f, q_ref, q_views, *consts)  # (V, N, 2)
    d = jax.jacfwd(_star_residuals_jax, argnums=(0, 1, 2))(log_f, q_ref, q_views, *consts)
    J = jnp.concatenate([d[0].reshape(-1, 1), d[1].reshape(r.size, -1),
                         d[2].reshape(r.size, -1)], axis=1)  # (V N 2, 7 + 6 V)
    r2 = jnp.sum(r * r, -1)
    w = jnp.repeat((1.0 / jnp.sqrt(1.0 + r2 / (c * c))).reshape(-1), 2)  # (V N 2,)
    Jw = J * w[:, None]
    return J.T @ Jw, Jw.T @ r.reshape(-1), jnp.sum(_soft_l1(r2, c))


_AXES = (None, 0, 0, 0, 0, 0, 0, 0, 0, 0, None, None)
_batched_normal_equations = jax.jit(jax.vmap(_star_normal_equations, in_axes=_AXES))
_batched_residuals = jax.jit(jax.vmap(_star_residuals_jax, in_axes=_AXES[:-1]))


class _Evaluator:
    """Evaluates the padded problem in JAX (float64; construct and call inside
    ``jax.enable_x64(True)``) from the global parameter vector x = [log f, node params (6 K)]."""

    def __init__(self, prob: _Problem, mask: np.ndarray, pp, loss_scale: float):
        self.prob = prob
        f64 = lambda a: jnp.asarray(a, jnp.float64)  # noqa: E731
        self.consts = (f64(prob.R0[prob.ref_node]), f64(prob.t0[prob.ref_node]),
                       f64(prob.R0[prob.view_nodes]), f64(prob.t0[prob.view_nodes]),
                       f64(prob.pts), f64(prob.obs), jnp.asarray(mask), f64(pp))
        self.c = f64(loss_scale)
        S, V = prob.view_nodes.shape
        # global column of each star's block column: [log f, ref node (6), view nodes (6 V)]
        node_cols = lambda n: 1 + 6 * n[..., None] + np.arange(6)  # noqa: E731
        self.cols = np.concatenate([np.zeros((S, 1), int), node_cols(prob.ref_node),
                                    node_cols(prob.view_nodes).reshape(S, 6 * V)], axis=1)

    def _args(self, x):
        q = x[1:].reshape(-1, 6)  # gathered in numpy: eager JAX gathers would compile per shape
        return (jnp.asarray(x[0], jnp.float64), jnp.asarray(q[self.prob.ref_node], jnp.float64),
                jnp.asarray(q[self.prob.view_nodes], jnp.float64))

    def residuals(self, x) -> np.ndarray:
        return np.asarray(_batched_residuals(*self._args(x), *self.consts))  # (S, V, N, 2)

    def cost(self, x) -> float:
        """Soft-L1 cost (same as the normal equations'), from the residuals: one compile less."""
        r2 = np.sum(self.residuals(x) ** 2, axis=-1)
        c2 = float(self.c) ** 2
        return float(np.sum(2.0 * c2 * (np.sqrt(1.0 + r2 / c2) - 1.0)))

    def normal_equations(self, x):
        """Dense (H, g, cost) over all 1 + 6 K parameters (fixed ones included)."""
        Hs, gs, costs = (np.asarray(a) for a in
                         _batched_normal_equations(*self._args(x), *self.consts, self.c))
        n = x.size
        H, g = np.zeros((n, n)), np.zeros(n)
        np.add.at(H, (self.cols[:, :, None], self.cols[:, None, :]), Hs)
        np.add.at(g, self.cols, gs)
        return H, g, float(costs.sum())


def _levenberg_marquardt(ev: _Evaluator, x: np.ndarray, free: np.ndarray, log_f_bounds,
                         max_iters: int) -> tuple[np.ndarray, float]:
    """Robust LM on the free entries of x; returns (x, standard error of log f or NaN).

    Only 1 + 6 K unknowns (K frame nodes; the point depths are eliminated), so the normal
    equations are assembled densely from per-star blocks computed in JAX (exact forward-mode
    Jacobians through the closed-form depths) and solved by Cholesky.
    """
    idx = np.flatnonzero(free)
    lam = LM_LAMBDA0
    for _ in range(max_iters):
        H, g, cost = ev.normal_equations(x)
        H, g = H[np.ix_(idx, idx)], g[idx]
        diag = np.maximum(np.diag(H), 1e-12)
        improved = False
        while lam < LM_LAMBDA_MAX:
            # sparse LU: H is block diagonal (stage 1) or arrow-shaped around f; a dense
            # factorisation of ~1000 unknowns costs far more on a shared 2-core machine
            dx = scipy.sparse.linalg.spsolve(scipy.sparse.csc_matrix(H + lam * np.diag(diag)), -g)
            if not np.all(np.isfinite(dx)):
                lam *= 4.0
                continue
            x_new = x.copy()
            x_new[idx] += dx
            x_new[0] = np.clip(x_new[0], *log_f_bounds)
            new = ev.cost(x_new)
            if np.isfinite(new) and new < cost:
                improved = True
                break
            lam *= 4.0
        if not improved:
            break
        x, lam = x_new, max(lam / 3.0, 1e-9)
        if cost - new < BA_FTOL * cost or np.max(np.abs(dx)) < BA_FTOL:
            break
    # standard error of log f: Gauss-Newton covariance (IRLS-weighted) scaled by the residual
    # variance. A lower bound in practice: correlated flow errors and rolling shutter make the
    # real scatter larger, so use it to compare setups, not as an error bar.
    sigma = float("nan")
    if free[0]:
        H, _, cost = ev.normal_equations(x)
        n_res = 2 * int(np.asarray(ev.consts[6]).sum())
        var = 2.0 * cost / max(n_res - idx.size, 1)
        try:
            sigma = math.sqrt(var * np.linalg.inv(H[np.ix_(idx, idx)])[0, 0])
        except np.linalg.LinAlgError:
            pass
    return x, sigma


@dataclass(frozen=True)
class BundleResult:
    """Result of :func:`bundle_adjust_stars`."""

    focal: float
    nodes: tuple[tuple[int, int], ...]  # (frame, component) of each pose node
    rotations: np.ndarray  # (K, 3, 3) world-to-camera rotation of each node (its component's frame)
    translations: np.ndarray  # (K, 3); each component's scale is its own (gauge)
    star_index: tuple[int, ...]  # input stars that were adjusted
    inv_depth: list  # per adjusted star (N,) inverse depth of each point along its reference ray
    rms_px: float  # RMS reprojection residual (px per coordinate) over the used observations
    n_obs: int  # observations used after outlier trimming
    sigma_rel: float = float("nan")  # formal standard error of f relative to f (NaN if fixed)

    @property
    def n_components(self) -> int:
        return len({c for _, c in self.nodes})

    def relative_pose(self, i: int, j: int) -> np.ndarray | None:
        """(4, 4) T_ji (camera i -> camera j) when frames i and j share a component."""
        where = {n: k for k, n in enumerate(self.nodes)}
        for (frame, comp), k in where.items():
            if frame == i and (j, comp) in where:
                l = where[(j, comp)]
                R = self.rotations[l] @ self.rotations[k].T
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = R, self.translations[l] - R @ self.translations[k]
                return T
        return None


def _solve(prob: _Problem, pp, x: np.ndarray, bounds, loss_scale: float, outlier_px: float,
           max_iters: int):
    """Two robust LM solves with outlier trimming in between -> (x, mask, sigma_rel, residuals)."""
    mask = prob.mask
    with jax.enable_x64(True):  # float64: residual precision far below the 0.2 px flow noise
        for trim in (False, True):
            if trim:  # drop gross outliers of the first solve, then solve again from there
                r = _Evaluator(prob, mask, pp, loss_scale).residuals(x)
                mask = mask & (np.linalg.norm(r, axis=-1) < outlier_px)
            ev = _Evaluator(prob, mask, pp, loss_scale)
            x, sigma = _levenberg_marquardt(ev, x, prob.free, bounds, max_iters)
        r = ev.residuals(x)
    return x, mask, sigma, r


def _relative_poses(prob: _Problem, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per padded star, each view's pose relative to its reference: (S, V, 3, 3), (S, V, 3)."""
    R, t = _node_pose(x[1:].reshape(-1, 6), prob.R0, prob.t0)
    R_i, t_i = R[prob.ref_node], t[prob.ref_node]  # (S, 3, 3), (S, 3)
    R_ji = R[prob.view_nodes] @ np.swapaxes(R_i, -1, -2)[:, None]
    return R_ji, t[prob.view_nodes] - np.einsum("svij,sj->svi", R_ji, t_i)


def bundle_adjust_stars(stars: Sequence[Star], focal0: float, width: int, height: int, *,
                        fix_focal: bool = False, loss_scale: float = REFINE_LOSS_SCALE_PX,
                        outlier_px: float = BA_OUTLIER_PX, max_iters: int = BA_MAX_ITERS,
                        focal_range_w: tuple[float, float] = FOCAL_RANGE_W) -> BundleResult:
    """Bundle adjustment of f (unless fixed) and the absolute poses of all frames of the stars.

    Frames shared by several stars (a star's views are other stars' references or views) have one
    pose, so the stars' scales and poses must agree: multi-view constraints well beyond those of
    independent pairs. Point depths are eliminated in closed form (variable projection,
    :func:`_project_star`), leaving 1 + 6 x (frames) unknowns. Robust soft-L1 loss (scale
    loss_scale px); in each solve, observations with a residual above outlier_px after a first
    pass are dropped (the closed-form depths are not robust) and the problem is solved again.

    Two stages: every star is first adjusted on its own (f fixed at focal0, all stars batched in
    one block-diagonal problem) so that its views' poses and scale ratios agree with all of its
    tracks; only then are the stars chained into one trajectory and f is freed. Chaining the
    raw two-view poses instead made the result depend on focal0 (local minima) at 320x240.
    """
    pp = principal_point(width, height)
    K0 = intrinsics(focal0, width, height)
    bounds = (math.log(focal_range_w[0] * width), math.log(focal_range_w[1] * width))
    log_f0 = float(np.clip(math.log(focal0), *bounds))
    inits = [_init_star(star, K0) for star in stars]
    if len(stars) > 1:
        prob, _, kept = _make_problem(stars, inits, fix_focal=True, link=False)
        x = np.zeros(prob.free.size)
        x[0] = log_f0
        x, _, _, _ = _solve(prob, pp, x, bounds, loss_scale, outlier_px, max_iters)
        R_ji, t_ji = _relative_poses(prob, x)
        for s, k in enumerate(kept):
            v_n = len(stars[k].views)
            inits[k] = (R_ji[s, :v_n], t_ji[s, :v_n], inits[k][2])
    prob, nodes, kept = _make_problem(stars, inits, fix_focal, link=True)
    x = np.zeros(prob.free.size)
    x[0] = log_f0
    x, mask, sigma, r = _solve(prob, pp, x, bounds, loss_scale, outlier_px, max_iters)
    f = focal0 if fix_focal else math.exp(x[0])
    R, t = _node_pose(x[1:].reshape(-1, 6), prob.R0, prob.t0)
    R_ji, t_ji = _relative_poses(prob, x)
    rhos = [_project_star(f, pp, prob.pts[s], prob.obs[s], mask[s], R_ji[s], t_ji[s])[0]
            [:len(stars[k].pts)] for s, k in enumerate(kept)]
    n_obs = int(mask.sum())
    rms = math.sqrt(float((r ** 2).sum()) / max(n_obs, 1) / 2)
    return BundleResult(f, tuple(nodes), R, t, tuple(kept), rhos, rms, n_obs, sigma)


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


def estimate_focal(frames: Sequence[np.ndarray], pairs: Sequence[tuple[int, int]] | None = None, *,
                   preset: str = flowmod.DEFAULT_PRESET, refine: bool = True,
                   min_median_flow_640: float = MIN_MEDIAN_FLOW_640,
                   max_points_per_star: int = STAR_POINTS,
                   seed: int = epipolar.RNG_SEED) -> FocalEstimate:
    """Self-calibrate one focal length (px) from frame pairs of a video.

    frames: RGB (H, W, 3) uint8 images of one size; pairs: (i, j) indices into frames, default
    :func:`auto_pairs`. Pairs sharing a first index form a star (multi-view tracks); stars that
    share frames are tied together in the bundle adjustment. Pairs with enough median flow and
    parallax ("wide") seed the Mendonca-Cipolla estimate and the stars; pairs that only lack
    median flow join as extra views; the rest are rejected (reasons in the result). InputError
    when no wide pair is left.
    """
    if len(frames) < 2:
        raise InputError("frames: need at least 2 images to estimate a focal length, "
                         f"got {len(frames)}")
    height, width = np.asarray(frames[0]).shape[:2]
    pairs = auto_pairs(len(frames)) if pairs is None else [tuple(map(int, p)) for p in pairs]
    dis = flowmod.make_dis(preset)
    observations, rejected, wide = {}, {}, set()
    for i, j in pairs:
        if not (0 <= i < len(frames) and 0 <= j < len(frames)) or i == j:
            raise InputError(f"pairs: ({i}, {j}) is not a pair of distinct indices below "
                             f"{len(frames)}")
        try:
            geo = pair_geometry(frames[i], frames[j], (i, j), preset=preset, dis=dis)
        except InputError as err:  # too few confident correspondences / RANSAC failure
            rejected[(i, j)] = str(err)
            continue
        why = pair_rejection(geo, width, min_median_flow_640, require_flow=False)
        if why is not None:
            rejected[(i, j)] = why
            continue
        if pair_rejection(geo, width, min_median_flow_640) is None:
            wide.add((i, j))
        # keep only the grid observations: the dense flows of ~100 pairs would not fit in memory
        observations[(i, j)] = (*pair_observations(geo), geo.fundamental.F)
    if not wide:
        detail = "; ".join(f"{p}: {r}" for p, r in list(rejected.items())[:4])
        raise InputError("estimate_focal: no frame pair has enough parallax and inliers "
                         f"({detail})")
    wide_refs = {i for i, _ in wide}
    for p in sorted(observations):
        if p[0] not in wide_refs:
            rejected[p] = "its first frame has no pair with enough median flow"
            del observations[p]
    stars = build_stars(observations, max_points_per_star, seed, wide=wide)
    Fs = np.stack([observations[p][3] for p in sorted(wide)])
    f, f_mc, per_pair, ba = focal_from_stars(stars, width, height, Fs=Fs, refine=refine)
    used = tuple(sorted(observations))
    return FocalEstimate(f, f_mc, width, height, used, per_pair, rejected, ba, tuple(stars))


# --- relative pose ---------------------------------------------------------------------------


def _essential_pose(pts0: np.ndarray, pts1: np.ndarray, K: np.ndarray,
                    seed: int = epipolar.RNG_SEED) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """5-point E (USAC) + cheirality: (R (3, 3), unit t (3,), inliers (N,) bool), x1 = R x0 + t."""
    cv2.setRNGSeed(seed)
    E, mask = cv2.findEssentialMat(pts0, pts1, K, cv2.USAC_MAGSAC, epipolar.RANSAC_CONFIDENCE,
                                   epipolar.RANSAC_THRESHOLD_PX)
    if E is None or E.shape != (3, 3):
        raise InputError("relative pose: no essential matrix found (no parallax?)")
    _, R, t, mask_pose = cv2.recoverPose(E, pts0, pts1, K, mask=mask.copy())
    return R, t.ravel() / np.linalg.norm(t), mask_pose.ravel() > 0


def _pose_from_essential(E: np.ndarray, pts0, pts1, K) -> tuple[np.ndarray, np.ndarray]:
    """Cheirality choice among E's four decompositions (cv2.recoverPose): (R, unit t)."""
    U, _, Vt = np.linalg.svd(E)
    E = U @ np.diag([1.0, 1.0, 0.0]) @ Vt  # nearest essential matrix
    _, R, t, _ = cv2.recoverPose(E, pts0, pts1, K)
    return R, t.ravel() / np.linalg.norm(t)


def _msac_score(pts0, pts1, K, R, t, threshold: float) -> tuple[float, np.ndarray]:
    """Truncated-quadratic (MSAC) Sampson cost of a pose, and its inliers (|r| < threshold)."""
    r = _signed_sampson(fundamental_from_pose(K, K, R, t), np.c_[pts0, np.ones(len(pts0))],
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
    RANSAC sometimes returns a wrong solution (measured: 88 degrees of translation error on one
    320x240 teddy pair). Refining on inliers only matters too: including the outliers under a
    soft-L1 loss moved one teddy pose enough to triple the triangulated depth's error.
    Returns (T_10 (4, 4) with unit translation, inliers of the chosen pose (N,) bool).
    """
    K = np.asarray(K, np.float64)
    R, t, _ = _essential_pose(pts0, pts1, K, seed)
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


# --- dense triangulation (pure JAX) ----------------------------------------------------------


def _ray_equations(flow: Float[Array, "H W 2"], K0: Float[Array, "3 3"], K1: Float[Array, "3 3"],
                   T_10: Float[Array, "4 4"]) -> tuple[Float[Array, "H W 3"], Float[Array, "H W 2"], Float[Array, "H W 2"]]:
    """The two projection equations of view 1 for a point on each view-0 ray: (a (H, W, 3) the
    ray direction R K0^-1 p0 in view 1, A, B (H, W, 2)) with d A = B for the depth d of
    X0 = d K0^-1 p0 and A = rho B for its inverse depth rho; A = a_xy - x1 a_z,
    B = x1 t_z - t_xy, x1 the normalised view-1 coordinates of p0 + flow."""
    h, w = flow.shape[:2]
    uv0 = pixel_grid(h, w, flow.dtype)
    ray0 = backproject(uv0, jnp.ones((h, w), flow.dtype), K0)  # (H, W, 3), z = 1
    n1 = backproject(uv0 + flow, jnp.ones((h, w), flow.dtype), K1)  # (H, W, 3) (x1, y1, 1)
    R, t = T_10[:3, :3], T_10[:3, 3]
    a = apply3(R, ray0)
    return a, a[..., :2] - n1[..., :2] * a[..., 2:3], n1[..., :2] * t[2] - t[:2]


def triangulate_flow(flow: Float[Array, "H W 2"], K0: Float[Array, "3 3"], K1: Float[Array, "3 3"],
                     T_10: Float[Array, "4 4"]
                     ) -> tuple[Float[Array, "H W"], Float[Array, "H W"], Bool[Array, "H W"]]:
    """Triangulate every flow correspondence along the ray of view 0.

    Returns (depth0 (H, W) camera-0 z, triangulation angle (H, W) radians, in_front (H, W):
    positive depth in both views). Solves the two projection equations of view 1 for the depth d
    of X = d K0^-1 p0 in linear least squares: d (a_x - x1 a_z) = x1 t_z - t_x (and y), with
    a = R K0^-1 p0 and (x1, y1) the normalised coordinates of p0 + flow in view 1.
    """
    a, A, B = _ray_equations(flow, K0, K1, T_10)
    t = T_10[:3, 3]
    den = jnp.sum(A * A, axis=-1)
    depth = jnp.sum(A * B, axis=-1) / jnp.maximum(den, 1e-20)  # (H, W)
    X1 = depth[..., None] * a + t  # (H, W, 3) point in view 1
    cos = jnp.sum(a * X1, -1) / jnp.maximum(
        jnp.linalg.norm(a, axis=-1) * jnp.linalg.norm(X1, axis=-1), 1e-20)
    angle = jnp.arccos(jnp.clip(cos, -1.0, 1.0))
    in_front = (depth > 0) & (X1[..., 2] > 0)
    return depth, angle, in_front


def triangulate_inverse_flow(flow: Float[Array, "H W 2"], K0: Float[Array, "3 3"], K1: Float[Array, "3 3"],
                             T_10: Float[Array, "4 4"]) -> tuple[Float[Array, "H W"], Float[Array, "H W 2"], Bool[Array, "H W"]]:
    """Signed inverse depth of every flow correspondence along the ray of view 0, and its parallax.

    Returns (rho (H, W): 1 / camera-0 z, may be <= 0 where noise puts a far point beyond
    infinity; parallax (H, W, 2): d x1 / d rho at rho = 0, the displacement in view 1's
    normalised coordinates per unit inverse depth (its norm is the gain, its direction the
    epipolar line's); ray_ok (H, W): the ray's point at infinity is in front of view 1). With
    X1 ~ a + rho t (a = R K0^-1 p0), x1 (a_z + rho t_z) = a_x + rho t_x is linear in rho:
    rho = A.B / B.B (``_ray_equations``; least squares over both image axes). Flow noise s (normalised units) gives rho the standard deviation s / gain:
    a precision that depends on the ray and the baseline, not on the measured depth, so weighing
    or selecting by it does not favour the measurements that noise made nearer (unlike a weight
    from the triangulated point's own angle).
    """
    a, A, B = _ray_equations(flow, K0, K1, T_10)
    t = T_10[:3, 3]
    rho = jnp.sum(A * B, -1) / jnp.maximum(jnp.sum(B * B, -1), 1e-20)
    az = a[..., 2]
    ray_ok = az > 1e-6
    G = (t[:2] - a[..., :2] / jnp.where(ray_ok, az, 1.0)[..., None] * t[2]) / jnp.where(ray_ok, az, 1.0)[..., None]
    return rho, jnp.where(ray_ok[..., None], G, 0.0), ray_ok


def triangulate_inverse_flow_reference(flow: np.ndarray, K0: np.ndarray, K1: np.ndarray, T_10: np.ndarray
                                       ) -> tuple[np.ndarray, np.ndarray]:
    """Slow per-pixel reference of :func:`triangulate_inverse_flow` (rho, parallax): rho minimises
    the squared reprojection error in view 1's normalised coordinates (a bounded 1D search per
    pixel; equal to the kernel's linear solution where the flow is exact); the parallax is a
    central finite difference of the projection of the ray's point at inverse depth 0."""
    flow, K0, K1, T_10 = (np.asarray(x, np.float64) for x in (flow, K0, K1, T_10))
    h, w = flow.shape[:2]
    R, t = T_10[:3, :3], T_10[:3, 3]
    K0i, K1i = np.linalg.inv(K0), np.linalg.inv(K1)
    rho, parallax = np.zeros((h, w)), np.zeros((h, w, 2))

    def proj(a, r):  # normalised view-1 coordinates of the ray's point at inverse depth r
        X = a + r * t
        return X[:2] / X[2]

    for v in range(h):
        for u in range(w):
            a = R @ (K0i @ np.array([u, v, 1.0]))
            x1 = (K1i @ np.array([u + flow[v, u, 0], v + flow[v, u, 1], 1.0]))[:2]
            res = scipy.optimize.minimize_scalar(lambda r: float(np.sum(np.square(proj(a, r) - x1))),
                                                 bounds=(-10.0, 100.0), method="bounded",
                                                 options=dict(xatol=1e-10))
            rho[v, u] = res.x
            e = 1e-6
            parallax[v, u] = (proj(a, e) - proj(a, -e)) / (2 * e)
    return rho, parallax


def depth_confidence(angle: Float[Array, "H W"], in_front: Bool[Array, "H W"],
                     flow_confidence: Float[Array, "H W"], sampson: Float[Array, "H W"],
                     angle_ref_deg: float = ANGLE_REF_DEG,
                     sampson_sigma_px: float = SAMPSON_SIGMA_PX) -> Float[Array, "H W"]:
    """Per-pixel confidence W in [0, 1] of a triangulated depth (see module docstring)."""
    w_angle = 1.0 - jnp.exp(-jnp.square(angle / jnp.deg2rad(angle_ref_deg)))
    w_epi = jnp.exp(-sampson / (2.0 * sampson_sigma_px ** 2))
    return jnp.where(in_front, flow_confidence * w_angle * w_epi, 0.0)


@jax.jit
def _dense_depth(flow, flow_conf, K, T_10, F):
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
    self-calibrated from this single pair. That last path is unreliable (TUM teddy, four pairs:
    -64 %, -21 %, -2 %, +12 %): use :func:`estimate_focal` over many pairs, as
    :func:`initialize_from_video` does (within ~1.5 % on the same data). Raises InputError when the pair has no parallax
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
                        min_median_flow_640: float = MIN_MEDIAN_FLOW_640,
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
        why = pair_rejection(geo, width, min_median_flow_640)
        if why is None:
            return j, geo
        reasons.append((j, why))
    detail = f"; last tried frame {reasons[-1][0]}: {reasons[-1][1]}" if reasons else ""
    raise InputError(f"no frame in {first + 1}..{last} forms a pair with frame {first} that has "
                     f"enough parallax{detail}")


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


# --- keyframe bundle adjustment (poses given) ------------------------------------------------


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


def point_in_mask(mask: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(N,) bool: whether (u, v) points fall on True pixels of an (H, W) mask (outside: False)."""
    h, w = mask.shape
    u, v = np.round(pts[:, 0]).astype(int), np.round(pts[:, 1]).astype(int)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    out = np.zeros(len(pts), bool)
    out[inside] = mask[v[inside], u[inside]]
    return out


def bundle_adjust_poses(stars: Sequence[Star], frame_ids: Sequence[int], w2c0: np.ndarray,
                        K: np.ndarray, *, fix_focal: bool = True, fixed_frames: Sequence[int] = (),
                        return_structure: bool = False,
                        loss_scale: float = REFINE_LOSS_SCALE_PX,
                        outlier_px: float = BA_OUTLIER_PX, max_iters: int = BA_MAX_ITERS,
                        focal_range_w: tuple[float, float] = FOCAL_RANGE_W):
    """Bundle adjustment of the world-to-camera poses w2c0 (F, 4, 4) of frames ``frame_ids``
    (and of f unless fixed) from stars over those frames, starting from the given poses.

    The gauge is the first frame's pose and the largest translation coordinate of the frame
    furthest from it (so the scale stays that of w2c0). K may have fx != fy and any principal
    point: pixel rows are rescaled by fx / fy so that one focal describes both axes.
    fixed_frames: frames whose poses are held (e.g. keyframes adjusted before, when the other
    frames are added: each then gets a motion-only solve against them).
    Returns (w2c (F, 4, 4), K (3, 3), rms px, observations used), plus with return_structure a
    list of (reference frame, pts (N, 2), depth (N,) in the reference camera, usable (N,)) per star.
    """
    w2c0 = np.asarray(w2c0, np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    node = {int(f): k for k, f in enumerate(frame_ids)}
    kept = [s for s in stars if s.ref in node and all(v in node for v in s.views)]
    if not kept:
        raise InputError("bundle adjustment: no star over the given frames")
    V = max(len(s.views) for s in kept)
    S = -(-len(kept) // STAR_BUCKET) * STAR_BUCKET
    N = -(-max(max(len(s.pts) for s in kept), STAR_POINTS) // POINT_BUCKET) * POINT_BUCKET
    pts, obs, mask = np.zeros((S, N, 2)), np.zeros((S, V, N, 2)), np.zeros((S, V, N), bool)
    refs, view_nodes = np.zeros(S, int), np.zeros((S, V), int)
    ry = fx / fy
    for s, star in enumerate(kept):
        n_pts, n_v = len(star.pts), len(star.views)
        p = star.pts.copy()
        p[:, 1] = cy + (p[:, 1] - cy) * ry
        o = star.obs.copy()
        o[..., 1] = cy + (o[..., 1] - cy) * ry
        pts[s, :n_pts], obs[s, :n_v, :n_pts], mask[s, :n_v, :n_pts] = p, o, star.mask
        refs[s] = node[star.ref]
        view_nodes[s] = [node[v] for v in star.views] + [node[star.ref]] * (V - n_v)
    R0, t0 = w2c0[:, :3, :3], w2c0[:, :3, 3]
    free = np.ones(1 + 6 * len(frame_ids), bool)
    free[0] = not fix_focal
    free[1:7] = False
    rel = t0 - np.einsum("kij,j->ki", R0 @ R0[0].T, t0[0])  # translation relative to frame 0
    far = int(np.argmax(np.linalg.norm(rel, axis=1)))
    for f in fixed_frames:
        if int(f) in node:
            free[1 + 6 * node[int(f)]: 7 + 6 * node[int(f)]] = False
    if far != 0 and not fixed_frames:
        free[4 + 6 * far + int(np.argmax(np.abs(t0[far])))] = False
    prob = _Problem(pts, obs, mask, refs, view_nodes, R0, t0, free)
    width = 2 * cx + 1
    bounds = (math.log(focal_range_w[0] * width), math.log(focal_range_w[1] * width))
    x = np.zeros(free.size)
    x[0] = math.log(fx)
    x, used, _, r = _solve(prob, (cx, cy), x, bounds, loss_scale, outlier_px, max_iters)
    R, t = _node_pose(x[1:].reshape(-1, 6), R0, t0)
    w2c = np.tile(np.eye(4), (len(frame_ids), 1, 1))
    w2c[:, :3, :3], w2c[:, :3, 3] = R, t
    f = math.exp(x[0])
    K_new = np.array([[f, 0, cx], [0, f / ry, cy], [0, 0, 1.0]])
    n_obs = int(used.sum())
    rms = math.sqrt(float((r ** 2).sum()) / max(n_obs, 1) / 2)
    if not return_structure:
        return w2c, K_new, rms, n_obs
    # the adjusted structure: each star's points with their depth in the reference camera (the
    # rescaled rows describe the same rays, so z is the physical depth)
    R_ji, t_ji = _relative_poses(prob, x)
    structure = []
    for s_i, star in enumerate(kept):
        n_pts = len(star.pts)
        rho, _ = _project_star(f, (cx, cy), pts[s_i], obs[s_i], used[s_i], R_ji[s_i], t_ji[s_i])
        rho = rho[:n_pts]
        good = used[s_i, :, :n_pts].any(0) & (rho > RHO_MIN)
        structure.append((star.ref, star.pts, np.where(good, 1.0 / np.maximum(rho, RHO_MIN), 0.0), good))
    return w2c, K_new, rms, n_obs, structure
