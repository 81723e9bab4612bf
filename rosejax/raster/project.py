"""Projection of 3D Gaussians to screen-space 2D Gaussians (EWA splatting).

Plain JAX: gradients to the Gaussian fields, the pose and the intrinsics come from autodiff.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from rosejax.core.constants import ALPHA_MIN, DILATION_2D, NEAR_PLANE
from rosejax.core.types import Camera, Gaussians


def quat_to_rotmat(quats: Float[Array, "N 4"]) -> Float[Array, "N 3 3"]:
    """Rotation matrices of (w, x, y, z) quaternions, normalised here."""
    q = quats / jnp.linalg.norm(quats, axis=-1, keepdims=True)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def covariance_3d(log_scales: Float[Array, "N 3"], quats: Float[Array, "N 4"]) -> Float[Array, "N 3 3"]:
    """Sigma = R S S^T R^T (paper Eq. 1)."""
    m = quat_to_rotmat(quats) * jnp.exp(log_scales)[:, None, :]  # R S
    return m @ jnp.swapaxes(m, -1, -2)


class Projected(eqx.Module):
    """Screen-space Gaussians. Row i belongs to Gaussian i of the input."""

    means2d: Float[Array, "N 2"]  # (u, v) image coordinates
    conics: Float[Array, "N 3"]  # upper triangle (a, b, c) of Sigma2D^-1
    depths: Float[Array, " N"]  # camera-space z of the centre
    opacities: Float[Array, " N"]
    cov2d: Float[Array, "N 3"]  # (xx, xy, yy) of Sigma2D, dilated
    visible: Bool[Array, " N"]  # in front of the near plane and opacity >= ALPHA_MIN


def project(gaussians: Gaussians, world_to_camera: Float[Array, "4 4"], camera: Camera) -> Projected:
    """EWA projection: Sigma2D = J W Sigma W^T J^T + 0.3 I at the camera-space mean."""
    rot = world_to_camera[:3, :3]
    p = gaussians.means @ rot.T + world_to_camera[:3, 3]  # (N, 3) camera frame
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    in_front = z > NEAR_PLANE
    zs = jnp.where(in_front, z, 1.0)  # keeps culled rows finite (and their gradients zero)
    fx, fy = camera.fx, camera.fy
    u = fx * x / zs + camera.cx
    v = fy * y / zs + camera.cy
    zero = jnp.zeros_like(zs)
    jac = jnp.stack(
        [jnp.stack([fx / zs, zero, -fx * x / (zs * zs)], -1), jnp.stack([zero, fy / zs, -fy * y / (zs * zs)], -1)],
        axis=-2,
    )  # (N, 2, 3)
    t = jac @ rot  # J W
    cov = t @ covariance_3d(gaussians.log_scales, gaussians.quats) @ jnp.swapaxes(t, -1, -2)
    a = cov[:, 0, 0] + DILATION_2D
    b = cov[:, 0, 1]
    c = cov[:, 1, 1] + DILATION_2D
    det = a * c - b * b
    conics = jnp.stack([c / det, -b / det, a / det], -1)
    opac = jax.nn.sigmoid(gaussians.opacity_logits)
    return Projected(
        means2d=jnp.stack([u, v], -1),
        conics=conics,
        depths=z,
        opacities=opac,
        cov2d=jnp.stack([a, b, c], -1),
        visible=in_front & (opac >= ALPHA_MIN),
    )


def footprint_extent(proj: Projected) -> Float[Array, "N 2"]:
    """Half-widths (x, y) of the axis-aligned box holding every pixel where alpha >= 1/255.

    alpha = o exp(-q/2) >= 1/255  <=>  q <= 2 ln(255 o); the ellipse {q <= t} has the
    half-widths sqrt(t Sigma2D_xx) and sqrt(t Sigma2D_yy). Exact (opacity-aware), not 3 sigma.
    """
    o = jax.lax.stop_gradient(proj.opacities)
    thresh = 2.0 * jnp.log(jnp.maximum(o / ALPHA_MIN, 1.0))
    cov = jax.lax.stop_gradient(proj.cov2d)
    # a tiny relative margin guards the float32 rounding of the box against the exact test
    return jnp.sqrt(thresh[:, None] * cov[:, jnp.array([0, 2])]) * 1.0001 + 1e-3
