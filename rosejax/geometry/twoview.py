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
from typing import Literal, Sequence

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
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


def _rodrigues(r: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) -> rotation matrix (3, 3)."""
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        return np.eye(3) + _skew(r)
    k = _skew(r / theta)
    return np.eye(3) + math.sin(theta) * k + (1.0 - math.cos(theta)) * (k @ k)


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


# --- focal estimation ------------------------------------------------------------------------


@dataclass(frozen=True)
class FocalEstimate:
    """Result of :func:`estimate_focal` (focal in pixels at the frames' resolution)."""

    focal: float  # refined (joint Sampson least squares); == focal_mc when refine=False
    focal_mc: float  # robust Mendonca-Cipolla estimate (the refinement's start)
    width: int
    height: int
    pairs: tuple[tuple[int, int], ...]  # pairs used
    per_pair_focal: np.ndarray  # (P,) each used pair's own Mendonca-Cipolla argmin (diagnostic)
    rejected: dict = field(default_factory=dict)  # pair -> reason
    rms_px: float = float("nan")  # final RMS Sampson residual (px) of the refinement
    rotations: np.ndarray | None = None  # (P, 3, 3) refined relative rotations of the used pairs
    translations: np.ndarray | None = None  # (P, 3) unit translations

    @property
    def K(self) -> np.ndarray:
        return intrinsics(self.focal, self.width, self.height)


def _initial_poses(corrs, focal: float, width: int, height: int):
    """Relative pose of each pair at focal (5-point + recoverPose): (P, 3, 3), (P, 3)."""
    K = intrinsics(focal, width, height)
    rots, ts = [], []
    for a, b in corrs:
        R, t, _ = _essential_pose(a, b, K)
        rots.append(R)
        ts.append(t)
    return np.stack(rots), np.stack(ts)


def focal_from_correspondences(corrs: Sequence[tuple[np.ndarray, np.ndarray]],
                               Fs: np.ndarray | None, width: int, height: int, *,
                               refine: bool = True, seed: int = epipolar.RNG_SEED,
                               ) -> tuple[float, float, np.ndarray, RefineResult | None]:
    """Focal from P pairs of inlier correspondences ((N_p, 2), (N_p, 2)) and their F (P, 3, 3).

    Fs None: fitted here (USAC on the given points). Returns (focal, focal_mc, per-pair MC
    argmin, refinement result or None).
    """
    if Fs is None:
        Fs = np.stack([epipolar.fit_fundamental(a, b, seed=seed)[0] for a, b in corrs])
    f_mc, per_pair = focal_from_fundamentals(Fs, width, height)
    if not refine:
        return f_mc, f_mc, per_pair, None
    rng = np.random.default_rng(seed)
    sub = []
    for a, b in corrs:
        idx = rng.choice(len(a), min(len(a), REFINE_POINTS_PER_PAIR), replace=False)
        sub.append((a[idx], b[idx]))
    rots, ts = _initial_poses(sub, f_mc, width, height)
    ref = refine_focal_and_poses(sub, f_mc, width, height, rots, ts)
    return ref.focal, f_mc, per_pair, ref


def estimate_focal(frames: Sequence[np.ndarray], pairs: Sequence[tuple[int, int]] | None = None, *,
                   preset: str = flowmod.DEFAULT_PRESET, refine: bool = True,
                   min_median_flow_640: float = MIN_MEDIAN_FLOW_640,
                   seed: int = epipolar.RNG_SEED) -> FocalEstimate:
    """Self-calibrate one focal length (px) from frame pairs of a video.

    frames: RGB (H, W, 3) uint8 images (same size); pairs: (i, j) indices into frames, default
    :func:`auto_pairs`. Pairs without parallax / inliers are rejected (reasons in the result);
    raises InputError when none is left.
    """
    if len(frames) < 2:
        raise InputError(f"frames: need at least 2 images to estimate a focal length, got {len(frames)}")
    height, width = np.asarray(frames[0]).shape[:2]
    pairs = auto_pairs(len(frames)) if pairs is None else [tuple(map(int, p)) for p in pairs]
    dis = flowmod.make_dis(preset)
    used, corrs, Fs, rejected = [], [], [], {}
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
        used.append((i, j))
        corrs.append(geo.inlier_pts)
        Fs.append(geo.fundamental.F)
    if not used:
        detail = "; ".join(f"{p}: {r}" for p, r in list(rejected.items())[:4])
        raise InputError(f"estimate_focal: no frame pair has enough parallax and inliers ({detail})")
    f, f_mc, per_pair, ref = focal_from_correspondences(corrs, np.stack(Fs), width, height,
                                                        refine=refine, seed=seed)
    return FocalEstimate(f, f_mc, width, height, tuple(used), per_pair, rejected,
                         ref.rms_px if ref else float("nan"),
                         ref.rotations if ref else None, ref.translations if ref else None)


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
            focal, *_ = focal_from_correspondences([(pts0, pts1)], geo.fundamental.F[None],
                                                   width, height, seed=seed)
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
