"""SE(3) / SO(3) maps in JAX for pose optimisation (differentiable, safe at zero)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

#: below this angle (rad) the Taylor expansions are used (float32-safe)
SMALL_ANGLE: float = 1e-4


def hat(w: Float[Array, "3"]) -> Float[Array, "3 3"]:
    z = jnp.zeros_like(w[0])
    return jnp.array([[z, -w[2], w[1]], [w[2], z, -w[0]], [-w[1], w[0], z]])


def so3_exp(w: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """Rodrigues' formula; the 1/theta terms switch to their Taylor series near zero."""
    theta2 = jnp.sum(w * w)
    small = theta2 < SMALL_ANGLE**2
    t2 = jnp.where(small, 1.0, theta2)  # keeps the unused branch finite (and its gradient)
    theta = jnp.sqrt(t2)
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / t2)
    k = hat(w)
    return jnp.eye(3, dtype=w.dtype) + a * k + b * (k @ k)


def se3_exp(xi: Float[Array, "6"]) -> Float[Array, "4 4"]:
    """exp of a twist xi = (rho, omega): translation part first, rotation vector second."""
    rho, w = xi[:3], xi[3:]
    theta2 = jnp.sum(w * w)
    small = theta2 < SMALL_ANGLE**2
    t2 = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(t2)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / t2)
    c = jnp.where(small, 1.0 / 6.0 - theta2 / 120.0, (theta - jnp.sin(theta)) / (t2 * theta))
    k = hat(w)
    v = jnp.eye(3, dtype=xi.dtype) + b * k + c * (k @ k)
    top = jnp.concatenate([so3_exp(w), (v @ rho)[:, None]], axis=1)
    return jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]], xi.dtype)], axis=0)


def apply_twist(xi: Float[Array, "6"], pose: Float[Array, "4 4"]) -> Float[Array, "4 4"]:
    """Left perturbation exp(xi) @ pose (a world-to-camera pose moves in the camera frame)."""
    return se3_exp(xi) @ pose


def rotation_angle_deg(r: Float[Array, "3 3"]) -> Float[Array, ""]:
    c = jnp.clip((jnp.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    return jnp.degrees(jnp.arccos(c))
