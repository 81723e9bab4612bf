"""The pure, jitted SLAM step: track one frame against the map, and for a keyframe, grow and
refine the map.

    state, out = slam_step(state, inputs, params)

``state`` is a :class:`rosejax.core.state.SlamState` (immutable pytree of fixed shapes), ``inputs`` a
:class:`StepInputs` of arrays, ``params`` a hashable :class:`StepParams` (static: it fixes
iteration counts, buffer sizes and which loss terms exist). The signature fits ``jax.lax.scan``
over stacked inputs (``functools.partial(slam_step, params=params)``). Everything data-dependent
that has no JAX equivalent — optical flow, RANSAC PnP, the keyframe decision, the keyframe
pseudo-depth, the semantic encoder, growing the Gaussian capacity — is host-side
(``rosejax.frontend.depth``, ``rosejax.pipeline.driver``) and enters as arrays.

Inside the step:
  1. tracking (paper Eq. 14): Adam on the pose twist and an affine exposure, coarse to fine
     over the pyramid of ``inputs.levels``, from ``inputs.w2c_guess``, Gaussians frozen (L_sem
     joins when ``tracking.w_sem > 0`` and the levels carry features);
  2. keyframes only (``lax.cond``): push into the ring (with the frame's semantic target
     ``inputs.features``); render the map at the keyframe once, and from that render
       - spawn Gaussians on a pixel grid where the map is transparent or the pseudo-depth is
         well in front of it (off the motion mask), each with the colour and the semantic
         feature of its seed pixel,
       - (``occlusion_aware``) move the keyframe's motion-mask pixels, at the depth of the
         background the map shows behind them, into every other ring keyframe
         (:mod:`rosejax.core.keyframes`) and OR the landing pixels that are static there into the
         ring's occlusion buffer (``out.n_occluded`` counts the new ones);
     then ``map_iters`` Adam iterations on every Gaussian field, each on one ring keyframe k:
     the newest with probability newest_fraction, else a filled slot drawn in proportion to
     1 + occ_gain x its occluded-area fraction (uniform when occlusion_aware is off). The loss
     (paper Eq. 13, all off k's motion mask) is
       colour L1 + w_depth x confidence-weighted depth L1
       + w_sem x L_sem (feature L1 against k's target, Eq. 11)
       + w_occ x L_occ (colour + depth L1 on k's occlusion buffer, Eq. 8)
       + w_sc x L_sc (Eq. 9: k's rendered features warped with its rendered depth into the
         previous ring keyframe j, against j's rendered features, on both silhouettes and off
         both motion masks; j is rendered at 1/sc_factor resolution, every sc_every-th
         iteration, and only while some Gaussian carries a non-zero feature);
     finally prune transparent and oversized Gaussians and floaters.
A term whose weight is 0 is not built at all (Python-level branch on the static params): with no
semantic provider the host sets ``w_sem = w_sc = 0`` (the features are all zero then, L_sem and
L_sc are exactly 0, and w_sc > 0 would still compile the second render into the step); with all
pixels static the occlusion buffer stays empty and the step behaves as without it.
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

from rosejax.config.schema import MappingSettings
from rosejax.geometry.warp import backproject
from rosejax.core.keyframes import (
    background_depth,
    occlusion_transfer,
    previous_slot,
    slot_weights,
)
from rosejax.core.losses import occlusion_loss, semantic_consistency_loss, weighted_l1
from rosejax.backend.reseed import SEED_OPACITY_LOGIT, SEED_SIZE_FACTOR
from rosejax.raster import render_with_capacity
from rosejax.core.state import (
    GaussianPool,
    KeyframeRing,
    SlamState,
    insert_gaussians,
    push_keyframe,
    renderable,
    without_features,
)
from rosejax.core.tracking import Targets, TrackingConfig, track_level
from rosejax.core.types import Camera, Gaussians

#: the defaults of the config's ``mapping`` section: the one source of StepParams' defaults
_MAPPING = MappingSettings()


@dataclasses.dataclass(frozen=True)
class StepParams:
    """Static settings of the step (hashable: a change re-compiles)."""

    tracking: TrackingConfig = TrackingConfig()
    #: intersection-buffer size at the working resolution (levels get it scaled by 1/f^2)
    capacity: int = 1 << 18
    #: spawn one Gaussian per seed_stride x seed_stride pixel block at most
    seed_stride: int = _MAPPING.seed_stride
    #: a pixel spawns where the rendered alpha is below this ...
    densify_tau: float = _MAPPING.densify_tau
    #: ... or where the pseudo-depth is in front of this fraction of the rendered depth
    densify_depth_ratio: float = _MAPPING.densify_depth_ratio
    #: pseudo-depth confidence a pixel needs to spawn a Gaussian
    seed_min_confidence: float = _MAPPING.seed_min_confidence
    lr_means: float = _MAPPING.lr_means
    lr_log_scales: float = _MAPPING.lr_log_scales
    lr_quats: float = _MAPPING.lr_quats
    lr_opacity_logits: float = _MAPPING.lr_opacity_logits
    lr_colors: float = _MAPPING.lr_colors
    lr_features: float = _MAPPING.lr_features
    w_depth: float = _MAPPING.w_depth
    #: fraction of the mapping iterations spent on the newest keyframe (the rest: random ring slots)
    newest_fraction: float = _MAPPING.newest_fraction
    prune_opacity: float = _MAPPING.prune_opacity
    prune_relative_size: float = _MAPPING.prune_relative_size
    #: a Gaussian in front of this fraction of a confident keyframe pseudo-depth is a floater
    floater_ratio: float = 0.5
    floater_min_confidence: float = 0.5
    #: L_sem (Eq. 11): feature L1 of the mapped keyframe against its semantic target
    w_sem: float = _MAPPING.w_sem
    #: L_sc (Eq. 9): semantic consistency with the previous ring keyframe (0: no second render)
    w_sc: float = _MAPPING.w_sc
    #: L_sc renders the previous keyframe at 1/sc_factor resolution ...
    sc_factor: int = _MAPPING.sc_factor
    #: ... on every sc_every-th mapping iteration; False: L_sc's gradient reaches the Gaussians
    #: through the mapped keyframe's render only (j's render is a constant: no second backward)
    sc_every: int = _MAPPING.sc_every
    sc_prev_grad: bool = _MAPPING.sc_prev_grad
    #: occlusion buffer, occlusion-weighted keyframe sampling and L_occ (off: uniform, no L_occ)
    occlusion_aware: bool = _MAPPING.occlusion_aware
    #: L_occ (Eq. 8): colour + depth L1 on the mapped keyframe's occlusion buffer
    w_occ: float = _MAPPING.w_occ
    #: a ring slot is drawn in proportion to 1 + occ_gain x (its occluded-area fraction)
    occ_gain: float = _MAPPING.occ_gain
    #: the map's rendered depth stands for the background behind a mover where alpha >= this
    occ_min_alpha: float = 0.5

    def learning_rates(self) -> dict[str, float]:
        return {f.name: getattr(self, f"lr_{f.name}") for f in dataclasses.fields(Gaussians)}

    def level_capacity(self, factor: int) -> int:
        """The intersection buffer of a render at 1/factor of the working size: the full one.
        Intersections do not shrink with the area (a Gaussian covers at least one 16-px tile at
        any scale): teddy's map needs 0.55x the full count at 1/2 and 0.41x at 1/4, not 1/4 and
        1/16, and a buffer's size costs nothing measurable (the C kernel walks the count)."""
        return self.capacity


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
    features: Float[Array, "H W d"]  # low-dim semantic target (d = the Gaussians' feature_dim; zeros: none)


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
    #: pixels newly recorded in the ring's occlusion buffer at this keyframe
    n_occluded: Int[Array, ""]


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
                     params: StepParams, features=None) -> tuple[Gaussians, Bool[Array, " G"]]:
    """A candidate Gaussian per grid pixel and whether it is spawned (densification rule); it
    takes the colour and the semantic feature (``features`` (H, W, d); None: d = 0) of its pixel."""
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
        features=jnp.zeros((n, 0), jnp.float32) if features is None else features[v, u],
    )
    return g, valid


def spawn(pool: GaussianPool, camera: Camera, w2c, rgb, depth, confidence, static, params: StepParams, anchor=-1,
          features=None, render=None):
    """Add the densification Gaussians of one keyframe (pure). ``features`` (H, W, d): the
    semantic target (None: zeros); ``render``: the pool's render at ``w2c`` when the caller has
    it. Returns (pool, n_spawned, overflow)."""
    out = render_with_capacity(pool.renderable(w2c, camera), w2c, camera, capacity=params.capacity) \
        if render is None else render
    d_feat = pool.gaussians.features.shape[1]
    if features is None:
        features = jnp.zeros((camera.height, camera.width, d_feat), jnp.float32)
    cand, valid = spawn_candidates(camera, w2c, rgb, depth, confidence, static, out.alpha, out.depth, params,
                                   features)
    order = jnp.argsort(~valid, stable=True)  # spawned candidates first (insertion takes a prefix)
    cand = jax.tree_util.tree_map(lambda x: x[order], cand)
    n_new = jnp.sum(valid).astype(jnp.int32)
    return insert_gaussians(pool, cand, n_new, anchor), n_new, out.overflow


class RingView(eqx.Module):
    """One ring slot, as the mapping loss reads it."""

    w2c: Float[Array, "4 4"]
    rgb: Float[Array, "H W 3"]
    depth: Float[Array, "H W"]
    confidence: Float[Array, "H W"]
    static: Float[Array, "H W"]
    features: Float[Array, "H W d"]
    occluded: Float[Array, "H W"]


def _view(ring: KeyframeRing, k) -> RingView:
    return RingView(ring.w2c[k], ring.images[k], ring.depths[k], ring.confidences[k],
                 (~ring.masks[k]).astype(jnp.float32), ring.features[k], ring.occluded[k].astype(jnp.float32))


def mapping_loss(gaussians: Gaussians, active, camera: Camera, view: RingView, prev_w2c, prev_static, do_sc,
                  params: StepParams):
    """Paper Eq. 13 on one ring keyframe (see the module doc). ``prev_*``: the previous ring
    keyframe j of L_sc, used when ``do_sc``. Returns (loss, overflow)."""
    out = render_with_capacity(renderable(gaussians, active, view.w2c, camera), view.w2c, camera,
                               capacity=params.capacity)
    static = view.static
    loss = weighted_l1(out.color, view.rgb, static)
    loss = loss + params.w_depth * weighted_l1(out.depth, view.depth, static * view.confidence * (view.depth > 0))
    if params.w_sem > 0:
        loss = loss + params.w_sem * weighted_l1(out.features, view.features, static)
    if params.occlusion_aware and params.w_occ > 0:
        loss = loss + params.w_occ * occlusion_loss(out.color, out.depth, view.rgb, view.depth, view.confidence,
                                                    view.occluded, static, params.w_depth)
    overflow = out.overflow
    if params.w_sc > 0:
        f = params.sc_factor
        cam_j = camera if f == 1 else camera.scaled(max(1, camera.width // f), max(1, camera.height // f))

        def l_sc():
            g_j = gaussians if params.sc_prev_grad else jax.lax.stop_gradient(gaussians)
            out_j = render_with_capacity(renderable(g_j, active, prev_w2c, cam_j), prev_w2c, cam_j,
                                         capacity=params.level_capacity(f))
            T_jt = prev_w2c @ jnp.linalg.inv(view.w2c)
            sc = semantic_consistency_loss(out.features, out.depth, out.alpha, static, camera.K, out_j.features,
                                           out_j.alpha, prev_static, camera.K, T_jt, tau_sil=params.tracking.tau_sil)
            return sc, out_j.overflow

        sc, ovf_j = jax.lax.cond(do_sc, l_sc, lambda: (jnp.float32(0.0), jnp.bool_(False)))
        loss, overflow = loss + params.w_sc * sc, overflow | ovf_j
    return loss, overflow


def _optimizer(params: StepParams) -> optax.GradientTransformation:
    labels = Gaussians(*(f.name for f in dataclasses.fields(Gaussians)))
    return optax.multi_transform({k: optax.adam(lr) for k, lr in params.learning_rates().items()}, labels)


def map_iterations(pool: GaussianPool, ring: KeyframeRing, camera: Camera, n_iters, key, params: StepParams):
    """``n_iters`` Adam steps over ring keyframes: the newest with probability newest_fraction,
    else a filled slot drawn by :func:`rosejax.core.keyframes.slot_weights` (occ_gain 0 or
    occlusion_aware off: uniform). Returns (pool, last loss, overflow)."""
    opt = _optimizer(params)
    newest = (ring.head - 1) % ring.size
    gain = params.occ_gain if params.occlusion_aware else 0.0
    p_other = slot_weights(ring.frame_ids, ring.occluded_area, camera.width * camera.height, gain)
    grad_fn = jax.value_and_grad(mapping_loss, has_aux=True)

    def body(i, carry):
        g, opt_state, _, overflow = carry
        k1, k2 = jax.random.split(jax.random.fold_in(key, i))
        other = jax.random.choice(k1, ring.size, p=p_other)
        slot = jnp.where(jax.random.uniform(k2) < params.newest_fraction, newest, other)
        prev, has_prev = previous_slot(ring.frame_ids, slot)
        # L_sc is exactly 0 while every feature is 0: skip the second render then
        do_sc = has_prev & (i % params.sc_every == 0) & jnp.any(g.features != 0) if params.w_sc > 0 else False
        (loss, ovf), grads = grad_fn(g, pool.active, camera, _view(ring, slot), ring.w2c[prev],
                                     (~ring.masks[prev]).astype(jnp.float32), do_sc, params)
        updates, opt_state = opt.update(grads, opt_state, g)
        return optax.apply_updates(g, updates), opt_state, loss, overflow | ovf

    g0 = pool.gaussians
    g, _, loss, overflow = jax.lax.fori_loop(0, n_iters, body, (g0, opt.init(g0), jnp.float32(jnp.nan), jnp.bool_(False)))
    return pool.with_gaussians(g), loss, overflow


def update_occlusion(ring: KeyframeRing, camera: Camera, slot_t, mask_t, w2c_t, render_depth, render_alpha,
                     pseudo_depth, params: StepParams) -> tuple[KeyframeRing, Int[Array, ""]]:
    """OR into the ring's occlusion buffer the pixels of every other filled slot that show what
    keyframe t (in ``slot_t``) hides behind its motion mask ``mask_t`` (see
    :mod:`rosejax.core.keyframes`). Returns (ring, number of newly marked pixels)."""
    bg = background_depth(render_depth, render_alpha, pseudo_depth, (~mask_t).astype(jnp.float32),
                          params.occ_min_alpha)
    targets = (ring.frame_ids >= 0) & (jnp.arange(ring.size) != slot_t)
    hit = occlusion_transfer(mask_t, bg, w2c_t, ring.w2c, ring.masks, targets, camera.K)
    n_new = jnp.sum(hit & ~ring.occluded).astype(jnp.int32)
    return ring.with_occluded(ring.occluded | hit), n_new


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
    mask = inputs.static < 0.5
    slot_t = state.keyframes.head
    ring = push_keyframe(state.keyframes, inputs.rgb, inputs.depth, inputs.confidence, mask, w2c,
                         inputs.timestamp, inputs.frame_id, inputs.features)
    # spawning and the occlusion transfer read alpha and depth only
    out = render_with_capacity(without_features(state.pool.renderable(w2c, state.camera)), w2c, state.camera,
                               capacity=params.capacity)
    pool, n_new, ovf1 = spawn(state.pool, state.camera, w2c, inputs.rgb, inputs.depth, inputs.confidence,
                              inputs.static, params, inputs.frame_id, features=inputs.features, render=out)
    n_occ = jnp.int32(0)
    if params.occlusion_aware:  # (skipped at run time for a keyframe without a mover)
        ring, n_occ = jax.lax.cond(
            jnp.any(mask), lambda: update_occlusion(ring, state.camera, slot_t, mask, w2c, out.depth, out.alpha,
                                                    inputs.depth, params), lambda: (ring, jnp.int32(0)))
    pool, loss, ovf2 = map_iterations(pool, ring, state.camera, inputs.map_iters, inputs.key, params)
    bad = prune_rule(pool, ring, params) | floaters(pool, state.camera, w2c, inputs.depth, inputs.confidence, params)
    pool = pool.with_active(pool.active & ~bad)
    return pool, ring, loss, n_new, jnp.sum(bad).astype(jnp.int32), ovf1 | ovf2, n_occ


@functools.partial(jax.jit, static_argnames=("params",))
def slam_step(state: SlamState, inputs: StepInputs, params: StepParams) -> tuple[SlamState, StepOutputs]:
    """Track ``inputs`` against ``state``'s map; for a keyframe, update the map (see module doc)."""
    nan = jnp.float32(jnp.nan)
    w2c, affine, t_loss, t_iters, t_ovf = jax.lax.cond(
        inputs.track, lambda: _track(state, inputs, params),
        lambda: (inputs.w2c_guess, inputs.affine_guess, nan, jnp.int32(0), jnp.bool_(False)))

    def no_update():
        return state.pool, state.keyframes, nan, jnp.int32(0), jnp.int32(0), jnp.bool_(False), jnp.int32(0)

    pool, ring, m_loss, n_new, n_pruned, m_ovf, n_occ = jax.lax.cond(
        inputs.keyframe, lambda: _keyframe_update(state, inputs, w2c, params), no_update)
    fid = inputs.frame_id
    new_state = SlamState(pool=pool, camera=state.camera, w2c=state.w2c.at[fid].set(w2c),
                          affine=state.affine.at[fid].set(affine), keyframes=ring,
                          n_frames=jnp.maximum(state.n_frames, fid + 1), depth_scale=state.depth_scale)
    out = StepOutputs(w2c=w2c, affine=affine, track_loss=t_loss, track_iters=t_iters, map_loss=m_loss,
                      n_active=jnp.sum(pool.active).astype(jnp.int32), n_spawned=n_new, n_pruned=n_pruned,
                      overflow=t_ovf | m_ovf, n_occluded=n_occ)
    return new_state, out


def max_spawn(camera: Camera, params: StepParams) -> int:
    """The most Gaussians one keyframe can spawn (the host keeps this many slots free)."""
    return len(seed_grid(camera.height, camera.width, params.seed_stride)[0])
