"""Epipolar geometry: RANSAC fundamental matrices from flow, Sampson distances (paper Eq. 6).

Two halves:

* host side (numpy / OpenCV): :func:`sample_correspondences` picks a regular grid of confident
  flow correspondences and :func:`estimate_fundamental` fits F to them with OpenCV's USAC
  (MAGSAC++ by default) under a fixed RNG seed, so runs are reproducible. The calibrated side
  of a pair sits here too, shared by the two-view start and the bundle adjustment: the camera
  model of the self-calibration (:func:`intrinsics`: square pixels, zero skew, principal point at
  the centre), F of a pose (:func:`fundamental_from_pose`), a float64 signed Sampson residual
  for least squares (:func:`signed_sampson`) and the 5-point pose (:func:`essential_pose`);
* JAX side (pure, jit-compatible, differentiable): :func:`sampson_distance` for point lists and
  :func:`sampson_map` for a whole flow field. ``sampson_distance_reference`` is the slow,
  obvious per-point loop the tests compare against.

Convention: F maps points of image 1 to epipolar lines of image 2, ``x2^T F x1 = 0`` for
homogeneous pixel coordinates ``x = (u, v, 1)`` (OpenCV's ``findFundamentalMat(pts1, pts2)``).

Sampson distance (first-order geometric error, in squared pixels, the same quantity as
``cv2.sampsonDistance``)::

    d(x1, x2) = (x2^T F x1)^2 / ((F x1)_0^2 + (F x1)_1^2 + (F^T x2)_0^2 + (F^T x2)_1^2)

A flow vector whose d >= e_th is inconsistent with the dominant (camera) motion: dynamic in the
global mask of Eq. 6. ``sqrt(d)`` is the distance in pixels, for thresholds stated in pixels.
"""

from __future__ import annotations

import hashlib
import threading
from dataclasses import dataclass

import cv2
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from rosejax.core.constants import REFERENCE_WIDTH
from rosejax.errors import InputError

#: grid step (px at REFERENCE_WIDTH wide) between sampled correspondences, scaled with the
#: width: ~4800 points, plenty for RANSAC and cheap for the 1D focal search. Fixed: a sampling
#: density that serves every scene (a denser grid only costs time)
GRID_STEP: int = 4
#: most correspondences handed to RANSAC (a random subset is taken beyond this, fixed seed).
#: Fixed: a cap on RANSAC's time; F does not get better beyond a few thousand points
MAX_POINTS: int = 6000
#: fewest correspondences for a meaningful fit (8-point minimum plus a margin for outliers).
#: Fixed: a property of the model, not of the scene
MIN_POINTS: int = 32
#: RANSAC inlier threshold in pixels (point-to-epipolar-line); DIS MEDIUM is accurate to ~0.2 px
#: on static texture, so 1 px keeps the static scene and rejects most moving pixels. Fixed: a
#: property of DIS's error, not of the scene
RANSAC_THRESHOLD_PX: float = 1.0
#: RANSAC's confidence of having drawn an all-inlier sample. Fixed: the usual 99.9 %, which makes
#: a missed model far rarer than a bad flow
RANSAC_CONFIDENCE: float = 0.999
#: most RANSAC iterations. Fixed: bounds the time of a hopeless pair (few inliers); a usable pair
#: stops far earlier on the confidence
RANSAC_MAX_ITERS: int = 2000
#: USAC variant (OpenCV 4.5+): MAGSAC++ scoring is least sensitive to the threshold. Fixed: the
#: most robust choice on every scene tried
DEFAULT_METHOD: int = cv2.USAC_MAGSAC
#: fixed seed for cv2.setRNGSeed (and numpy subsampling): reproducible masks and focals. Fixed:
#: reproducibility, not a tuning
RNG_SEED: int = 0
#: guards the Sampson denominator against 0 (exactly degenerate F or points at the epipole).
#: Fixed: a numerical guard, far below any real denominator
SAMPSON_EPS: float = 1e-12


@dataclass(frozen=True)
class FundamentalResult:
    """RANSAC fit of F on N flow correspondences (pixel coordinates, image 0 -> image 1)."""

    F: np.ndarray  # (3, 3) float64, x1^T F x0 = 0, unit Frobenius norm
    pts0: np.ndarray  # (N, 2) float64 (u, v) in image 0
    pts1: np.ndarray  # (N, 2) float64 (u, v) in image 1
    inliers: np.ndarray  # (N,) bool RANSAC inliers
    weights: np.ndarray  # (N,) float64 flow confidence of each correspondence

    @property
    def inlier_ratio(self) -> float:
        return float(self.inliers.mean()) if self.inliers.size else 0.0


# --- host side: correspondences and RANSAC ---------------------------------------------------


def grid_step(width: int) -> int:
    """Grid step for an image ``width`` pixels wide (GRID_STEP at REFERENCE_WIDTH, at least 2)."""
    return max(2, int(round(GRID_STEP * width / REFERENCE_WIDTH)))


def sample_correspondences(flow: np.ndarray, confidence: np.ndarray | None = None, *,
                           step: int | None = None, min_confidence: float = 0.0,
                           max_points: int = MAX_POINTS, seed: int = RNG_SEED,
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Grid-subsample flow correspondences.

    flow (H, W, 2); confidence (H, W) in [0, 1] or None (all 1). Keeps grid pixels whose
    confidence is > min_confidence (a grid keeps the points spread over the image, which
    conditions F far better than the densest texture would). Returns pts0 (N, 2), pts1 (N, 2)
    float64 and their confidences (N,).
    """
    h, w = flow.shape[:2]
    step = grid_step(w) if step is None else int(step)
    off = step // 2
    v, u = np.mgrid[off:h:step, off:w:step]
    v, u = v.ravel(), u.ravel()
    conf = np.ones(v.shape) if confidence is None else np.asarray(confidence, np.float64)[v, u]
    keep = conf > min_confidence
    v, u, conf = v[keep], u[keep], conf[keep]
    if v.size > max_points:
        sel = np.sort(np.random.default_rng(seed).choice(v.size, max_points, replace=False))
        v, u, conf = v[sel], u[sel], conf[sel]
    pts0 = np.stack([u, v], axis=-1).astype(np.float64)
    pts1 = pts0 + flow[v, u].astype(np.float64)
    return pts0, pts1, conf


def fit_fundamental(pts0: np.ndarray, pts1: np.ndarray, *, method: int = DEFAULT_METHOD,
                    threshold: float = RANSAC_THRESHOLD_PX, confidence: float = RANSAC_CONFIDENCE,
                    max_iters: int = RANSAC_MAX_ITERS, seed: int = RNG_SEED,
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Robust F from (N, 2) point pairs -> (F (3, 3) unit-norm, inliers (N,) bool).

    Raises InputError when there are too few points or RANSAC finds no model (e.g. no motion).
    """
    if len(pts0) < MIN_POINTS:
        raise InputError(f"correspondences: need at least {MIN_POINTS} for a fundamental matrix, "
                         f"got {len(pts0)}")
    # OpenCV's RANSAC draws from its global RNG: seed it so that F (and every mask derived from
    # it) is reproducible run to run
    cv2.setRNGSeed(seed)
    try:
        F, mask = cv2.findFundamentalMat(pts0.astype(np.float64), pts1.astype(np.float64), method,
                                         threshold, confidence, max_iters)
    except cv2.error:  # USAC asserts (`!model.empty()`) on some degenerate sets instead of returning None
        F = None
    if F is None or F.shape != (3, 3):
        raise InputError("fundamental matrix: RANSAC found no model (no camera motion, or too "
                         "few consistent correspondences)")
    F = F / np.linalg.norm(F)
    return F, mask.ravel().astype(bool)


class FundamentalMemo:
    """:func:`fit_fundamental` remembered by its exact inputs (the point pairs' bytes and the
    settings), failures included: a pure cache, so a hit returns what the fit would. The mask
    rounds fit F again to the flows of the same frame pairs (the images do not change between
    rounds): about 13 ms a frame per pass. Bounded: the oldest entries go first beyond
    ``max_entries`` (about 200 bytes each). Thread-safe (the rounds' worker thread fits too); a
    fit runs outside the lock."""

    def __init__(self, max_entries: int = 1 << 16):
        self.max_entries = int(max_entries)
        self._fits: dict[bytes, tuple[np.ndarray, np.ndarray] | str] = {}
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    def fit(self, pts0: np.ndarray, pts1: np.ndarray, *, method: int = DEFAULT_METHOD,
            threshold: float = RANSAC_THRESHOLD_PX, seed: int = RNG_SEED) -> tuple[np.ndarray, np.ndarray]:
        """fit_fundamental(pts0, pts1, ...) -> (F, inliers), from memory when these exact inputs
        were fitted before (copies: a caller may change them)."""
        p0, p1 = np.ascontiguousarray(pts0, np.float64), np.ascontiguousarray(pts1, np.float64)
        key = hashlib.blake2b(p0.tobytes() + p1.tobytes() + repr((p0.shape, method, float(threshold), seed)).encode(),
                              digest_size=20).digest()
        with self._lock:
            got = self._fits.get(key)
            self.hits += got is not None
        if got is None:
            try:
                got = fit_fundamental(p0, p1, method=method, threshold=threshold, seed=seed)
            except InputError as err:
                got = str(err)
            with self._lock:
                self.misses += 1
                self._fits[key] = got
                while len(self._fits) > self.max_entries:
                    self._fits.pop(next(iter(self._fits)))
        if isinstance(got, str):
            raise InputError(got)
        return got[0].copy(), got[1].copy()


def estimate_fundamental(flow: np.ndarray, confidence: np.ndarray | None = None, *,
                         step: int | None = None, min_confidence: float = 0.0,
                         max_points: int = MAX_POINTS, method: int = DEFAULT_METHOD,
                         threshold: float = RANSAC_THRESHOLD_PX, seed: int = RNG_SEED,
                         memo: FundamentalMemo | None = None) -> FundamentalResult:
    """F of the dominant motion of a flow field: grid-sampled confident correspondences + USAC
    (through ``memo`` when given)."""
    pts0, pts1, w = sample_correspondences(flow, confidence, step=step,
                                           min_confidence=min_confidence, max_points=max_points,
                                           seed=seed)
    fit = fit_fundamental if memo is None else memo.fit
    F, inl = fit(pts0, pts1, method=method, threshold=threshold, seed=seed)
    return FundamentalResult(F, pts0, pts1, inl, w)


# --- host side: the calibrated pair -----------------------------------------------------------


def principal_point(width: int, height: int) -> tuple[float, float]:
    """Image centre in the pixel-centre convention: ((W - 1) / 2, (H - 1) / 2)."""
    return (width - 1) / 2.0, (height - 1) / 2.0


def intrinsics(focal: float, width: int, height: int) -> np.ndarray:
    """(3, 3) K with square pixels, zero skew and the principal point at the image centre."""
    cx, cy = principal_point(width, height)
    return np.array([[focal, 0.0, cx], [0.0, focal, cy], [0.0, 0.0, 1.0]])


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def fundamental_from_pose(K0: np.ndarray, K1: np.ndarray, R: np.ndarray, t: np.ndarray
                          ) -> np.ndarray:
    """F with x1^T F x0 = 0 for x1 = K1 (R X + t), x0 = K0 X: K1^-T [t]x R K0^-1."""
    return np.linalg.inv(K1).T @ _skew(t) @ R @ np.linalg.inv(K0)


def signed_sampson(F: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """Signed Sampson residual (px) of (N, 3) homogeneous points: x1^T F x0 / sqrt(den).

    numpy float64 twin of :func:`sampson_distance` (sign kept for least squares): it runs inside
    scipy's host-side solvers, where float64 finite differences matter and device round trips
    would dominate.
    """
    fx0 = x0 @ F.T
    ftx1 = x1 @ F
    num = np.sum(x1 * fx0, axis=1)
    den = fx0[:, 0] ** 2 + fx0[:, 1] ** 2 + ftx1[:, 0] ** 2 + ftx1[:, 1] ** 2
    return num / np.sqrt(np.maximum(den, SAMPSON_EPS))


def essential_pose(pts0: np.ndarray, pts1: np.ndarray, K: np.ndarray,
                   seed: int = RNG_SEED) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """5-point E (USAC) + cheirality: (R (3, 3), unit t (3,), inliers (N,) bool), x1 = R x0 + t."""
    cv2.setRNGSeed(seed)
    E, mask = cv2.findEssentialMat(pts0, pts1, K, cv2.USAC_MAGSAC, RANSAC_CONFIDENCE,
                                   RANSAC_THRESHOLD_PX)
    if E is None or E.shape != (3, 3):
        raise InputError("relative pose: no essential matrix found (no parallax?)")
    _, R, t, mask_pose = cv2.recoverPose(E, pts0, pts1, K, mask=mask.copy())
    return R, t.ravel() / np.linalg.norm(t), mask_pose.ravel() > 0


# --- JAX side: Sampson distance --------------------------------------------------------------


def _sampson_components(F: Float[Array, "3 3"], u1, v1, u2, v2):
    """Squared-pixel Sampson distance of (u1, v1) -> (u2, v2) (any equal shapes), written out per
    component: stacking homogeneous vectors makes XLA's CPU code several times slower on a dense
    image."""
    l0 = F[0, 0] * u1 + F[0, 1] * v1 + F[0, 2]  # F x1: the epipolar line of x1 in image 2
    l1 = F[1, 0] * u1 + F[1, 1] * v1 + F[1, 2]
    l2 = F[2, 0] * u1 + F[2, 1] * v1 + F[2, 2]
    m0 = F[0, 0] * u2 + F[1, 0] * v2 + F[2, 0]  # F^T x2: the epipolar line of x2 in image 1
    m1 = F[0, 1] * u2 + F[1, 1] * v2 + F[2, 1]
    num = jnp.square(u2 * l0 + v2 * l1 + l2)
    den = jnp.square(l0) + jnp.square(l1) + jnp.square(m0) + jnp.square(m1)
    return num / jnp.maximum(den, SAMPSON_EPS)


def sampson_distance(F: Float[Array, "3 3"], pts1: Float[Array, "... 2"],
                     pts2: Float[Array, "... 2"]) -> Float[Array, "..."]:
    """Squared-pixel Sampson distance of correspondences pts1 -> pts2 to F (x2^T F x1 = 0).

    Pure and jit-compatible; any leading batch shape. Scale-invariant in F.
    """
    return _sampson_components(F, pts1[..., 0], pts1[..., 1], pts2[..., 0], pts2[..., 1])


def sampson_map(F: Float[Array, "3 3"], flow: Float[Array, "H W 2"]) -> Float[Array, "H W"]:
    """Dense Sampson distance (px^2) of every flow vector: pixel p -> p + flow[p]."""
    h, w = flow.shape[:2]
    v, u = jnp.meshgrid(jnp.arange(h, dtype=flow.dtype), jnp.arange(w, dtype=flow.dtype),
                        indexing="ij")
    return _sampson_components(F, u, v, u + flow[..., 0], v + flow[..., 1])


def sampson_distance_reference(F: np.ndarray, pts1: np.ndarray, pts2: np.ndarray) -> np.ndarray:
    """Slow, obvious numpy reference of :func:`sampson_distance` for (N, 2) point lists."""
    F = np.asarray(F, np.float64)
    out = np.empty(len(pts1))
    for k, (p, q) in enumerate(zip(np.asarray(pts1, np.float64), np.asarray(pts2, np.float64))):
        x1 = np.array([p[0], p[1], 1.0])
        x2 = np.array([q[0], q[1], 1.0])
        line2 = F @ x1  # epipolar line of x1 in image 2
        line1 = F.T @ x2  # epipolar line of x2 in image 1
        algebraic = x2 @ F @ x1
        out[k] = algebraic ** 2 / (line2[0] ** 2 + line2[1] ** 2 + line1[0] ** 2 + line1[1] ** 2)
    return out
