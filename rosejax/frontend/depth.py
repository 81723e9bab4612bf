"""Host-side front end of the SLAM loop: optical flow, the pose guess, keyframe decisions and
the keyframe pseudo-depth.

These run on the host (numpy / OpenCV), outside the jitted ``slam_step``, because they are
OpenCV calls (DIS flow, RANSAC PnP) with data-dependent control flow and no JAX equivalent;
their results enter the step as plain arrays.

Pose guess: flow from the reference keyframe to the frame gives 2D-2D matches; the keyframe's
pseudo-depth lifts them to 3D, and PnP with RANSAC gives the frame's pose relative to the
keyframe. The photometric tracking of the step then refines it against the map; when PnP fails
(too few inliers), the constant-velocity guess is used and the log says so.

Keyframe pseudo-depth D~ (a small inverse-depth filter, ``fuse_keyframe_depth``): the previous
keyframe's depth is carried into the new keyframe along the backward flow and transformed by the
tracked relative pose, then fused in inverse depth with the inverse depth triangulated from that
flow, each weighted by an information that depends on the baseline across the pixel's ray and
the forward-backward check, not on the measured depth. The carried weight is capped
(DEPTH_CARRY_CAP: on TUM teddy one keyframe pair's triangulation weighs 25-140, median) so that older
evidence does not freeze the estimate; it mostly fills the pixels the new pair cannot triangulate.

Wide-baseline depth (``wide_baseline_depth``, used before the final refinement at the final
poses): neighbouring keyframes are a few cm apart, so a far background's parallax between them
is within the flow noise, and a weight taken from the triangulated point's own angle favours the
pixels that the noise made nearer. A keyframe is triangulated again against the keyframe with the
longest baseline within WIDE_MAX_ROTATION_DEG, on DIS flow computed after the rotation is removed
(``derotated_flow``), with an information that depends on the baseline, not on the measured
depth (``triangulate_inverse_depth``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import jax.numpy as jnp
import numpy as np

from rosejax.geometry import epipolar
from rosejax.frontend import flow as flowmod
from rosejax.geometry.epipolar import fundamental_from_pose
from rosejax.init.triangulate import ANGLE_REF_DEG, triangulate_flow, triangulate_inverse_flow
from rosejax.geometry.warp import backproject
from rosejax.core.lie import rotation_angle_deg

#: grid stride (px) of the PnP correspondences (at 320x240: ~4800 candidates). Fixed: RANSAC
#: needs hundreds, not thousands; it sets cost, not the answer
PNP_STRIDE: int = 4
#: RANSAC reprojection threshold of PnP (px at the working resolution) and its iterations. Fixed:
#: set by DIS's sub-pixel flow error, a property of the flow, not of the scene
PNP_THRESHOLD_PX: float = 1.0
PNP_RANSAC_ITERS: int = 100
#: fewest PnP inliers for a pose guess to count (else: constant velocity, logged). Fixed: a margin
#: over the minimal 6-point set against a chance consensus, not a property of a sequence
PNP_MIN_INLIERS: int = 60
#: keyframe depth weight at which a pixel is used for PnP / seeding (in units of one
#: triangulation at ANGLE_REF: a statement about the estimate's precision, not a scene threshold)
DEPTH_MIN_WEIGHT: float = 0.3
#: cap on the weight carried from the previous keyframe (in units of one triangulation with
#: ANGLE_REF parallax at the keyframe's median depth), and the weight of a depth prior
DEPTH_CARRY_CAP: float = 2.0
#: triangulated and carried inverse depths further apart than this many standard deviations (flow
#: noise in ANGLE_REF units, ~10 x DIS's ~0.1 deg: 0.3 is ~3 sigma of the real noise) are not averaged
FUSE_CLASH_SIGMA: float = 0.3
#: plausible depths as multiples of the keyframe's median depth (a gross-error gate relative to the
#: gauge, so it holds for any scene scale)
DEPTH_RANGE: tuple[float, float] = (0.2, 8.0)
#: the wide-baseline partner of a keyframe: the other keyframe with the longest baseline whose
#: rotation to it is at most WIDE_MAX_ROTATION_DEG (de-rotated DIS flow held up to ~13 deg on TUM
#: teddy and failed at 18 deg), if that baseline is at least WIDE_MIN_GAIN x the nearest one's
WIDE_MAX_ROTATION_DEG: float = 15.0
WIDE_MIN_GAIN: float = 2.0
#: ... and its correspondences further than this (px, Sampson) from their epipolar line are dropped
WIDE_EPIPOLAR_PX: float = 2.0
#: ... and the triangulation weight at which a wide-baseline depth counts (one triangulation at ANGLE_REF)
WIDE_MIN_WEIGHT: float = 1.0
#: forward-backward threshold (px) of the triangulation confidence (as in the initialisation; DIS's
#: error, not the scene's)
TRI_FB_THRESHOLD_PX: float = 2.0


@dataclass(frozen=True)
class PoseGuess:
    T_rt: np.ndarray  # (4, 4) reference-keyframe camera -> frame camera
    inliers: int
    ok: bool


def _lift(depth: np.ndarray, uu: np.ndarray, vv: np.ndarray, K: np.ndarray) -> np.ndarray:
    z = depth[vv, uu]
    return np.stack([(uu - K[0, 2]) / K[0, 0] * z, (vv - K[1, 2]) / K[1, 1] * z, z], -1)


def _pose(rvec, tvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = np.asarray(tvec).reshape(3)
    return T


def pnp_guess(depth: np.ndarray, weight: np.ndarray, flow: flowmod.FlowResult, K: np.ndarray,
              T_init: np.ndarray) -> PoseGuess:
    """Pose of a frame relative to its reference keyframe from keyframe->frame flow and the
    keyframe's depth (H, W) with weight (H, W). T_init: the fallback (constant velocity)."""
    usable = flow.valid & (weight >= DEPTH_MIN_WEIGHT) & (depth > 0)
    vv, uu = np.nonzero(usable[::PNP_STRIDE, ::PNP_STRIDE])
    vv, uu = vv * PNP_STRIDE, uu * PNP_STRIDE
    if len(uu) < PNP_MIN_INLIERS:
        return PoseGuess(T_init, 0, False)
    X = _lift(depth, uu, vv, K).astype(np.float64)
    x = (np.stack([uu, vv], -1) + flow.flow[vv, uu]).astype(np.float64)
    return pnp_points(X, x, K, T_init)


def pnp_points(X: np.ndarray, x: np.ndarray, K: np.ndarray, T_init: np.ndarray) -> PoseGuess:
    """Camera pose T (points' frame -> camera) from 3D points X (N, 3) seen at pixels x (N, 2):
    RANSAC PnP from T_init, then Levenberg-Marquardt on the inliers."""
    if len(X) < PNP_MIN_INLIERS:
        return PoseGuess(T_init, 0, False)
    rvec0 = cv2.Rodrigues(T_init[:3, :3])[0]
    tvec0 = T_init[:3, 3].reshape(3, 1).copy()
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        X, x, K, None, rvec=rvec0, tvec=tvec0, useExtrinsicGuess=True,
        iterationsCount=PNP_RANSAC_ITERS, reprojectionError=PNP_THRESHOLD_PX,
        flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or inl is None or len(inl) < PNP_MIN_INLIERS:
        return PoseGuess(T_init, 0 if inl is None else len(inl), False)
    idx = inl[:, 0]
    rvec, tvec = cv2.solvePnPRefineLM(X[idx], x[idx], K, None, rvec, tvec)
    T = _pose(rvec, tvec)
    if not np.all(np.isfinite(T)):
        return PoseGuess(T_init, 0, False)
    return PoseGuess(T, len(idx), True)


def median_flow(flow: flowmod.FlowResult) -> float:
    """Median flow magnitude (px) over fb-consistent pixels (inf when none is consistent)."""
    if not flow.valid.any():
        return float("inf")
    return float(np.median(np.linalg.norm(flow.flow[flow.valid], axis=-1)))


def triangulate_inverse_depth(flow_nx: np.ndarray, conf: np.ndarray, T_xn: np.ndarray, K: np.ndarray
                              ) -> tuple[np.ndarray, np.ndarray]:
    """Inverse depth (H, W) of keyframe n's pixels triangulated from the flow n -> x (H, W, 2)
    with per-pixel confidence conf (H, W) (T_xn: camera x -> camera n), and its information per
    squared inverse depth (H, W).

    The information is conf x (b_perp / ANGLE_REF)^2, b_perp the baseline across the pixel's ray:
    a point at inverse depth rho shows the parallax rho b_perp, so rho^2 x information =
    (parallax / ANGLE_REF)^2 is the usual angle weight. Unlike a weight computed from the
    triangulated point's own angle, it does not depend on the measured depth (the keyframe filter,
    ``fuse_keyframe_depth``, uses the same information through ``triangulate_inverse_flow``). The
    wide-baseline threshold below is on rho^2 x information, the relative precision (over a wide
    baseline the coverage is set by the flow checks; docs/results.md).
    """
    h, w = flow_nx.shape[:2]
    T_nx = np.linalg.inv(T_xn)  # camera n -> camera x
    Kj = jnp.asarray(K, jnp.float32)
    d_tri, _, front = triangulate_flow(jnp.asarray(flow_nx, jnp.float32), Kj, Kj, jnp.asarray(T_nx, jnp.float32))
    d_tri = np.asarray(d_tri)
    ok = np.asarray(front) & np.isfinite(d_tri) & (d_tri > 0) & (conf > 0)
    centre = T_xn[:3, 3]  # camera x's centre in n's frame
    ray = np.asarray(backproject(flowmod.pixel_grid(h, w), np.ones((h, w), np.float32), K), np.float64)
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    b_perp = np.linalg.norm(centre - (ray @ centre)[..., None] * ray, axis=-1)
    info = np.where(ok, conf * np.square(b_perp / np.deg2rad(ANGLE_REF_DEG)), 0.0)
    return np.where(ok, 1.0 / np.where(ok, d_tri, 1.0), 0.0), info


def derotated_flow(rgb_n: np.ndarray, rgb_x: np.ndarray, T_xn: np.ndarray, K: np.ndarray, *,
                   preset: str = flowmod.DEFAULT_PRESET, dis=None, static_x: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Flow n -> x (H, W, 2) and its confidence (H, W) over a wide baseline, computed after
    removing the rotation: image x is warped by the homography at infinity K R_xn^T K^-1 into n's
    orientation, so that the flow left is parallax (the far background's flow between keyframes
    20 and 36 of TUM teddy is ~90 px of rotation, beyond DIS; de-rotated it is ~13 px). The flow
    is mapped back to x's pixels. static_x: (H, W) bool, x's static pixels (a target on a mover
    gets confidence 0); so does a pixel further than WIDE_EPIPOLAR_PX from its epipolar line."""
    h, w = rgb_n.shape[:2]
    H = K @ T_xn[:3, :3].T @ np.linalg.inv(K)  # n pixel -> x pixel, for points at infinity
    warped = cv2.warpPerspective(np.ascontiguousarray(rgb_x), H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                 borderMode=cv2.BORDER_REPLICATE)
    fl = flowmod.flow_with_check(warped, rgb_n, preset=preset, dis=dis)  # x' -> n, and n -> x'
    _, conf = flowmod.fb_confidence(flowmod.fb_error(fl.flow_bw, fl.flow), TRI_FB_THRESHOLD_PX)
    grid = flowmod.pixel_grid(h, w)
    q = grid + fl.flow_bw  # n's pixels in x' (n's orientation)
    qh = np.concatenate([q, np.ones((h, w, 1), np.float32)], -1) @ H.T
    target = qh[..., :2] / np.where(np.abs(qh[..., 2:]) > 1e-9, qh[..., 2:], 1e-9)
    inside = (target[..., 0] >= 0) & (target[..., 0] <= w - 1) & (target[..., 1] >= 0) & (target[..., 1] <= h - 1)
    conf = np.where(inside & (qh[..., 2] > 0), conf, 0.0)
    # off its epipolar line (under the tracked pose): a mover, or a flow blunder; over a wide
    # baseline a mover's flow has had time to leave the line, and its triangulation weighs a lot
    T_nx = np.linalg.inv(T_xn)
    F = fundamental_from_pose(K, K, T_nx[:3, :3], T_nx[:3, 3])
    sampson = np.asarray(epipolar.sampson_map(jnp.asarray(F, jnp.float32), jnp.asarray(target - grid, jnp.float32)))
    conf = np.where(sampson <= WIDE_EPIPOLAR_PX ** 2, conf, 0.0)
    if static_x is not None:
        on_static = flowmod.sample_bilinear(static_x.astype(np.float32), target.astype(np.float32))
        conf = np.where(on_static > 0.99, conf, 0.0)
    return (target - grid).astype(np.float32), conf.astype(np.float32)


def wide_partner(w2c_n: np.ndarray, candidates: dict[int, np.ndarray], baseline_ref: float) -> int | None:
    """The keyframe (frame id in ``candidates``: id -> c2w) to triangulate keyframe n (w2c_n)
    against over a wide baseline, or None: the longest baseline, at least WIDE_MIN_GAIN x
    ``baseline_ref`` (e.g. the nearest keyframe's), within WIDE_MAX_ROTATION_DEG of rotation."""
    best, best_b = None, WIDE_MIN_GAIN * baseline_ref
    for i, c2w in candidates.items():
        T = w2c_n @ c2w
        b = float(np.linalg.norm(T[:3, 3]))
        if float(rotation_angle_deg(T[:3, :3])) <= WIDE_MAX_ROTATION_DEG and b > best_b:
            best, best_b = i, b
    return best


def wide_baseline_depth(rgb_n: np.ndarray, rgb_x: np.ndarray, T_xn: np.ndarray, K: np.ndarray, *,
                        preset: str = flowmod.DEFAULT_PRESET, dis=None, static_x: np.ndarray | None = None
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W; 0: none) and weight (H, W) of keyframe n triangulated against keyframe x over a
    wide baseline (``derotated_flow``), kept where the weight reaches WIDE_MIN_WEIGHT."""
    f, c = derotated_flow(rgb_n, rgb_x, T_xn, K, preset=preset, dis=dis, static_x=static_x)
    rho, info = triangulate_inverse_depth(f, c, T_xn, K)
    weight = np.square(rho) * info
    good = (rho > 0) & (weight >= WIDE_MIN_WEIGHT)
    return np.where(good, 1.0 / np.where(good, rho, 1.0), 0.0).astype(np.float32), np.where(good, weight, 0.0).astype(np.float32)


def reference_inverse_depth(depth: np.ndarray) -> float:
    """The keyframe's typical inverse depth (median of 1 / depth where depth > 0): the unit that
    turns the depth filter's inverse-depth information into a dimensionless weight."""
    good = depth > 0
    return float(np.median(1.0 / depth[good])) if good.any() else 1.0


def fuse_keyframe_depth(prev_depth: np.ndarray, prev_weight: np.ndarray, flow: flowmod.FlowResult,
                        T_pn: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pseudo-depth (H, W) and weight (H, W) of a new keyframe n from the previous keyframe p.

    flow: p -> n with its backward flow n -> p; T_pn: camera p -> camera n (tracked).

    An inverse-depth filter: each pixel carries rho = 1 / z and its information I (1 / var(rho),
    flow noise in ANGLE_REF units). The triangulation of the flow n -> p measures rho with an
    information from the baseline across the pixel's ray (``triangulate_inverse_flow``) and the
    forward-backward check, not from the measured depth: a far pixel's measurements are
    averaged, signed, without favouring the ones that noise made nearer. The weight returned is
    I x rho_ref^2 (rho_ref: ``reference_inverse_depth``): 1 where rho is known as well as by one
    triangulation with ANGLE_REF of parallax at the median depth. It does not depend on the
    pixel's own estimate, so thresholds on it (PnP, seeding) select without bias, and a far
    pixel gets the weight of its inverse depth's precision (what its reprojection into other
    views depends on). (The measured comparison with the earlier filter is in docs/results.md.)
    """
    h, w = prev_depth.shape
    grid = flowmod.pixel_grid(h, w)
    Kj = jnp.asarray(K, jnp.float32)
    T_np = np.linalg.inv(T_pn)
    rho_t, par, ray_ok = (np.asarray(x) for x in
                          triangulate_inverse_flow(jnp.asarray(flow.flow_bw), Kj, Kj, jnp.asarray(T_np, jnp.float32)))
    _, bconf = flowmod.fb_confidence(flowmod.fb_error(flow.flow_bw, flow.flow), TRI_FB_THRESHOLD_PX)
    info_t = bconf * np.square(np.linalg.norm(par, axis=-1) / np.deg2rad(ANGLE_REF_DEG))
    # beyond infinity by more than the clash margin: a flow blunder, not noise about a far point
    sigma_t = 1.0 / np.sqrt(np.maximum(info_t, 1e-30))
    info_t = np.where(ray_ok & np.isfinite(rho_t) & (rho_t > -FUSE_CLASH_SIGMA * sigma_t), info_t, 0.0)
    # carry the previous estimate: sample it where the new pixel came from, move it into n;
    # var(rho) scales with (z_p / z_n)^4 under the move (d rho_n / d rho_p = z_p^2 / z_n^2)
    rho_ref_p = reference_inverse_depth(prev_depth)
    coords = grid + flow.flow_bw
    d_prev = flowmod.sample_bilinear(prev_depth.astype(np.float32), coords)
    w_prev = np.minimum(flowmod.sample_bilinear(prev_weight.astype(np.float32), coords), DEPTH_CARRY_CAP)
    X = lift_dense(d_prev, coords, K)
    z_carry = X @ T_pn[2, :3] + T_pn[2, 3]
    carried = (d_prev > 0) & (z_carry > 0) & (bconf > 0)
    zc = np.where(carried, z_carry, 1.0)
    rho_c = 1.0 / zc
    info_c = np.where(carried, w_prev / rho_ref_p ** 2 * np.square(np.square(zc / np.where(carried, d_prev, 1.0))), 0.0)
    # where both exist and disagree beyond their noise, the better-supported one wins (a flow
    # outlier must not be averaged into a good estimate) and its information is reduced by the other's
    both = (info_c > 0) & (info_t > 0)
    gap = np.abs(rho_t - rho_c)
    clash = both & (gap > FUSE_CLASH_SIGMA * np.sqrt(1.0 / np.maximum(info_t, 1e-30) + 1.0 / np.maximum(info_c, 1e-30)))
    keep_t = clash & (info_t > info_c)
    info_t, info_c = (np.where(clash, np.where(keep_t, info_t - info_c, 0.0), info_t),
                      np.where(clash, np.where(keep_t, 0.0, info_c - info_t), info_c))
    info = info_c + info_t
    rho = np.where(info > 0, (info_c * rho_c + info_t * np.where(info_t > 0, rho_t, 0.0)) / np.maximum(info, 1e-30), 0.0)
    good = (info > 0) & (rho > 0)
    depth = np.where(good, 1.0 / np.where(good, rho, 1.0), 0.0)
    weight = np.where(good, info, 0.0) * reference_inverse_depth(depth) ** 2
    return plausible_depth(depth, weight)


def plausible_depth(depth: np.ndarray, weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop depths far outside the keyframe's range (DEPTH_RANGE x its median): triangulation
    blunders (near-zero parallax denominators, flow errors next to the camera)."""
    good = weight >= DEPTH_MIN_WEIGHT
    if good.any():
        med = float(np.median(depth[good]))
        out = (depth < DEPTH_RANGE[0] * med) | (depth > DEPTH_RANGE[1] * med)
        depth, weight = np.where(out, 0.0, depth), np.where(out, 0.0, weight)
    return depth.astype(np.float32), weight.astype(np.float32)


def lift_dense(depth: np.ndarray, coords: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) depth at (H, W, 2) pixel coordinates -> (H, W, 3) camera points."""
    return np.stack([(coords[..., 0] - K[0, 2]) / K[0, 0] * depth,
                     (coords[..., 1] - K[1, 2]) / K[1, 1] * depth, depth], -1)


def confidence_from_weight(weight: np.ndarray) -> np.ndarray:
    """Fused weight (0 .. ~3) -> confidence W in [0, 1) for the losses."""
    return (1.0 - np.exp(-np.asarray(weight, np.float32))).astype(np.float32)
