"""The online stages: start-up (camera, first keyframe, semantic model) and the per-frame front
end (flow, PnP, motion mask, keyframe decision, the jitted slam_step).

``start(ctx) -> RunState``, ``process_frame(ctx, s, t) -> RunState``, ``finish(ctx, s)``: each
takes the state and returns a new one; nothing is carried in closures or globals. Host-side (and
why): OpenCV DIS flow and RANSAC PnP (no JAX equivalent); the keyframe decision and the keyframe
pseudo-depth (data-dependent control flow on flow statistics); growing the Gaussian capacity and
the intersection buffer (they change array shapes, i.e. re-compile). Everything that touches the
map is in the step. Deterministic: fixed RANSAC seeds, PRNG keys derived from the frame index.
"""

from __future__ import annotations

import dataclasses
import time

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from rosejax.backend.carving import carving_depth, seen_through
from rosejax.backend.tracks import grid_observations, point_in_mask
from rosejax.core.state import grow, init_state
from rosejax.core.step import StepInputs, StepOutputs, StepParams, max_spawn, slam_step
from rosejax.core.tracking import TrackingConfig, pyramid_targets
from rosejax.core.types import Camera
from rosejax.errors import InputError
from rosejax.frontend import depth as frontend
from rosejax.frontend import flow as flowmod
from rosejax.frontend.masks import MotionMasker, anchored_in_mask
from rosejax.pipeline.context import Context, prior_depth
from rosejax.pipeline.records import FrontEnd, Keyframe, KeyframeStore, Poses, RunState, invert
from rosejax.pipeline.startup import estimate_camera, first_keyframe_depth, semantic_model
from rosejax.backend.views import map_view, mask_camera
from rosejax.raster import capacity_for

#: seed of OpenCV's global random generator for a run (PnP / F RANSAC): runs are repeatable
RANSAC_SEED: int = 0
#: the intersection buffer stops doubling here (2^28 entries: ~3 GB of buffers)
MAX_CAPACITY: int = 1 << 28
#: a tracking step whose loss exceeds this multiple of the running median is reported ...
LOSS_ALARM_FACTOR: float = 3.0
#: ... the median of the last LOSS_WINDOW finite losses, once more than LOSS_MIN_HISTORY are known
LOSS_WINDOW: int = 50
LOSS_MIN_HISTORY: int = 10
#: online free-space carving: a keyframe carves with its pixels of at least this pseudo-depth
#: confidence (static ones only; a property of the depth filter's confidence scale) ...
CARVE_MIN_CONFIDENCE: float = 0.5
#: ... each taking the least depth within this many pixels (at REFERENCE_WIDTH; depth edges) ...
CARVE_EDGE_PX: float = 2.0
#: ... and a new keyframe's Gaussians are tested against this many earlier keyframes (memory bound)
CARVE_KEYFRAMES: int = 8


def step_inputs(rgb_u8, depth, conf, static, camera: Camera, cfg_t: TrackingConfig, w2c_guess, affine, *,
                track: bool, keyframe: bool, map_iters: int, frame_id: int, timestamp: float, track_depth: bool,
                features=None, feature_dim: int = 1) -> StepInputs:
    """One step's StepInputs. ``features`` (H, W, d): the frame's low-dimensional semantic target
    (d = the Gaussians' feature_dim); None: zeros (H, W, feature_dim), and no tracking L_sem.
    The tracking levels carry the features only when ``cfg_t.w_sem > 0``."""
    rgb = rgb_u8.astype(np.float32) / 255.0
    h, w = rgb.shape[:2]
    feats = np.zeros((h, w, feature_dim), np.float32) if features is None else np.asarray(features, np.float32)
    track_feats = feats if features is not None and cfg_t.w_sem > 0 else None
    levels = []
    for f in cfg_t.levels:
        _, tgt = pyramid_targets(rgb, static, depth if track_depth else None, conf if track_depth else None,
                                 track_feats, camera, f)
        levels.append(tgt)
    return StepInputs(levels=tuple(levels), rgb=jnp.asarray(rgb), depth=jnp.asarray(depth), confidence=jnp.asarray(conf),
                      static=jnp.asarray(static, jnp.float32), w2c_guess=jnp.asarray(w2c_guess, jnp.float32),
                      affine_guess=jnp.asarray(affine, jnp.float32), track=jnp.bool_(track),
                      keyframe=jnp.bool_(keyframe), map_iters=jnp.int32(map_iters), frame_id=jnp.int32(frame_id),
                      timestamp=jnp.float32(timestamp), key=jax.random.PRNGKey(frame_id), features=jnp.asarray(feats))


def run_step(ctx: Context, s: RunState, inputs: StepInputs, keyframe: bool) -> tuple[RunState, StepOutputs]:
    """slam_step with the host-side buffer management: enough free Gaussian slots for a
    keyframe's spawn (doubling the pool), and the intersection buffer doubled on overflow."""
    slam, capacity = s.slam, s.capacity
    if keyframe:
        need = int(jnp.sum(slam.pool.active)) + max_spawn(s.camera, ctx.params)
        if need > slam.pool.capacity:
            slam = eqx.tree_at(lambda x: x.pool, slam, grow(slam.pool, need))
    while True:
        new, out = slam_step(slam, inputs, step_params_at(ctx, capacity))
        if not bool(out.overflow):
            jax.block_until_ready(out.w2c)
            return dataclasses.replace(s, slam=new, capacity=capacity), out
        if capacity >= MAX_CAPACITY:
            raise InputError(f"frame {int(inputs.frame_id)}: more than {MAX_CAPACITY} Gaussian-tile intersections; "
                             "lower data.size or raise mapping.seed_stride")
        capacity *= 2


def step_params_at(ctx: Context, capacity: int) -> StepParams:
    """The step's static parameters with the intersection buffer the run has grown to."""
    return ctx.params if capacity == ctx.params.capacity else dataclasses.replace(ctx.params, capacity=capacity)


def encoded_features(ctx: Context, s: RunState, i: int, rgb: np.ndarray):
    """(h, w, d_sem) the provider's features of frame i through the frozen encoder (None: no provider)."""
    if s.semantic is None:
        return None
    from rosejax.features import encode_map

    provider, ae = s.semantic
    return np.asarray(encode_map(ae, jnp.asarray(provider(rgb, i, ctx.seq.stems[i])), ctx.size))


def semantic_target(ctx: Context, s: RunState, i: int, rgb: np.ndarray):
    """A keyframe's mapping target (encoded_features), timed per keyframe."""
    if s.semantic is None:
        return None
    with ctx.log.stage("features_keyframes", "features"):
        return encoded_features(ctx, s, i, rgb)


def start(ctx: Context) -> RunState:
    """Camera (calibration or self-calibration), the first keyframe's pseudo-depth, the semantic
    model, the empty map; then the first frame is masked and mapped as the first keyframe."""
    cv2.setRNGSeed(RANSAC_SEED)  # OpenCV's RANSAC (PnP, F) draws from its global generator
    with ctx.log.stage("init"):
        camera, focal_source, hints = estimate_camera(ctx)
        first, kf_depth, kf_weight, depth_scale = first_keyframe_depth(ctx, camera, hints)
    with ctx.log.stage("features"):
        semantic, feature_dim = semantic_model(ctx, first)
    slam = init_state(camera, ctx.n, int(ctx.cfg["keyframes"]["ring_size"]), feature_dim=feature_dim,
                      capacity=capacity_for(max_spawn(camera, ctx.params)), depth_scale=depth_scale)
    w, h = ctx.size
    s = RunState(slam=slam, capacity=ctx.params.capacity, camera=camera, focal_source=focal_source,
                 depth_scale=depth_scale, keyframes=KeyframeStore(), poses=Poses.empty(ctx.n),
                 front=FrontEnd(kf=first, kf_pose=np.eye(4), kf_depth=kf_depth, kf_weight=kf_weight, prev=(first,),
                                affine=np.zeros(2)),
                 masker=MotionMasker(np.asarray(camera.K, np.float64), (w, h), ctx.mcfg), semantic=semantic,
                 feature_dim=feature_dim)
    s, mask0 = motion_mask(ctx, s, first, ctx.cache.rgb(first), np.eye(4))
    static0 = (~mask0).astype(np.float32)
    s, out = add_keyframe(ctx, s, first, np.eye(4), kf_depth, kf_weight, track=False,
                          iters=int(ctx.cfg["mapping"]["init_iters"]), static=static0)
    s = dataclasses.replace(s, poses=s.poses.with_frame(first, np.eye(4), first, np.eye(4)),
                            front=dataclasses.replace(s.front, kf_weight=kf_weight * static0))
    ctx.log(f"frame {first}: first keyframe, {int(out.n_active)} Gaussians")
    return track_before_start(ctx, s, first, static0)


def track_before_start(ctx: Context, s: RunState, first: int, static0: np.ndarray) -> RunState:
    """Poses and masks of the frames before the first keyframe (the camera waited or only turned
    until the map could start), from frame first - 1 back to 0.

    Pose: PnP of the flow from the first keyframe against its pseudo-depth (tracking back from the
    map, as the forward frames are tracked); where PnP fails (the view has left the keyframe's),
    the rotation of the homography of the flow from the frame after it, chained (near-pure
    rotation: the reason such frames have no parallax). Each frame's reference is the first
    keyframe, so the back end moves it with that keyframe; PnP-tracked frames join its bundle
    adjustment views. Masks: a second masker fed in reverse, frame first - k as first + k, so that
    its window, tracks and ages run forward in time as it expects."""
    if first <= 0:
        return s
    from rosejax.init.twoview import rotation_between

    K = np.asarray(s.camera.K, np.float64)
    kf_rgb = ctx.cache.rgb(first)
    depth, weight = s.front.kf_depth, s.front.kf_weight
    main_masker, main_log = s.masker, s.mask_log
    pre = type(main_masker)(K, ctx.size, ctx.mcfg)
    pre.add_keyframe(first, kf_rgb, depth * static0, np.eye(4))
    s = dataclasses.replace(s, masker=pre, mask_log=())
    s, _ = motion_mask(ctx, s, first, kf_rgb, np.eye(4))  # the keyframe opens the reversed window
    poses, views = s.poses, dict(s.front.extra_views)
    w2c_next, rgb_next, n_pnp, n_rot = np.eye(4), kf_rgb, 0, 0
    for t in range(first - 1, -1, -1):
        rgb = ctx.cache.rgb(t)
        if rgb is None:
            continue
        with ctx.log.stage("flow", "flow"):
            fl = flowmod.flow_with_check(kf_rgb, rgb, preset=ctx.cfg["flow"]["preset"], dis=ctx.dis)
            guess = frontend.pnp_guess(depth, weight, fl, K, w2c_next)  # the keyframe is the world frame
            if guess.ok:
                w2c, n_pnp = guess.T_rt, n_pnp + 1
            else:
                R = rotation_between(rgb_next, rgb, K, preset=ctx.cfg["flow"]["preset"], dis=ctx.dis)
                R4 = np.eye(4)
                R4[:3, :3] = np.eye(3) if R is None else R
                w2c, n_rot = R4 @ w2c_next, n_rot + 1
        s, mask_t = motion_mask(ctx, s, 2 * first - t, rgb, w2c)
        if ctx.uses_ba and guess.ok:
            g_obs, g_use = grid_observations(fl)
            g_use = g_use & ~point_in_mask(mask_t, g_obs)  # not on a mover in t
            views[first] = views.get(first, ()) + ((t, g_obs, g_use),)
        poses = poses.with_frame(t, w2c, first, np.eye(4))
        w2c_next, rgb_next = w2c, rgb
    before = {2 * first - e["frame"]: e for e in s.mask_log if e["frame"] != first}
    for v, m in pre.masks.items():
        if v > first:
            main_masker.masks[2 * first - v] = m
    log = tuple(dict(before[t], frame=t) for t in sorted(before)) + main_log
    ctx.log(f"frames 0-{first - 1} before the first keyframe: {n_pnp} tracked back from it by PnP, {n_rot} "
            "posed by rotation from homographies")
    return dataclasses.replace(s, masker=main_masker, mask_log=log, poses=poses,
                               front=dataclasses.replace(s.front, extra_views=views))


def add_keyframe(ctx: Context, s: RunState, i: int, w2c_guess, depth, weight, *, track: bool, iters: int,
                 static) -> tuple[RunState, StepOutputs]:
    """Map frame i as a keyframe (the step tracks it when ``track``, spawns and runs ``iters``
    mapping iterations), store it, carve what it sees through and offer it to the masker."""
    rgb = ctx.cache.rgb(i)
    conf = frontend.confidence_from_weight(weight) if ctx.mode == "monocular" else (depth > 0).astype(np.float32)
    conf = conf * static  # a mover's pseudo-depth is meaningless
    inp = step_inputs(rgb, depth, conf, static, s.camera, ctx.params.tracking, w2c_guess, s.front.affine, track=track,
                      keyframe=True, map_iters=iters, frame_id=i, timestamp=float(ctx.seq.timestamps[i]),
                      track_depth=ctx.mode != "monocular", features=semantic_target(ctx, s, i, rgb),
                      feature_dim=s.feature_dim)
    with ctx.log.stage("step_map", "keyframe"):
        s, out = run_step(ctx, s, inp, True)
    s = dataclasses.replace(s, keyframes=s.keyframes.added(Keyframe(i, np.asarray(inp.rgb), depth, conf, static)))
    w2c = np.asarray(out.w2c, np.float64)
    if float(ctx.cfg["mapping"]["carve"]) > 0:
        s = carve_seen_through(ctx, s, i, w2c, depth, conf)
    s.masker.add_keyframe(i, rgb, depth * static, w2c)
    return dataclasses.replace(s, front=dataclasses.replace(s.front, affine=np.asarray(out.affine, np.float64))), out


def carve_seen_through(ctx: Context, s: RunState, i: int, w2c_k: np.ndarray, depth, conf) -> RunState:
    """Online free-space carving (backend.carving.seen_through) after keyframe i was mapped: its
    confident pseudo-depth (``conf`` is zero on its mask) against the Gaussians of the others,
    the last CARVE_KEYFRAMES keyframes' against those it spawned."""
    w, h = ctx.size
    front = s.front
    views = front.carve_views
    d_k = carving_depth(depth, conf, CARVE_MIN_CONFIDENCE, max(0, int(round(CARVE_EDGE_PX * ctx.px))))
    Ts = np.stack([T for T, _ in views]) if views else np.zeros((0, 4, 4))
    ds = np.stack([d for _, d in views]) if views else np.zeros((0, h, w), np.float32)
    pool = s.pool
    hit = seen_through(pool.gaussians.means, pool.anchor, jnp.int32(i), jnp.asarray(w2c_k, jnp.float32),
                       jnp.asarray(d_k), jnp.asarray(Ts, jnp.float32), jnp.asarray(ds), jnp.asarray(s.camera.K, jnp.float32),
                       jnp.float32(float(ctx.cfg["mapping"]["carve"])))
    hit = hit & pool.active
    slam = eqx.tree_at(lambda x: x.pool, s.slam, pool.with_active(pool.active & ~hit))
    views = (tuple(views) + ((w2c_k, d_k),))[-CARVE_KEYFRAMES:]
    front = dataclasses.replace(front, carve_views=views, carved=front.carved + int(jnp.sum(hit)))
    return dataclasses.replace(s, slam=slam, front=front)


def motion_mask(ctx: Context, s: RunState, t: int, rgb: np.ndarray, w2c_guess) -> tuple[RunState, np.ndarray]:
    """M_t, with the static map's depth and colour at the guessed pose (rigid-flow test, track
    check); earlier masks the masker grew (backfill) are applied everywhere they live."""
    with ctx.log.stage("mask_online", "mask"):
        d_map = c_map = None
        if ctx.mcfg.enabled and int(jnp.sum(s.pool.active)) > 0:
            # at masks.map_scale of the working size (the masker resizes it): the intersection
            # buffer shrinks with the area, so does the render's cost
            cam_mask = mask_camera(s.camera, ctx.mcfg)
            cap = capacity_for(int(s.capacity * (cam_mask.width / s.camera.width) ** 2))
            w2c = jnp.asarray(w2c_guess, jnp.float32)
            d_map, c_map, over = map_view(s.pool, w2c, cam_mask, cap)
            if bool(over):
                d_map, c_map, _ = map_view(s.pool, w2c, cam_mask, s.capacity)
            d_map, c_map = np.asarray(d_map), np.asarray(c_map).astype(np.uint8)
        person = ctx.person(rgb) if ctx.person is not None else None
        res = s.masker(t, rgb, w2c_guess, d_map, c_map, person)
    res.stats["ms"] = ctx.log.frame_ms["mask"][-1]
    s = dataclasses.replace(s, mask_log=s.mask_log + (dict(frame=t, **res.stats),))
    if res.changed:
        s = apply_mask_edits(ctx, s, res.changed, mask_confidence=False, poses=s.poses.c2w)
    return s, res.mask


def apply_mask_edits(ctx: Context, s: RunState, changed: dict, *, mask_confidence: bool, poses,
                     camera: Camera | None = None, log: bool = True) -> RunState:
    """New masks for earlier frames (``changed``: frame -> (H, W) bool dynamic), applied wherever a
    frame's mask lives: a keyframe's static mask (and, ``mask_confidence``, its pseudo-depth
    confidence), the Gaussians it seeded inside the new mask (removed; ``poses[f]`` is frame f's
    camera-to-world), the step's keyframe ring."""
    K = jnp.asarray(np.asarray((camera or s.camera).K), jnp.float32)
    store, pool, removed = s.keyframes, s.pool, 0
    active = pool.active
    for f in store.frames:
        if f not in changed:
            continue
        store = store.with_static(f, (~changed[f]).astype(np.float32), mask_confidence=mask_confidence)
        sel = anchored_in_mask(pool.gaussians.means, pool.anchor, jnp.int32(f), jnp.asarray(invert(poses[f]), jnp.float32),
                               K, jnp.asarray(changed[f]))
        removed += int(jnp.sum(sel & active))
        active = active & ~sel
    pool = pool.with_active(active)
    ring = s.slam.keyframes
    for slot, fid in enumerate(np.asarray(ring.frame_ids)):
        if int(fid) in changed:
            ring = eqx.tree_at(lambda r: r.masks, ring, ring.masks.at[slot].set(jnp.asarray(changed[int(fid)])))
    slam = eqx.tree_at(lambda x: (x.pool, x.keyframes), s.slam, (pool, ring))
    if removed and log:
        ctx.log(f"backfill: masks of {len(changed)} earlier frames grew; {removed} Gaussians seeded on the mover removed")
    return dataclasses.replace(s, keyframes=store, slam=slam)


def pose_guess(ctx: Context, s: RunState, t: int, rgb: np.ndarray):
    """DIS flow from the reference keyframe, then PnP against its pseudo-depth from a constant-
    velocity start. -> (flow, PnP guess, w2c guess)."""
    f = s.front
    with ctx.log.stage("flow", "flow"):
        fl = flowmod.flow_with_check(ctx.cache.rgb(f.kf), rgb, preset=ctx.cfg["flow"]["preset"], dis=ctx.dis)
        c2w = s.poses.c2w
        w2c_prev = invert(c2w[f.prev[-1]])
        w2c_cv = (w2c_prev @ c2w[f.prev[-2]]) @ w2c_prev if len(f.prev) >= 2 else w2c_prev
        K = np.asarray(s.camera.K, np.float64)
        guess = frontend.pnp_guess(f.kf_depth, f.kf_weight, fl, K, w2c_cv @ f.kf_pose)
    return fl, guess, guess.T_rt @ invert(f.kf_pose)


def keyframe_due(ctx: Context, kf: int, t: int, fl, pnp_ok: bool) -> bool:
    """The keyframe policy: frame t becomes a keyframe when the median flow from keyframe ``kf``
    exceeds keyframes.flow_px (at REFERENCE_WIDTH), after keyframes.max_gap frames, when PnP
    failed, and at the last frame."""
    kc = ctx.cfg["keyframes"]
    return (frontend.median_flow(fl) > kc["flow_px"] * ctx.px or t - kf >= kc["max_gap"] or not pnp_ok
            or t == ctx.n - 1)


def keyframe_depth(ctx: Context, s: RunState, t: int, fl, guess, is_kf: bool):
    """The new keyframe's pseudo-depth and its filter weight: the depth filter carried along the
    flow (monocular) or the sensor / prior depth (None when frame t has none: no keyframe yet)."""
    if not is_kf:
        return None, None
    if ctx.mode == "monocular":
        K = np.asarray(s.camera.K, np.float64)
        return frontend.fuse_keyframe_depth(s.front.kf_depth, s.front.kf_weight, fl, guess.T_rt, K)
    depth = prior_depth(ctx, t)
    if depth is None:
        return None, None
    return depth, np.where(depth > 0, frontend.DEPTH_CARRY_CAP, 0.0).astype(np.float32)


def track_frame(ctx: Context, s: RunState, t: int, rgb, fl, guess, w2c_guess, static_t) -> tuple[RunState, StepOutputs]:
    """A non-keyframe: its flow observations go to the bundle adjustment, and the step refines its
    pose photometrically where asked (tracking.every_frame, or PnP failed)."""
    w, h = ctx.size
    if ctx.uses_ba:
        g_obs, g_use = grid_observations(fl)
        g_use = g_use & ~point_in_mask(static_t < 0.5, g_obs)  # not on a mover in t
        views = dict(s.front.extra_views)
        views[s.front.kf] = views.get(s.front.kf, ()) + ((t, g_obs, g_use),)
        s = dataclasses.replace(s, front=dataclasses.replace(s.front, extra_views=views))
    d_track = prior_depth(ctx, t) if ctx.mode != "monocular" else None
    dz = np.zeros((h, w), np.float32) if d_track is None else d_track
    # the photometric refinement of a non-keyframe only feeds the bundle adjustment's start
    # (which re-estimates it); by default it runs on keyframes and when PnP failed
    track = bool(ctx.cfg["tracking"]["every_frame"]) or not guess.ok
    inp = step_inputs(rgb, dz, (dz > 0).astype(np.float32), static_t, s.camera, ctx.params.tracking, w2c_guess,
                      s.front.affine, track=track, keyframe=False, map_iters=0, frame_id=t,
                      timestamp=float(ctx.seq.timestamps[t]), track_depth=d_track is not None, feature_dim=s.feature_dim)
    with ctx.log.stage("step_track", "track"):
        s, out = run_step(ctx, s, inp, False)
    return dataclasses.replace(s, front=dataclasses.replace(s.front, affine=np.asarray(out.affine, np.float64))), out


def checked_pose(ctx: Context, front: FrontEnd, t: int, out: StepOutputs, guess, w2c_guess) -> tuple[FrontEnd, np.ndarray, float]:
    """The step's pose, unless its tracking loss is an outlier against the recent median (then
    PnP's, when PnP succeeded). -> (front end with the loss history, w2c, loss)."""
    w2c_t = np.asarray(out.w2c, np.float64)
    loss = float(out.track_loss)
    if not np.isfinite(loss):
        return front, w2c_t, loss
    ref_loss = float(np.median(front.losses)) if len(front.losses) > LOSS_MIN_HISTORY else None
    poor = ref_loss is not None and loss > LOSS_ALARM_FACTOR * ref_loss
    poor_since = front.poor_since
    if poor and poor_since is None:
        poor_since = t
        ctx.log(f"warning: frame {t}: tracking loss {loss:.4f} is {loss / ref_loss:.1f}x the recent median "
                "(occlusion, blur or a poor map view); PnP on the flow keeps the pose")
    elif not poor and poor_since is not None:
        ctx.log(f"frame {t}: tracking loss back to normal after {t - poor_since} frames")
        poor_since = None
    if poor and guess.ok:
        w2c_t = w2c_guess  # the photometric refinement is not trusted against a poor view
    return dataclasses.replace(front, losses=(front.losses + (loss,))[-LOSS_WINDOW:], poor_since=poor_since), w2c_t, loss


def process_frame(ctx: Context, s: RunState, t: int) -> RunState:
    """Frame t: pose guess, motion mask, keyframe decision, then the step (keyframe: track, spawn,
    map; otherwise track only), and the trajectory."""
    rgb = ctx.cache.rgb(t)
    if rgb is None:
        return s
    fl, guess, w2c_guess = pose_guess(ctx, s, t, rgb)
    if not guess.ok:
        s = dataclasses.replace(s, front=dataclasses.replace(s.front, failures=s.front.failures + (t,)))
        ctx.log(f"warning: frame {t}: PnP against keyframe {s.front.kf} failed ({guess.inliers} inliers); "
                "tracking from constant velocity and making it a keyframe")
    s, mask_t = motion_mask(ctx, s, t, rgb, w2c_guess)
    static_t = (~mask_t).astype(np.float32)
    depth_t, weight_t = keyframe_depth(ctx, s, t, fl, guess, keyframe_due(ctx, s.front.kf, t, fl, guess.ok))
    is_kf = depth_t is not None
    if is_kf:
        s, out = add_keyframe(ctx, s, t, w2c_guess, depth_t, weight_t, track=True,
                              iters=int(ctx.cfg["mapping"]["iters"]), static=static_t)
        weight_t = weight_t * static_t  # PnP of the next frames ignores the mover
    else:
        s, out = track_frame(ctx, s, t, rgb, fl, guess, w2c_guess, static_t)
    front, w2c_t, loss = checked_pose(ctx, s.front, t, out, guess, w2c_guess)
    poses = s.poses.with_frame(t, w2c_t, t if is_kf else front.kf, front.kf_pose)
    if is_kf:
        front = dataclasses.replace(front, kf=t, kf_pose=poses.c2w[t], kf_depth=depth_t, kf_weight=weight_t)
    s = dataclasses.replace(s, poses=poses, front=dataclasses.replace(front, prev=(front.prev + (t,))[-2:]))
    if ctx.progress is not None:
        ctx.progress(t, ctx.n, dict(loss=loss, keyframes=len(s.keyframes), gaussians=int(out.n_active)))
    return s


def finish(ctx: Context, s: RunState) -> RunState:
    """After the last frame: the masker's online masks become the run's mask store; the online
    part's time (every frame tracked, its pose and mask written) is timed as "online"."""
    ctx.log.timings["online"] = time.perf_counter() - ctx.t_start
    if int(s.poses.ok.sum()) < 2:
        raise InputError(f"{ctx.seq.path}: fewer than 2 usable frames")
    if float(ctx.cfg["mapping"]["carve"]) > 0:
        ctx.log(f"online free-space carving: {s.front.carved} Gaussians that a keyframe saw through removed")
    return dataclasses.replace(s, masks=dict(s.masker.masks))
