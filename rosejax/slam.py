"""The pure, jitted SLAM step: track one frame against the map, and for a keyframe, grow and
refine the map.

    state, out = slam_step(state, inputs, params)

``state`` is a :class:`rosejax.state.SlamState` (immutable pytree of fixed shapes), ``inputs`` a
:class:`StepInputs` of arrays, ``params`` a hashable :class:`StepParams` (static: it fixes
iteration counts and buffer sizes). The signature fits ``jax.lax.scan`` over stacked inputs
(``functools.partial(slam_step, params=params)``). Everything data-dependent that has no JAX
equivalent — optical flow, RANSAC PnP, the keyframe decision, the keyframe pseudo-depth,
growing the Gaussian capacity — is host-side (``rosejax.frontend``, ``rosejax.pipeline``) and
enters as arrays.

Inside the step:
  1. tracking (paper Eq. 14): Adam on the pose twist and an affine exposure, coarse to fine
     over the pyramid of ``inputs.levels``, from ``inputs.w2c_guess``, Gaussians frozen;
  2. keyframes only (``lax.cond``): push into the ring, spawn Gaussians on a pixel grid where
     the map is transparent or the pseudo-depth is well in front of it (off the motion mask),
     ``map_iters`` Adam iterations on every Gaussian field over the newest keyframe and random
     ring keyframes (colour L1 + confidence-weighted depth L1, off the motion mask), and prune
     transparent and oversized Gaussians.
A too-small intersection buffer (``params.capacity``) makes ``out.overflow`` true; the state
returned is then unusable and the host re-runs the step from the old state with a larger one.
"""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Bool, Float, Int

from rosejax.geometry.warp import backproject
from rosejax.losses import weighted_l1
from rosejax.mapping import SEED_OPACITY_LOGIT, SEED_SIZE_FACTOR
from rosejax.render import render_with_capacity
from rosejax.state import GaussianPool, SlamState, _insert, push_keyframe, renderable
from rosejax.tracking import Targets, TrackingConfig, track_level
from rosejax.types import Camera, Gaussians


@dataclasses.dataclass(frozen=True)
class StepParams:
    """Static settings of the step (hashable: a change re-compiles)."""

    tracking: TrackingConfig = TrackingConfig()
    #: intersection-buffer size at the working resolution (levels get it scaled by 1/f^2)
    capacity: int = 1 << 18
    #: spawn one Gaussian per seed_stride x seed_stride pixel block at most
    seed_stride: int = 2
    #: a pixel spawns where the rendered alpha is below this ...
    densify_tau: float = 0.5
    #: ... or where the pseudo-depth is in front of this fraction of the rendered depth
    densify_depth_ratio: float = 0.8
    #: pseudo-depth confidence a pixel needs to spawn a Gaussian
    seed_min_confidence: float = 0.2
    lr_means: float = 2e-4
    lr_log_scales: float = 5e-3
    lr_quats: float = 1e-3
    lr_opacity_logits: float = 5e-2
    lr_colors: float = 5e-3
    lr_features: float = 1e-3
    w_depth: float = 0.2
    #: fraction of the mapping iterations spent on the newest keyframe (the rest: random ring slots)
    newest_fraction: float = 0.5
    prune_opacity: float = 0.005
    prune_relative_size: float = 0.2
    #: a Gaussian in front of this fraction of a confident keyframe pseudo-depth is a floater
    floater_ratio: float = 0.5
    floater_min_confidence: float = 0.5

    def learning_rates(self) -> dict[str, float]:
        return {f.name: getattr(self, f"lr_{f.name}") for f in dataclasses.fields(Gaussians)}

    def level_capacity(self, factor: int) -> int:
        return max(1 << 12, 1 << int(np.ceil(np.log2(max(self.capacity / factor**2, 1)))))


class StepInputs(eqx.Module):
    """One frame's inputs (all at the working resolution unless said otherwise)."""

    levels: tuple[Targets, ...]  # tracking targets, one per pyramid level (tracking.levels order)
    rgb: Float[Array, "H W 3"]  # [0, 1]
    depth: Float[Array, "H W"]  # pseudo-depth D~ (0: none) — used for keyframes
    confidence: Float[Array, "H W"]  # its confidence W in [0, 1]
    static: Float[Array, "H W"]  # 1 off the motion mask
    w2c_guess: Float[Array, "4 4"]
    affine_guess: Float[Array, "2"]
    track: Bool[Array, ""]  # False: keep the guess (the first frame, an empty map)
    keyframe: Bool[Array, ""]
    map_iters: Int[Array, ""]
    frame_id: Int[Array, ""]
    timestamp: Float[Array, ""]
    key: Array  # PRNG key of this step's keyframe sampling


class StepOutputs(eqx.Module):
    w2c: Float[Array, "4 4"]
    affine: Float[Array, "2"]
    track_loss: Float[Array, ""]
    track_iters: Int[Array, ""]
    map_loss: Float[Array, ""]
    n_active: Int[Array, ""]
    n_spawned: Int[Array, ""]
    n_pruned: Int[Array, ""]
    overflow: Bool[Array, ""]


def _track(state: SlamState, inputs: StepInputs, params: StepParams):
    cfg = params.tracking
    g = state.pool.renderable(inputs.w2c_guess, state.camera)
    w2c, affine = inputs.w2c_guess, inputs.affine_guess
    loss, iters, overflow = jnp.float32(jnp.nan), jnp.int32(0), jnp.bool_(False)
    for factor, n_iter, tgt in zip(cfg.levels, cfg.iters, inputs.levels):
        h, w = tgt.rgb.shape[:2]
        cam = state.camera.scaled(w, h)
        w2c, affine, loss, k, ovf = track_level(g, cam, tgt, w2c, affine, state.depth_scale, iters=n_iter,
                                                capacity=params.level_capacity(factor), cfg=cfg)
        iters, overflow = iters + k, overflow | ovf
    return w2c, affine, loss, iters, overflow


def seed_grid(height: int, width: int, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel (v, u) of each stride x stride block centre (fixed: it sets the spawn shape)."""
    v, u = np.mgrid[stride // 2 : height : stride, stride // 2 : width : stride]
    return v.reshape(-1), u.reshape(-1)


def spawn_candidates(camera: Camera, w2c, rgb, depth, confidence, static, alpha, rdepth,
                     params: StepParams) -> tuple[Gaussians, Bool[Array, " G"]]:
    """A candidate Gaussian per grid pixel and whether it is spawned (densification rule)."""
    v, u = seed_grid(camera.height, camera.width, params.seed_stride)
    d, a = depth[v, u], alpha[v, u]
    r = rdepth[v, u] / jnp.maximum(a, 1e-6)
    need = (a < params.densify_tau) | (d < params.densify_depth_ratio * r)
    valid = need & (d > 0) & jnp.isfinite(d) & (confidence[v, u] >= params.seed_min_confidence) & (static[v, u] > 0.5)
    uv = jnp.stack([jnp.asarray(u, jnp.float32), jnp.asarray(v, jnp.float32)], -1)
    d_safe = jnp.where(valid, d, 1.0)
    cam_pts = backproject(uv, d_safe, camera.K)
    c2w = jnp.linalg.inv(w2c)
    pts = cam_pts @ c2w[:3, :3].T + c2w[:3, 3]
    size = d_safe / camera.fx * params.seed_stride * SEED_SIZE_FACTOR
    n = len(u)
    g = Gaussians(
        means=pts,
        log_scales=jnp.repeat(jnp.log(size)[:, None], 3, 1),
        quats=jnp.tile(jnp.array([[1.0, 0.0, 0.0, 0.0]]), (n, 1)),
        opacity_logits=jnp.full((n,), SEED_OPACITY_LOGIT),
        colors=rgb[v, u],
        features=jnp.zeros((n, 0), jnp.float32),
    )
    return g, valid


def spawn(pool: GaussianPool, camera: Camera, w2c, rgb, depth, confidence, static, params: StepParams, anchor=-1):
    """Add the densification Gaussians of one keyframe (pure). Returns (pool, n_spawned, overflow)."""
    out = render_with_capacity(pool.renderable(w2c, camera), w2c, camera, capacity=params.capacity)
    cand, valid = spawn_candidates(camera, w2c, rgb, depth, confidence, static, out.alpha, out.depth, params)
    d_feat = pool.gaussians.features.shape[1]
    cand = eqx.tree_at(lambda x: x.features, cand, jnp.zeros((valid.shape[0], d_feat), jnp.float32))
    order = jnp.argsort(~valid, stable=True)  # spawned candidates first (insertion takes a prefix)
    cand = jax.tree_util.tree_map(lambda x: x[order], cand)
    n_new = jnp.sum(valid).astype(jnp.int32)
    return _insert(pool, cand, n_new, anchor), n_new, out.overflow


def _mapping_loss(gaussians: Gaussians, active, camera: Camera, w2c, rgb, depth, confidence, static,
                  capacity: int, w_depth: float):
    out = render_with_capacity(renderable(gaussians, active, w2c, camera), w2c, camera, capacity=capacity)
    l_color = weighted_l1(out.color, rgb, static)
    l_depth = weighted_l1(out.depth, depth, static * confidence * (depth > 0))
    return l_color + w_depth * l_depth, out.overflow


def _optimizer(params: StepParams) -> optax.GradientTransformation:
    labels = Gaussians(*(f.name for f in dataclasses.fields(Gaussians)))
    return optax.multi_transform({k: optax.adam(lr) for k, lr in params.learning_rates().items()}, labels)


def map_iterations(pool: GaussianPool, ring, camera: Camera, n_iters, key, params: StepParams):
    """``n_iters`` Adam steps over ring keyframes: the newest with probability newest_fraction,
    else a uniformly drawn filled slot. Returns (pool, last loss, overflow)."""
    opt = _optimizer(params)
    filled = ring.frame_ids >= 0
    newest = (ring.head - 1) % ring.size
    grad_fn = jax.value_and_grad(_mapping_loss, has_aux=True)

    def body(i, carry):
        g, opt_state, _, overflow = carry
        k1, k2 = jax.random.split(jax.random.fold_in(key, i))
        other = jax.random.choice(k1, ring.size, p=filled / jnp.sum(filled))
        slot = jnp.where(jax.random.uniform(k2) < params.newest_fraction, newest, other)
        (loss, ovf), grads = grad_fn(g, pool.active, camera, ring.w2c[slot], ring.images[slot], ring.depths[slot],
                                     ring.confidences[slot], (~ring.masks[slot]).astype(jnp.float32),
                                     params.capacity, params.w_depth)
        updates, opt_state = opt.update(grads, opt_state, g)
        return optax.apply_updates(g, updates), opt_state, loss, overflow | ovf

    g0 = pool.gaussians
    g, _, loss, overflow = jax.lax.fori_loop(0, n_iters, body, (g0, opt.init(g0), jnp.float32(jnp.nan), jnp.bool_(False)))
    return pool.with_gaussians(g), loss, overflow


def floaters(pool: GaussianPool, camera: Camera, w2c, depth, confidence, params: StepParams) -> Bool[Array, " M"]:
    """Gaussians whose centre projects into the keyframe well in front of a confident
    pseudo-depth (z < floater_ratio x D~): free space seen through them, so they are floaters."""
    p = pool.gaussians.means @ w2c[:3, :3].T + w2c[:3, 3]
    z = p[:, 2]
    zs = jnp.where(z > 1e-6, z, 1.0)
    u = jnp.round(camera.fx * p[:, 0] / zs + camera.cx).astype(jnp.int32)
    v = jnp.round(camera.fy * p[:, 1] / zs + camera.cy).astype(jnp.int32)
    inside = (z > 1e-6) & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    uc, vc = jnp.clip(u, 0, camera.width - 1), jnp.clip(v, 0, camera.height - 1)
    d, c = depth[vc, uc], confidence[vc, uc]
    return inside & (c >= params.floater_min_confidence) & (d > 0) & (z < params.floater_ratio * d) & pool.active


def prune_rule(pool: GaussianPool, ring, params: StepParams) -> Bool[Array, " M"]:
    """Active Gaussians to remove: too transparent, or larger than prune_relative_size times
    their distance to the nearest ring camera."""
    g = pool.gaussians
    opacity = jax.nn.sigmoid(g.opacity_logits)
    size = jnp.exp(jnp.max(g.log_scales, axis=1))
    centres = jax.vmap(lambda T: -T[:3, :3].T @ T[:3, 3])(ring.w2c)  # (K, 3)
    dist = jnp.linalg.norm(g.means[:, None, :] - centres[None], axis=-1)
    dist = jnp.min(jnp.where(ring.frame_ids[None] >= 0, dist, jnp.inf), axis=1)
    bad = (opacity < params.prune_opacity) | (size > params.prune_relative_size * jnp.maximum(dist, 1e-6))
    return bad & pool.active


def _keyframe_update(state: SlamState, inputs: StepInputs, w2c, params: StepParams):
    ring = push_keyframe(state.keyframes, inputs.rgb, inputs.depth, inputs.confidence, inputs.static < 0.5, w2c,
                         inputs.timestamp, inputs.frame_id)
    pool, n_new, ovf1 = spawn(state.pool, state.camera, w2c, inputs.rgb, inputs.depth, inputs.confidence,
                              inputs.static, params, inputs.frame_id)
    pool, loss, ovf2 = map_iterations(pool, ring, state.camera, inputs.map_iters, inputs.key, params)
    bad = prune_rule(pool, ring, params) | floaters(pool, state.camera, w2c, inputs.depth, inputs.confidence, params)
    pool = pool.with_active(pool.active & ~bad)
    return pool, ring, loss, n_new, jnp.sum(bad).astype(jnp.int32), ovf1 | ovf2


@functools.partial(jax.jit, static_argnames=("params",))
def slam_step(state: SlamState, inputs: StepInputs, params: StepParams) -> tuple[SlamState, StepOutputs]:
    """Track ``inputs`` against ``state``'s map; for a keyframe, update the map (see module doc)."""
    nan = jnp.float32(jnp.nan)
    w2c, affine, t_loss, t_iters, t_ovf = jax.lax.cond(
        inputs.track, lambda: _track(state, inputs, params),
        lambda: (inputs.w2c_guess, inputs.affine_guess, nan, jnp.int32(0), jnp.bool_(False)))

    def no_update():
        return state.pool, state.keyframes, nan, jnp.int32(0), jnp.int32(0), jnp.bool_(False)

    pool, ring, m_loss, n_new, n_pruned, m_ovf = jax.lax.cond(
        inputs.keyframe, lambda: _keyframe_update(state, inputs, w2c, params), no_update)
    fid = inputs.frame_id
    new_state = SlamState(pool=pool, camera=state.camera, w2c=state.w2c.at[fid].set(w2c),
                          affine=state.affine.at[fid].set(affine), keyframes=ring,
                          n_frames=jnp.maximum(state.n_frames, fid + 1), depth_scale=state.depth_scale)
    out = StepOutputs(w2c=w2c, affine=affine, track_loss=t_loss, track_iters=t_iters, map_loss=m_loss,
                      n_active=jnp.sum(pool.active).astype(jnp.int32), n_spawned=n_new, n_pruned=n_pruned,
                      overflow=t_ovf | m_ovf)
    return new_state, out


def max_spawn(camera: Camera, params: StepParams) -> int:
    """The most Gaussians one keyframe can spawn (the host keeps this many slots free)."""
    return len(seed_grid(camera.height, camera.width, params.seed_stride)[0])
