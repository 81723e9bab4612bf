"""Pytree types shared by every stage: Gaussians and Camera."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


class Gaussians(eqx.Module):
    """A set of N semantic 3D Gaussians (paper Eq. 1), all fields differentiable leaves.

    means: world positions; scale = exp(log_scales); quats are (w, x, y, z), normalised where
    used; opacity = sigmoid(opacity_logits); colors are used as given (no SH beyond degree 0);
    features are low-dimensional semantic features, any d >= 0 (0: a render without them).
    """

    means: Float[Array, "N 3"]
    log_scales: Float[Array, "N 3"]
    quats: Float[Array, "N 4"]
    opacity_logits: Float[Array, " N"]
    colors: Float[Array, "N 3"]
    features: Float[Array, "N d"]

    @property
    def count(self) -> int:
        return self.means.shape[0]

    @property
    def feature_dim(self) -> int:
        return self.features.shape[1]


class Camera(eqx.Module):
    """Pinhole intrinsics. fx, fy, cx, cy are array leaves (so gradients reach them);
    width and height are static Python ints (they fix array shapes)."""

    fx: Float[Array, ""]
    fy: Float[Array, ""]
    cx: Float[Array, ""]
    cy: Float[Array, ""]
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)

    def __init__(self, fx, fy, cx, cy, width: int, height: int):
        self.fx = jnp.asarray(fx, jnp.float32)
        self.fy = jnp.asarray(fy, jnp.float32)
        self.cx = jnp.asarray(cx, jnp.float32)
        self.cy = jnp.asarray(cy, jnp.float32)
        self.width = int(width)
        self.height = int(height)

    @property
    def K(self) -> Float[Array, "3 3"]:
        z = jnp.zeros_like(self.fx)
        o = jnp.ones_like(self.fx)
        return jnp.stack(
            [jnp.stack([self.fx, z, self.cx]), jnp.stack([z, self.fy, self.cy]), jnp.stack([z, z, o])]
        )

    def scaled(self, width: int, height: int) -> "Camera":
        """The same camera at another resolution (pixel centres at integer coordinates)."""
        sx, sy = width / self.width, height / self.height
        # pixel centre convention u_centre = u: a pixel's centre maps as (u + 0.5) * s - 0.5
        return Camera(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
                      width, height)
