"""Uncalibrated two-view initialisation: focal self-calibration, relative pose, dense depth D~.

No depth/pose network exists offline (MODELS.md), so the coarse initialisation of the paper
(CUT3R + PromptDA) is replaced by classic geometry on dense DIS flow:

1. **Focal length** (:func:`estimate_focal`). Principal point at the image centre, square pixels,
   zero skew, one focal f for the whole video. For each frame pair a RANSAC fundamental matrix F
   is fitted to confident flow correspondences (:mod:`rosejax.geometry.epipolar`). With the right
   f, ``E = K^T F K`` is an essential matrix: two equal singular values and one zero. The
   Mendonca-Cipolla cost ``(s1 - s2) / s1`` of E is summed over pairs (each pair's curve capped, so
   one bad F cannot dominate) on a log grid of f in [0.3, 3] x width and minimised with a bounded
   Brent search. That estimate then seeds a joint nonlinear least squares over f and every pair's
   relative pose (R, unit t) that minimises the Sampson residuals of all RANSAC inliers under
   ``F(f, R, t) = K^-T [t]x R K^-1`` with a robust (soft-L1) loss: the calibrated two-view fit
   uses each correspondence directly instead of a noisy 7-dof F, and pairs with informative
   geometry constrain f most. Pairs are rejected when they have too few inliers or no parallax
   (a homography explains the flow: pure rotation or a plane, where F does not fix f).
2. **Relative pose** (:func:`relative_pose`): 5-point essential matrix (USAC) with the estimated K
   on the inliers, ``cv2.recoverPose`` for the cheirality choice, then the same Sampson
   refinement with f fixed.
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

Host-side parts (flow, RANSAC, scipy least squares) are numpy/OpenCV; the dense triangulation and
confidence are pure JAX (jit-compatible) so the SLAM core can re-triangulate with refined poses.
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
from jaxtyping import Array, Bool, Float

from rosejax.errors import InputError
from rosejax.geometry import epipolar, flow as flowmod
from rosejax.geometry.warp import backproject, pixel_grid

# --- focal search ----------------------------------------------------------------------------
#: focal search range as multiples of the image width: 0.3 W (~117 deg horizontal field of view)
#: to 3 W (~19 deg) covers phone, action and webcam lenses
FOCAL_RANGE_W: tuple[float, float] = (0.3, 3.0)
#: log-spaced grid points of the 1D search (about 1.2 % apart: Brent refines within a cell)
FOCAL_GRID: int = 200
#: cap on one pair's Mendonca-Cipolla cost: a badly conditioned F adds at most this to the sum
MC_COST_CAP: float = 0.05
#: Sampson residual scale (px) of the soft-L1 loss in the joint refinement (~ flow noise x 3)
REFINE_LOSS_SCALE_PX: float = 1.0
#: correspondences per pair used by the joint refinement (random subset of the RANSAC inliers)
REFINE_POINTS_PER_PAIR: int = 600
REFINE_MAX_NFEV: int = 200
#: points per star in the bundle adjustment (random subset of the multi-view grid tracks)
STAR_POINTS: int = 400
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
#: default frame gaps (at ~30 Hz) of the pairs that estimate_focal builds when given none
AUTO_PAIR_GAPS: tuple[int, ...] = (5, 8, 12, 16)
AUTO_PAIR_STRIDE: int = 5

# --- depth confidence ------------------------------------------------------------------------
#: triangulation angle (degrees) at which the angle term reaches 1 - 1/e; depth error ~ flow
#: error / angle, so 1 degree with ~0.2 px / 535 px flow noise is ~2 % relative depth error
ANGLE_REF_DEG: float = 1.0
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


def fundamental_from_pose(K0: np.ndarray, K1: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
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


@dataclass(frozen=True)
class RefineResult:
    focal: float
    rotations: np.ndarray  # (P, 3, 3)
    translations: np.ndarray  # (P, 3) unit vectors
    rms_px: float  # RMS Sampson residual over all used correspondences (px)


def refine_focal_and_poses(correspondences: Sequence[tuple[np.ndarray, np.ndarray]],
                           focal0: float, width: int, height: int,
                           rotations0: np.ndarray, translations0: np.ndarray, *,
                           K: np.ndarray | None = None, loss_scale: float = REFINE_LOSS_SCALE_PX,
                           max_nfev: int = REFINE_MAX_NFEV) -> RefineResult:
    """Joint robust least squares over log f and each pair's (R, unit t) on Sampson residuals.

    correspondences: P pairs of (N_p, 2) pixel points (image a, image b), inliers only;
    rotations0 (P, 3, 3), translations0 (P, 3): initial relative poses x_b = R x_a + t.
    K: fixed intrinsics (any (3, 3)); then only the poses are refined and focal0 is ignored.
    Parameters: [log f] + per pair 3 (rotation-vector update) + 2 (t update in its tangent
    plane); each pair's residuals depend on f and its own 5 parameters only, which the sparse
    Jacobian pattern tells scipy (so finite differences cost a handful of evaluations).
    """
    pp = principal_point(width, height)
    fix_focal = K is not None
    homs = [(np.c_[a, np.ones(len(a))], np.c_[b, np.ones(len(b))]) for a, b in correspondences]
    rots0 = [np.asarray(r, np.float64) for r in rotations0]
    ts0 = [np.asarray(t, np.float64) / np.linalg.norm(t) for t in translations0]
    bases = [_tangent_basis(t) for t in ts0]
    n_f = 0 if fix_focal else 1
    P = len(homs)

    def unpack(x: np.ndarray):
        f = float(K[0, 0]) if fix_focal else float(np.exp(x[0]))
        poses = []
        for p in range(P):
            q = x[n_f + 5 * p: n_f + 5 * p + 5]
            R = _rodrigues(q[:3]) @ rots0[p]
            t = ts0[p] + q[3:] @ bases[p]
            poses.append((R, t / np.linalg.norm(t)))
        return f, poses

    def residuals(x: np.ndarray) -> np.ndarray:
        f, poses = unpack(x)
        Kx = np.asarray(K, np.float64) if fix_focal else np.array(
            [[f, 0.0, pp[0]], [0.0, f, pp[1]], [0.0, 0.0, 1.0]])
        return np.concatenate([_signed_sampson(fundamental_from_pose(Kx, Kx, R, t), x0, x1)
                               for (x0, x1), (R, t) in zip(homs, poses)])

    counts = [len(h[0]) for h in homs]
    sparsity = np.zeros((sum(counts), n_f + 5 * P), bool)
    row = 0
    for p, c in enumerate(counts):
        sparsity[row:row + c, :n_f] = True
        sparsity[row:row + c, n_f + 5 * p: n_f + 5 * p + 5] = True
        row += c
    x0 = np.zeros(n_f + 5 * P)
    if not fix_focal:
        x0[0] = math.log(focal0)
    sol = scipy.optimize.least_squares(residuals, x0, jac_sparsity=sparsity, loss="soft_l1",
                                       f_scale=loss_scale, x_scale="jac", max_nfev=max_nfev,
                                       method="trf")
    f, poses = unpack(sol.x)
    r = residuals(sol.x)
    return RefineResult(f, np.stack([R for R, _ in poses]), np.stack([t for _, t in poses]),
                        float(np.sqrt(np.mean(r ** 2))))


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


def pair_rejection(geo: PairGeometry, width: int, min_median_flow_640: float = MIN_MEDIAN_FLOW_640
                   ) -> str | None:
    """Why a pair cannot constrain f / initialise depth (None when it can)."""
    s = width / 640.0
    n_inl = int(geo.fundamental.inliers.sum())
    if n_inl < MIN_INLIERS:
        return f"{n_inl} F inliers (< {MIN_INLIERS})"
    if geo.median_flow < min_median_flow_640 * s:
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
                seed: int = epipolar.RNG_SEED) -> list[Star]:
    """Group pair observations {(i, j): (pts, obs, usable, F)} by reference frame i into stars.

    Keeps points usable in at least min(2, V) views (multi-view tracks first), at most
    max_points per star (random subset, fixed seed).
    """
    rng = np.random.default_rng(seed)
    by_ref: dict[int, list] = {}
    for (i, j), item in sorted(observations.items()):
        by_ref.setdefault(i, []).append((j, *item))
    stars = []
    for ref, items in by_ref.items():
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


class _Batch(NamedTuple):
    """Stars padded to S x V x N (masks zero on padding)."""

    pts: np.ndarray  # (S, N, 2)
    obs: np.ndarray  # (S, V, N, 2)
    mask: np.ndarray  # (S, V, N) bool
    R0: np.ndarray  # (S, V, 3, 3) initial rotations (ref -> view)
    t0: np.ndarray  # (S, V, 3) initial translations, |t0[:, 0]| = 1
    basis: np.ndarray  # (S, 2, 3) tangent basis of t0[:, 0]
    free: np.ndarray  # (S, V, 6) bool: which pose parameters exist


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


def _star_poses(q, R0, t0, basis, xp=np):
    """Pose parameters q (V, 6) of one star -> rotations (V, 3, 3), translations (V, 3).

    q[v, :3] rotates on the left of R0[v]; q[v, 3:] moves t0[v]. View 0 keeps a unit translation
    moved in its tangent plane (q[0, 3:5]; q[0, 5] unused): that is the star's scale gauge.
    """
    R = _rodrigues(q[:, :3], xp) @ R0
    first = t0[0] + q[0, 3:5] @ basis
    first = first / xp.linalg.norm(first)
    t = xp.concatenate([first[None], t0[1:] + q[1:, 3:]], axis=0)
    return R, t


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


def _make_batch(stars: Sequence[Star], K: np.ndarray) -> tuple[_Batch, list[int]]:
    """Pad stars (views that failed to initialise are masked out) -> (batch, kept star indices)."""
    inits = [(k, (s, *_init_star(s, K))) for k, s in enumerate(stars)]
    inits = [(k, it) for k, it in inits if it[3][0]]
    if not inits:
        raise InputError("bundle adjustment: no frame pair could be initialised")
    S = len(inits)
    V = max(len(it[0].views) for _, it in inits)
    N = max(len(it[0].pts) for _, it in inits)
    pts, obs = np.zeros((S, N, 2)), np.zeros((S, V, N, 2))
    mask, free = np.zeros((S, V, N), bool), np.zeros((S, V, 6), bool)
    R0, t0 = np.tile(np.eye(3), (S, V, 1, 1)), np.tile([0.0, 0.0, 1.0], (S, V, 1))
    basis = np.zeros((S, 2, 3))
    for s, (_, (star, Rs, ts, ok)) in enumerate(inits):
        v_n, n_n = star.obs.shape[:2]
        pts[s, :n_n], obs[s, :v_n, :n_n] = star.pts, star.obs
        mask[s, :v_n, :n_n] = star.mask & ok[:, None]
        R0[s, :v_n], t0[s, :v_n] = Rs, ts
        free[s, :v_n] = ok[:, None]
        free[s, 0, 5] = False  # view 0: unit translation, 2 tangent parameters
        basis[s] = _tangent_basis(ts[0])
    return _Batch(pts, obs, mask, R0, t0, basis, free), [k for k, _ in inits]


@dataclass(frozen=True)
class BundleResult:
    """Result of :func:`bundle_adjust_stars` (lists follow the kept stars)."""

    focal: float
    star_index: tuple[int, ...]  # indices (into the input stars) that were adjusted
    rotations: list  # per star (V, 3, 3) ref -> view
    translations: list  # per star (V, 3); view 0 has unit norm (the star's gauge)
    inv_depth: list  # per star (N,) inverse depth of each point along its reference ray
    rms_px: float  # RMS reprojection residual over the used observations
    n_obs: int  # observations used after outlier trimming


def _star_residuals_jax(log_f, q, pts, obs, mask, R0, t0, basis, pp):
    """One star's residuals (V, N, 2) as a function of log f and its pose parameters (V, 6)."""
    R, t = _star_poses(q, R0, t0, basis, jnp)
    return _project_star(jnp.exp(log_f), pp, pts, obs, mask, R, t, jnp)[1]


def _soft_l1(r2, c):
    """scipy's soft-L1 loss of squared residuals r2 at scale c: 2 c^2 (sqrt(1 + r2 / c^2) - 1)."""
    return 2.0 * c * c * (jnp.sqrt(1.0 + r2 / (c * c)) - 1.0)


def _star_cost(log_f, q, pts, obs, mask, R0, t0, basis, pp, c):
    r = _star_residuals_jax(log_f, q, pts, obs, mask, R0, t0, basis, pp)
    return jnp.sum(_soft_l1(jnp.sum(r * r, -1), c))


def _star_normal_equations(log_f, q, pts, obs, mask, R0, t0, basis, pp, c):
    """IRLS Gauss-Newton blocks of one star over [log f, q (V*6)]: (H (1+6V, 1+6V), g, cost).

    Soft-L1 as iteratively reweighted least squares: each observation (2 residuals) gets the
    weight rho'(|r|^2) = 1 / sqrt(1 + |r|^2 / c^2).
    """
    r = _star_residuals_jax(log_f, q, pts, obs, mask, R0, t0, basis, pp)  # (V, N, 2)
    d_f, d_q = jax.jacfwd(_star_residuals_jax, argnums=(0, 1))(log_f, q, pts, obs, mask, R0, t0,
                                                               basis, pp)
    J = jnp.concatenate([d_f.reshape(-1, 1), d_q.reshape(r.size, -1)], axis=1)  # (V N 2, 1+6V)
    r2 = jnp.sum(r * r, -1)
    w = jnp.repeat((1.0 / jnp.sqrt(1.0 + r2 / (c * c))).reshape(-1), 2)  # (V N 2,)
    Jw = J * w[:, None]
    return J.T @ Jw, Jw.T @ r.reshape(-1), jnp.sum(_soft_l1(r2, c))


_AXES = (None, 0, 0, 0, 0, 0, 0, 0, None, None)
_batched_normal_equations = jax.jit(jax.vmap(_star_normal_equations, in_axes=_AXES))
_batched_cost = jax.jit(lambda *a: jnp.sum(jax.vmap(_star_cost, in_axes=_AXES)(*a)))
_batched_residuals = jax.jit(jax.vmap(_star_residuals_jax, in_axes=_AXES[:-1]))


def _levenberg_marquardt(batch: _Batch, mask, pp, log_f, q, fix_focal: bool, log_f_bounds,
                         loss_scale: float, max_iters: int):
    """Robust LM over log f (unless fixed) and the free pose parameters of all stars.

    The normal equations have an arrow shape (f couples every star; stars are independent
    otherwise) and only ~1 + 6 V S unknowns, so they are assembled densely from per-star blocks
    computed in JAX (float64, exact forward-mode Jacobians through the closed-form depths) and
    solved with numpy. Returns (log_f, q).
    """
    S, V, _ = batch.mask.shape
    free = batch.free.reshape(S, V * 6)
    n_f = 0 if fix_focal else 1
    offsets = n_f + np.r_[0, np.cumsum(free.sum(1))[:-1]]
    n_x = n_f + int(free.sum())
    consts = [jnp.asarray(a, jnp.float64) for a in (batch.pts, batch.obs, mask, batch.R0,
                                                    batch.t0, batch.basis)]
    ppj, c = jnp.asarray(pp, jnp.float64), jnp.asarray(loss_scale, jnp.float64)

    def call(fn, log_f, q):
        return fn(jnp.asarray(log_f, jnp.float64), jnp.asarray(q), *consts, ppj, c)

    def assemble(Hs, gs):
        H, g = np.zeros((n_x, n_x)), np.zeros(n_x)
        for s in range(S):
            idx = offsets[s] + np.arange(int(free[s].sum()))
            sel = np.flatnonzero(free[s]) + 1  # block column of each free parameter
            H[np.ix_(idx, idx)] += Hs[s][np.ix_(sel, sel)]
            g[idx] += gs[s][sel]
            if n_f:
                H[0, 0] += Hs[s][0, 0]
                H[0, idx] += Hs[s][0, sel]
                H[idx, 0] += Hs[s][sel, 0]
                g[0] += gs[s][0]
        return H, g

    def step(log_f, q, dx):
        q2 = q.reshape(S, V * 6).copy()
        for s in range(S):
            q2[s, free[s]] += dx[offsets[s]:offsets[s] + int(free[s].sum())]
        lf = log_f if not n_f else float(np.clip(log_f + dx[0], *log_f_bounds))
        return lf, q2.reshape(q.shape)

    lam = LM_LAMBDA0
    for _ in range(max_iters):
        Hs, gs, costs = (np.asarray(a) for a in call(_batched_normal_equations, log_f, q))
        cost = float(costs.sum())
        H, g = assemble(Hs, gs)
        diag = np.maximum(np.diag(H), 1e-12)
        improved = False
        while lam < LM_LAMBDA_MAX:
            dx = np.linalg.solve(H + lam * np.diag(diag), -g)
            lf2, q2 = step(log_f, q, dx)
            new = float(call(_batched_cost, lf2, q2))
            if np.isfinite(new) and new < cost:
                improved = True
                break
            lam *= 4.0
        if not improved:
            break
        log_f, q, lam = lf2, q2, max(lam / 3.0, 1e-9)
        if cost - new < BA_FTOL * cost or np.max(np.abs(dx)) < BA_FTOL:
            break
    return log_f, q


def bundle_adjust_stars(stars: Sequence[Star], focal0: float, width: int, height: int, *,
                        fix_focal: bool = False, loss_scale: float = REFINE_LOSS_SCALE_PX,
                        outlier_px: float = BA_OUTLIER_PX, max_iters: int = BA_MAX_ITERS,
                        focal_range_w: tuple[float, float] = FOCAL_RANGE_W) -> BundleResult:
    """Bundle adjustment of f (unless fixed) and every star's view poses on reprojection errors.

    Point depths are eliminated in closed form (variable projection, :func:`_project_star`), so
    the solver sees 1 + ~6 V parameters per star. Robust soft-L1 loss (scale loss_scale px);
    after a first solve, observations with a residual above outlier_px are dropped (the
    closed-form depths are not robust) and the problem is solved again from there.
    """
    pp = principal_point(width, height)
    batch, kept = _make_batch(stars, intrinsics(focal0, width, height))
    bounds = (math.log(focal_range_w[0] * width), math.log(focal_range_w[1] * width))
    log_f = float(np.clip(math.log(focal0), *bounds))
    q = np.zeros(batch.free.shape)
    mask = batch.mask
    with jax.enable_x64(True):  # float64: residual precision far below the 0.2 px flow noise
        for trim in (False, True):
            if trim:  # drop gross outliers of the first solve, then solve again from there
                r = np.asarray(_batched_residuals(
                    jnp.asarray(log_f, jnp.float64), jnp.asarray(q), jnp.asarray(batch.pts),
                    jnp.asarray(batch.obs), jnp.asarray(mask), jnp.asarray(batch.R0),
                    jnp.asarray(batch.t0), jnp.asarray(batch.basis), jnp.asarray(pp, jnp.float64)))
                mask = mask & (np.linalg.norm(r, axis=-1) < outlier_px)
            log_f, q = _levenberg_marquardt(batch, mask, pp, log_f, q, fix_focal, bounds,
                                            loss_scale, max_iters)
    f = focal0 if fix_focal else math.exp(log_f)
    rots, trans, rhos, sq = [], [], [], 0.0
    for s, k in enumerate(kept):
        v_n, n_n = stars[k].obs.shape[:2]
        R, t = _star_poses(q[s], batch.R0[s], batch.t0[s], batch.basis[s])
        rho, r = _project_star(f, pp, batch.pts[s], batch.obs[s], mask[s], R, t)
        sq += float((r ** 2).sum())
        rots.append(R[:v_n])
        trans.append(t[:v_n])
        rhos.append(rho[:n_n])
    n_obs = int(mask.sum())
    return BundleResult(f, tuple(kept), rots, trans, rhos, math.sqrt(sq / max(n_obs, 1) / 2), n_obs)


# --- focal estimation ------------------------------------------------------------------------


@dataclass(frozen=True)
class FocalEstimate:
    """Result of :func:`estimate_focal` (focal in pixels at the frames' resolution)."""

    focal: float  # bundle-adjusted; == focal_mc when refine=False
    focal_mc: float  # robust Mendonca-Cipolla estimate (the bundle adjustment's start)
    width: int
    height: int
    pairs: tuple[tuple[int, int], ...]  # pairs used
    per_pair_focal: np.ndarray  # (P,) each used pair's own Mendonca-Cipolla argmin (diagnostic)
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
        """{(ref, view): (4, 4) T_view_ref with unit translation} from the bundle adjustment."""
        out = {}
        if self.bundle is None:
            return out
        for k, R, t in zip(self.bundle.star_index, self.bundle.rotations, self.bundle.translations):
            star = self.stars[k]
            for v, j in enumerate(star.views):
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = R[v], t[v] / np.linalg.norm(t[v])
                out[(star.ref, j)] = T
    
        return out


def focal_from_stars(stars: Sequence[Star], width: int, height: int, *, refine: bool = True,
                     ) -> tuple[float, float, np.ndarray, BundleResult | None]:
    """Focal of one camera from stars: Mendonca-Cipolla on every pair's F, then (refine) the
    star bundle adjustment from there. Returns (focal, focal_mc, per-pair MC argmin, bundle)."""
    if not stars:
        raise InputError("focal estimation: no usable frame pairs")
    Fs = np.concatenate([s.Fs for s in stars])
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
    :func:`auto_pairs`. Pairs sharing a first index form a star (multi-view tracks). Pairs without
    parallax or inliers are rejected (reasons in the result); InputError when none is left.
    """
    if len(frames) < 2:
        raise InputError(f"frames: need at least 2 images to estimate a focal length, got {len(frames)}")
    height, width = np.asarray(frames[0]).shape[:2]
    pairs = auto_pairs(len(frames)) if pairs is None else [tuple(map(int, p)) for p in pairs]
    dis = flowmod.make_dis(preset)
    observations, rejected = {}, {}
    for i, j in pairs:
        if not (0 <= i < len(frames) and 0 <= j < len(frames)) or i == j:
            raise InputError(f"pairs: ({i}, {j}) is not a pair of distinct indices below {len(frames)}")
        try:
            geo = pair_geometry(frames[i], frames[j], (i, j), preset=preset, dis=dis)
        except InputError as err:  # too few confident correspondences / RANSAC failure
            rejected[(i, j)] = str(err)
            continue
        why = pair_rejection(geo, width, min_median_flow_640)
        if why is not None:
            rejected[(i, j)] = why
            continue
        # keep only the grid observations: the dense flows of ~100 pairs would not fit in memory
        observations[(i, j)] = (*pair_observations(geo), geo.fundamental.F)
    if not observations:
        detail = "; ".join(f"{p}: {r}" for p, r in list(rejected.items())[:4])
        raise InputError(f"estimate_focal: no frame pair has enough parallax and inliers ({detail})")
    stars = build_stars(observations, max_points_per_star, seed)
    f, f_mc, per_pair, ba = focal_from_stars(stars, width, height, refine=refine)
    used = tuple(p for p in sorted(observations))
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


def relative_pose(pts0: np.ndarray, pts1: np.ndarray, K: np.ndarray, *, refine: bool = True,
                  seed: int = epipolar.RNG_SEED) -> tuple[np.ndarray, np.ndarray]:
    """Relative pose of view 1 w.r.t. view 0 from (N, 2) pixel correspondences and a shared K.

    Returns (T_10 (4, 4) with unit translation, inliers (N,) bool). refine: robust Sampson
    least squares of (R, t) on the inliers after recoverPose.
    """
    K = np.asarray(K, np.float64)
    R, t, inl = _essential_pose(pts0, pts1, K, seed)
    if refine and inl.sum() >= 8:
        ref = refine_focal_and_poses([(pts0[inl], pts1[inl])], float(K[0, 0]), 1, 1, R[None],
                                     t[None], K=K)
        R, t = ref.rotations[0], ref.translations[0]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T, inl


# --- dense triangulation (pure JAX) ----------------------------------------------------------


def triangulate_flow(flow: Float[Array, "H W 2"], K0: Float[Array, "3 3"], K1: Float[Array, "3 3"],
                     T_10: Float[Array, "4 4"]
                     ) -> tuple[Float[Array, "H W"], Float[Array, "H W"], Bool[Array, "H W"]]:
    """Triangulate every flow correspondence along the ray of view 0.

    Returns (depth0 (H, W) camera-0 z, triangulation angle (H, W) radians, in_front (H, W):
    positive depth in both views). Solves the two projection equations of view 1 for the depth d
    of X = d K0^-1 p0 in linear least squares: d (a_x - x1 a_z) = x1 t_z - t_x (and y), with
    a = R K0^-1 p0 and (x1, y1) the normalised coordinates of p0 + flow in view 1.
    """
    h, w = flow.shape[:2]
    uv0 = pixel_grid(h, w, flow.dtype)
    ray0 = backproject(uv0, jnp.ones((h, w), flow.dtype), K0)  # (H, W, 3), z = 1
    n1 = backproject(uv0 + flow, jnp.ones((h, w), flow.dtype), K1)  # (H, W, 3) (x1, y1, 1)
    R, t = T_10[:3, :3], T_10[:3, 3]
    a = jnp.einsum("ij,hwj->hwi", R, ray0)  # (H, W, 3) ray direction in view 1
    A = jnp.stack([a[..., 0] - n1[..., 0] * a[..., 2], a[..., 1] - n1[..., 1] * a[..., 2]], -1)
    B = jnp.stack([n1[..., 0] * t[2] - t[0], n1[..., 1] * t[2] - t[1]], -1)
    den = jnp.sum(A * A, axis=-1)
    depth = jnp.sum(A * B, axis=-1) / jnp.maximum(den, 1e-20)  # (H, W)
    X1 = depth[..., None] * a + t  # (H, W, 3) point in view 1
    cos = jnp.sum(a * X1, -1) / jnp.maximum(
        jnp.linalg.norm(a, axis=-1) * jnp.linalg.norm(X1, axis=-1), 1e-20)
    angle = jnp.arccos(jnp.clip(cos, -1.0, 1.0))
    in_front = (depth > 0) & (X1[..., 2] > 0)
    return depth, angle, in_front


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
    sampson: np.ndarray  # (H, W) float32 Sampson distance (px^2) to F


def initialize_two_view(rgb0: np.ndarray, rgb1: np.ndarray, K: np.ndarray | None = None, *,
                        focal: float | None = None, preset: str = flowmod.DEFAULT_PRESET,
                        scale: Literal["median_depth", "unit_baseline"] = "median_depth",
                        seed: int = epipolar.RNG_SEED, check_parallax: bool = True) -> TwoViewResult:
    """Pose, pseudo-depth D~ and confidence W of frame 0 from frames 0 and 1.

    K: known intrinsics; else ``focal`` (px, principal point at the centre), else the focal is
    self-calibrated from this single pair (weak: prefer :func:`estimate_focal` over many pairs,
    as :func:`initialize_from_video` does). Raises InputError when the pair has no parallax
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
    T, _ = relative_pose(pts0, pts1, K, seed=seed)
    depth, conf, sampson = _dense_depth(jnp.asarray(geo.flow.flow), jnp.asarray(geo.flow.confidence),
                                        jnp.asarray(K, jnp.float32), jnp.asarray(T, jnp.float32),
                                        jnp.asarray(geo.fundamental.F, jnp.float32))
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
