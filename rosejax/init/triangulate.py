"""Dense triangulation of a flow field between two calibrated views (pure JAX, jit-compatible).

Every pixel's flow correspondence is triangulated along the ray of view 0, in linear least
squares on the two projection equations of view 1: in depth (:func:`triangulate_flow`, with the
triangulation angle) or in signed inverse depth with its parallax gain
(:func:`triangulate_inverse_flow`, whose precision depends on the ray and the baseline, not on
the measured depth). Pure, so the SLAM core can re-triangulate with refined poses.

Confidence ``W in [0, 1]`` of a triangulated depth (:func:`depth_confidence`) multiplies the
forward-backward flow confidence, a triangulation-angle term ``1 - exp(-(angle / ANGLE_REF)^2)``
(depth error grows as 1 / angle) and a Sampson term ``exp(-d_sampson / (2 SIGMA^2))`` (flow off
its epipolar line: moving object or bad flow); pixels behind either camera get 0.

Conventions: OpenCV camera frame; pixel (row v, col u) centre at (u, v); ``T_10`` (4, 4) maps
camera-0 coordinates to camera-1 coordinates; flow ``[v, u] = (du, dv)`` from image 0 to image 1.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import scipy.optimize
from jaxtyping import Array, Bool, Float

from rosejax.geometry.warp import apply3, backproject, pixel_grid

#: triangulation angle (degrees) at which the angle term reaches 1 - 1/e; depth error ~ flow
#: error / angle, so 1 degree with ~0.2 px / 535 px flow noise is ~2 % relative depth error.
#: Fixed: set by DIS's error, not by the scene
ANGLE_REF_DEG: float = 1.0
#: Sampson distance scale (px) of the epipolar term. Fixed: a property of DIS's error (~0.2 px
#: on static texture), not of the scene
SAMPSON_SIGMA_PX: float = 1.0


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
