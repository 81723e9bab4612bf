"""The slow, obvious renderer: every Gaussian at every pixel, one Gaussian at a time.

It mirrors the per-pixel loop of the original 3DGS forward literally (sorted by depth, alpha
floor, clamp, the ``done`` flag at the transmittance floor) and shares no code with the tiled
renderer except the projection formulas, which it restates. Autodiff gives its gradients.
Memory is O(H W N): for tests on small images only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rosejax.core import constants as C
from rosejax.core.types import Camera, Gaussians


def _rotation(q):
    q = q / jnp.linalg.norm(q)
    w, x, y, z = q
    return jnp.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


def _project_one(mean, log_scale, quat, w2c, fx, fy, cx, cy):
    rot_w = w2c[:3, :3]
    p = rot_w @ mean + w2c[:3, 3]
    z = p[2]
    zs = jnp.where(z > C.NEAR_PLANE, z, 1.0)
    jac = jnp.array([[fx / zs, 0.0, -fx * p[0] / zs**2], [0.0, fy / zs, -fy * p[1] / zs**2]])
    r = _rotation(quat)
    s = jnp.diag(jnp.exp(log_scale))
    sigma = r @ s @ s.T @ r.T
    cov2d = jac @ rot_w @ sigma @ rot_w.T @ jac.T + C.DILATION_2D * jnp.eye(2)
    mean2d = jnp.array([fx * p[0] / zs + cx, fy * p[1] / zs + cy])
    return mean2d, jnp.linalg.inv(cov2d), z


def render_reference(gaussians: Gaussians, world_to_camera, camera: Camera, background=None):
    """Returns (color (H,W,3), depth (H,W), features (H,W,d), alpha (H,W))."""
    w2c = jnp.asarray(world_to_camera)
    proj = jax.vmap(_project_one, in_axes=(0, 0, 0, None, None, None, None, None))
    mean2d, inv_cov, z = proj(
        gaussians.means, gaussians.log_scales, gaussians.quats, w2c, camera.fx, camera.fy, camera.cx, camera.cy
    )
    opacity = jax.nn.sigmoid(gaussians.opacity_logits)
    order = jnp.argsort(jax.lax.stop_gradient(z), stable=True)
    vv, uu = jnp.meshgrid(jnp.arange(camera.height), jnp.arange(camera.width), indexing="ij")
    pix = jnp.stack([uu, vv], -1).reshape(-1, 2).astype(mean2d.dtype)  # pixel centre (u, v)
    d = gaussians.features.shape[1]
    dtype = mean2d.dtype

    def step(carry, i):
        t, done, col, dep, feat = carry
        delta = pix - mean2d[i]
        power = -0.5 * jnp.einsum("pi,ij,pj->p", delta, inv_cov[i], delta)
        alpha = jnp.minimum(C.ALPHA_MAX, opacity[i] * jnp.exp(power))
        live = (z[i] > C.NEAR_PLANE) & (power <= 0.0) & (alpha >= C.ALPHA_MIN) & ~done
        test_t = t * (1.0 - alpha)
        stop = live & (test_t < C.TRANSMITTANCE_MIN)
        use = live & ~stop
        wgt = jnp.where(use, alpha * t, 0.0)
        col = col + wgt[:, None] * gaussians.colors[i]
        dep = dep + wgt * z[i]
        feat = feat + wgt[:, None] * gaussians.features[i]
        t = jnp.where(use, test_t, t)
        return (t, done | stop, col, dep, feat), None

    npx = pix.shape[0]
    init = (
        jnp.ones(npx, dtype),
        jnp.zeros(npx, bool),
        jnp.zeros((npx, 3), dtype),
        jnp.zeros(npx, dtype),
        jnp.zeros((npx, d), dtype),
    )
    (t, _, col, dep, feat), _ = jax.lax.scan(step, init, order)
    if background is not None:
        col = col + t[:, None] * jnp.asarray(background, dtype)
    h, w = camera.height, camera.width
    return col.reshape(h, w, 3), dep.reshape(h, w), feat.reshape(h, w, d), (1.0 - t).reshape(h, w)
