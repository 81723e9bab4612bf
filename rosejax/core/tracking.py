"""Pose-only tracking (paper Eq. 14): the Gaussians are frozen, the world-to-camera pose and a
per-frame affine exposure are optimised with Adam, coarse to fine over an image pyramid.

``track`` is the host-side driver (pyramid images, buffer sizing, early stop report);
``track_level`` is the pure, jitted optimisation at one pyramid level and can be used inside
other JAX code (its pose update is ``exp(xi) @ w2c0``, differentiable in everything but the
iteration count).
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float

from rosejax.config.schema import TrackingSettings
from rosejax.errors import InputError
from rosejax.core.lie import se3_exp
from rosejax.core.losses import tracking_loss
from rosejax.raster import capacity_for, render_with_capacity, required_capacity
from rosejax.core.state import without_features
from rosejax.core.types import Camera, Gaussians

#: the defaults of the config's ``tracking`` section: the one source of TrackingConfig's defaults
_TRACKING = TrackingSettings()


@dataclasses.dataclass(frozen=True)
class TrackingConfig:
    #: image downsampling factor of each pyramid level, coarse to fine (at 160x120 a level of
    #: 1/4 is 40x30 pixels: too coarse to constrain the pose, measured on the synthetic room)
    levels: tuple[int, ...] = _TRACKING.levels
    #: Adam iterations per level (an upper bound: a level stops early on small updates)
    iters: tuple[int, ...] = _TRACKING.iters
    #: Adam step for the rotation vector (rad) and the translation (in units of the median
    #: rendered depth, so that it does not depend on the arbitrary monocular scale)
    lr_rotation: float = _TRACKING.lr_rotation
    lr_translation: float = _TRACKING.lr_translation
    lr_exposure: float = _TRACKING.lr_exposure
    #: pixels whose rendered alpha is at or below this are not used (silhouette mask)
    tau_sil: float = _TRACKING.tau_sil
    w_color: float = _TRACKING.w_color
    w_depth: float = _TRACKING.w_depth
    w_sem: float = _TRACKING.w_sem
    #: a level stops when the last update moved the camera less than this (rad / median depth)
    tol: float = _TRACKING.tol

    def __post_init__(self):
        if len(self.levels) != len(self.iters) or not self.levels:
            raise InputError(f"tracking levels {self.levels} and iters {self.iters}: expected equal, non-empty lists")
        if any(int(f) < 1 for f in self.levels) or any(int(i) < 0 for i in self.iters):
            raise InputError(f"tracking levels {self.levels} must be >= 1 and iters {self.iters} >= 0")
        if not 0.0 <= self.tau_sil < 1.0:
            raise InputError(f"tracking.tau_sil = {self.tau_sil}: expected a value in [0, 1)")


class Targets(eqx.Module):
    """What the frame shows at one pyramid level (all (h, w) at that level)."""

    rgb: Float[Array, "h w 3"]
    static: Float[Array, "h w"]  # 1 off the motion mask
    depth: Float[Array, "h w"] | None = None
    depth_conf: Float[Array, "h w"] | None = None
    features: Float[Array, "h w d"] | None = None


class TrackResult(eqx.Module):
    w2c: Float[Array, "4 4"]
    affine: Float[Array, "2"]
    loss: Float[Array, ""]
    iterations: int = eqx.field(static=True)


@functools.partial(jax.jit, static_argnames=("iters", "capacity", "cfg"))
def track_level(gaussians: Gaussians, camera: Camera, targets: Targets, w2c0, affine0, lr_scale,
                *, iters: int, capacity: int, cfg: TrackingConfig):
    """Adam on (xi, affine) for up to ``iters`` steps; returns (w2c, affine, loss, steps, overflow)."""
    lr = jnp.concatenate([jnp.full(3, cfg.lr_translation) * lr_scale, jnp.full(3, cfg.lr_rotation),
                          jnp.full(2, cfg.lr_exposure)])
    opt = optax.scale_by_adam()
    use_sem = targets.features is not None and cfg.w_sem > 0
    g_render = gaussians if use_sem else without_features(gaussians)  # L_sem off: no feature channels

    def loss_fn(params):
        w2c = se3_exp(params[:6]) @ w2c0
        out = render_with_capacity(g_render, w2c, camera, capacity=capacity)
        loss = tracking_loss(out, targets.rgb, targets.depth, targets.depth_conf, targets.features, targets.static,
                             params[6:], tau_sil=cfg.tau_sil, w_color=cfg.w_color, w_depth=cfg.w_depth,
                             w_sem=cfg.w_sem)
        return loss, out.overflow

    def cond(state):
        k, _, _, moved, _, overflow = state
        return (k < iters) & (moved >= cfg.tol) & ~overflow

    def body(state):
        k, params, opt_state, _, _, _ = state
        (loss, overflow), grad = jax.value_and_grad(loss_fn, has_aux=True)(params)
        upd, opt_state = opt.update(grad, opt_state)
        step = -lr * upd
        moved = jnp.max(jnp.abs(step[:6] / jnp.concatenate([jnp.full(3, lr_scale), jnp.ones(3)])))
        return k + 1, params + step, opt_state, moved, loss, overflow

    params = jnp.concatenate([jnp.zeros(6), affine0])
    init = (jnp.int32(0), params, opt.init(params), jnp.float32(jnp.inf), jnp.float32(jnp.nan), jnp.bool_(False))
    k, params, _, _, loss, overflow = jax.lax.while_loop(cond, body, init)
    return se3_exp(params[:6]) @ w2c0, params[6:], loss, k, overflow


def _downsample(img: np.ndarray, f: int, size: tuple[int, int]) -> np.ndarray:
    if f == 1:
        return img
    out = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    return out.reshape(out.shape[:2] + img.shape[2:])  # cv2 drops a trailing axis of size 1


def pyramid_targets(rgb, static, depth, depth_conf, features, camera: Camera, factor: int):
    """Targets and camera at 1/factor resolution (area-averaged images, scaled intrinsics)."""
    w, h = max(1, camera.width // factor), max(1, camera.height // factor)
    cam = camera.scaled(w, h)
    f32 = lambda a: None if a is None else jnp.asarray(_downsample(np.asarray(a, np.float32), factor, (w, h)))  # noqa: E731
    if depth is not None:
        # average only valid depth: zero-depth pixels would drag the mean towards the camera
        d = np.asarray(depth, np.float32)
        valid = (d > 0).astype(np.float32)
        num = _downsample(d * valid, factor, (w, h))
        den = _downsample(valid, factor, (w, h))
        depth_l = jnp.asarray(np.where(den > 0.5, num / np.maximum(den, 1e-6), 0.0))
    else:
        depth_l = None
    static_l = jnp.asarray((_downsample(np.asarray(static, np.float32), factor, (w, h)) > 0.999).astype(np.float32))
    return cam, Targets(rgb=f32(rgb), static=static_l, depth=depth_l, depth_conf=f32(depth_conf), features=f32(features))


def track(gaussians: Gaussians, camera: Camera, rgb: np.ndarray, w2c_init, *, static=None, depth=None,
          depth_conf=None, features=None, affine_init=None, cfg: TrackingConfig = TrackingConfig()) -> TrackResult:
    """Track one frame against the frozen map, coarse to fine.

    rgb (H, W, 3) float in [0, 1]; static (H, W) bool/float, 1 off the motion mask (default all);
    depth (H, W) pseudo-depth with confidence depth_conf (H, W) in [0, 1]; features (H, W, d).
    """
    h, w = rgb.shape[:2]
    if (w, h) != (camera.width, camera.height):
        raise InputError(f"tracking image is {w}x{h}, the camera is {camera.width}x{camera.height}")
    static = np.ones((h, w), np.float32) if static is None else np.asarray(static, np.float32)
    w2c = jnp.asarray(w2c_init, jnp.float32)
    affine = jnp.zeros(2) if affine_init is None else jnp.asarray(affine_init, jnp.float32)
    probe = render_with_capacity(gaussians, w2c, camera, capacity=capacity_for(int(required_capacity(gaussians, w2c, camera))))
    alpha = np.asarray(probe.alpha)
    dep = np.asarray(probe.depth) / np.maximum(alpha, 1e-6)
    lr_scale = float(np.median(dep[alpha > 0.5])) if np.any(alpha > 0.5) else 1.0
    total, loss = 0, jnp.float32(jnp.nan)
    for factor, iters in zip(cfg.levels, cfg.iters):
        cam_l, tgt = pyramid_targets(rgb, static, depth, depth_conf, features, camera, factor)
        cap = capacity_for(2 * int(required_capacity(gaussians, w2c, cam_l)))
        while True:
            new_w2c, new_aff, new_loss, k, overflow = track_level(
                gaussians, cam_l, tgt, w2c, affine, jnp.float32(lr_scale), iters=iters, capacity=cap, cfg=cfg)
            if not bool(overflow):
                break
            cap *= 2  # the pose moved to where more Gaussians overlap: grow once, re-run the level
        w2c, affine, loss = new_w2c, new_aff, new_loss
        total += int(k)
    return TrackResult(w2c=w2c, affine=affine, loss=loss, iterations=total)
