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
from rosejax.frontend import reloc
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
#: a PnP that holds with fewer inliers than this makes the frame a keyframe (keyframe_due; twice the
#: fewest PnP accepts: the margin before the next frame's PnP fails)
WEAK_TRACKING_INLIERS: int = 2 * frontend.PNP_MIN_INLIERS
#: a blurred frame (keyframes.blur_defer) becomes a keyframe by flow only beyond this x flow_px
BLUR_FLOW_LIMIT: float = 1.5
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
        ctx.log(f"frame {int(inputs.frame_id)}: intersection buffer doubled to {capacity}, step redone")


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


def release_features(s: RunState) -> None:
    """Free the feature provider's model until its next call (``providers.release_model``)."""
    if s.semantic is not None:
        from rosejax.features.providers import release_model

        release_model(s.semantic[0])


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
            # at masks.map_scale of the working size (the masker resizes it)
            d_map, c_map = map_render(ctx, s, w2c_guess, mask_camera(s.camera, ctx.mcfg))
        person = ctx.person(rgb) if ctx.person is not None else None
        res = s.masker(t, rgb, w2c_guess, d_map, c_map, person, fits=ctx.fits)
    res.stats["ms"] = ctx.log.frame_ms["mask"][-1]
    s = dataclasses.replace(s, mask_log=s.mask_log + (dict(frame=t, **res.stats),))
    if res.changed:
        s = apply_mask_edits(ctx, s, res.changed, mask_confidence=False, poses=s.poses.c2w)
    return s, res.mask


def apply_mask_edits(ctx: Context, s: RunState, changed: dict, *, mask_confidence: bool, poses,
                     camera: Camera | None = None, log: bool = True, keep=None) -> RunState:
    """New masks for earlier frames (``changed``: frame -> (H, W) bool dynamic), applied wherever a
    frame's mask lives: a keyframe's static mask (and, ``mask_confidence``, its pseudo-depth
    confidence), the Gaussians it seeded inside the new mask (removed, but for those in ``keep``
    (capacity,) bool; ``poses[f]`` is frame f's camera-to-world), the step's keyframe ring."""
    K = jnp.asarray(np.asarray((camera or s.camera).K), jnp.float32)
    store, pool, removed = s.keyframes, s.pool, 0
    active = pool.active
    for f in store.frames:
        if f not in changed:
            continue
        store = store.with_static(f, (~changed[f]).astype(np.float32), mask_confidence=mask_confidence)
        sel = anchored_in_mask(pool.gaussians.means, pool.anchor, jnp.int32(f), jnp.asarray(invert(poses[f]), jnp.float32),
                               K, jnp.asarray(changed[f]))
        if keep is not None:
            sel = sel & ~keep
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


def keyframe_due(ctx: Context, kf: int, t: int, fl, pnp_ok: bool, inliers: int | None = None,
                 blurred: bool = False) -> bool:
    """The keyframe policy: frame t becomes a keyframe when the median flow from keyframe ``kf``
    exceeds keyframes.flow_px (at REFERENCE_WIDTH), after keyframes.max_gap frames, when PnP
    failed, and at the last frame; with reloc.enabled also when PnP held with fewer than
    WEAK_TRACKING_INLIERS ``inliers`` (the keyframe's depth is running out: a relocalised keyframe
    holds the map's depth only where its render agrees with the frame; without a new keyframe the
    next frames' PnP fails on it). A ``blurred`` frame (keyframes.blur_defer) is due by flow only
    beyond BLUR_FLOW_LIMIT x flow_px: its flows to the frames around it are biased along the
    blur (tum_fr3_teddy's keyframe 114, at 0.70x the recent sharpness, put frame 116 10 cm off
    after the bundle adjustment), so the next, sharper frame takes its place."""
    kc = ctx.cfg["keyframes"]
    weak = inliers is not None and pnp_ok and inliers < WEAK_TRACKING_INLIERS and reloc_settings(ctx)["enabled"]
    flow_px = kc["flow_px"] * ctx.px * (BLUR_FLOW_LIMIT if blurred else 1.0)
    return (frontend.median_flow(fl) > flow_px or t - kf >= kc["max_gap"] or not pnp_ok
            or t == ctx.n - 1 or weak)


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
    map; otherwise track only), and the trajectory. With reloc.enabled, a frame without texture,
    or whose PnP failed and whose tracked pose the map does not confirm (:func:`map_check`), is
    lost (no pose, not masked, not mapped); it and every frame after it try to relocalise
    (:func:`relocalise`)."""
    rgb = ctx.cache.rgb(t)
    if rgb is None:
        return s
    rc = reloc_settings(ctx)
    tex = reloc.texture(rgb)
    if rc["enabled"]:
        why = reloc.textureless(tex, s.front.sharpness, rc["min_contrast"], rc["min_sharpness"])
        if why is not None:
            return lose_frame(ctx, s, t, why)
        if s.front.lost_since is not None:
            return relocalise(ctx, s, t, rgb, tex)
    fl, guess, w2c_guess = pose_guess(ctx, s, t, rgb)
    verdict = None
    if not guess.ok:
        s = dataclasses.replace(s, front=dataclasses.replace(s.front, failures=s.front.failures + (t,)))
        if rc["enabled"]:
            why, verdict = lost_after_pnp_failure(ctx, s, t, rgb, guess, w2c_guess)
            if why is not None:  # lost here: this very frame may relocalise (a cut to a mapped view)
                return relocalise(ctx, lose_frame(ctx, s, t, why, count=False), t, rgb, tex)
            if verdict is not None:  # the map's pose, not constant velocity's, for the step and the depth
                w2c_guess, guess = verdict.w2c, frontend.PoseGuess(verdict.w2c @ s.front.kf_pose, guess.inliers, False)
        ctx.log(f"warning: frame {t}: PnP against keyframe {s.front.kf} failed ({guess.inliers} inliers); "
                "tracking from " + ("the map's pose" if verdict is not None else "constant velocity")
                + " and making it a keyframe")
    s, mask_t = motion_mask(ctx, s, t, rgb, w2c_guess)
    static_t = (~mask_t).astype(np.float32)
    blurred = reloc.blurred(tex, s.front.sharpness, ctx.cfg["keyframes"]["blur_defer"])
    depth_t, weight_t = keyframe_depth(ctx, s, t, fl, guess, keyframe_due(ctx, s.front.kf, t, fl, guess.ok,
                                                                          guess.inliers, blurred))
    if depth_t is not None and verdict is not None and ctx.mode == "monocular":
        # the flow that failed PnP carries little depth: the map's, where it is the better known
        # (else the next frames' PnP fails on this keyframe too, and so on)
        use = (verdict.depth > 0) & (weight_t < frontend.DEPTH_CARRY_CAP)
        depth_t = np.where(use, verdict.depth, depth_t).astype(np.float32)
        weight_t = np.where(use, frontend.DEPTH_CARRY_CAP, weight_t).astype(np.float32)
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
    front = dataclasses.replace(front, sharpness=(front.sharpness + (tex.sharpness,))[-reloc.SHARPNESS_WINDOW:])
    s = dataclasses.replace(s, poses=poses, front=dataclasses.replace(front, prev=(front.prev + (t,))[-2:]))
    if ctx.progress is not None:
        ctx.progress(t, ctx.n, dict(loss=loss, keyframes=len(s.keyframes), gaussians=int(out.n_active)))
    return s


# --- tracking loss and relocalisation (rosejax.frontend.reloc, docs/design/reloc.md) -------------


def reloc_settings(ctx: Context) -> dict:
    """The reloc section (its defaults where the config predates it: a recording's, a checkpoint's)."""
    from rosejax.config.schema import RelocSettings

    r = {**dataclasses.asdict(RelocSettings()), **ctx.cfg.get("reloc", {})}
    reloc.check_settings(r)
    return r


def map_render(ctx: Context, s: RunState, w2c: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """The static map's depth (0: transparent) and colour (uint8) at a pose, for ``camera``
    (smaller than the working size or not: the run's buffer, see StepParams.level_capacity)."""
    cap = s.capacity
    T = jnp.asarray(w2c, jnp.float32)
    while True:
        d, c, over = map_view(s.pool, T, camera, cap)
        if not bool(over) or cap >= MAX_CAPACITY:
            return np.asarray(d), np.asarray(c).astype(np.uint8)
        cap *= 2


def map_check(ctx: Context, s: RunState, rgb: np.ndarray, w2c: np.ndarray) -> reloc.Verdict:
    """A pose of frame ``rgb`` judged against the map (reloc.refine_against_map at the working
    size; the inlier threshold scales with the image's area)."""
    rc = reloc_settings(ctx)
    need = max(frontend.PNP_MIN_INLIERS, int(round(rc["min_inliers"] * ctx.px ** 2)))
    return reloc.refine_against_map(lambda T: map_render(ctx, s, T, s.camera), rgb, w2c, np.asarray(s.camera.K, np.float64),
                                    preset=ctx.cfg["flow"]["preset"], dis=ctx.dis, min_cover=rc["min_cover"],
                                    min_inliers=need, min_zncc=rc["min_zncc"])


def lost_after_pnp_failure(ctx: Context, s: RunState, t: int, rgb: np.ndarray, guess,
                           w2c_guess) -> tuple[str | None, reloc.Verdict | None]:
    """Whether frame t, whose PnP failed, is lost: the step tracks it from the constant-velocity
    guess against the map (a trial: its state is dropped), and the map judges the tracked pose as
    it judges a relocalisation (:func:`map_check`). -> (why it is lost, None when it is not; the
    map's verdict: its refined pose and depth there; None: an empty map)."""
    if int(jnp.sum(s.pool.active)) == 0:
        return None, None
    w, h = ctx.size
    inp = step_inputs(rgb, np.zeros((h, w), np.float32), np.zeros((h, w), np.float32), np.ones((h, w), np.float32),
                      s.camera, ctx.params.tracking, w2c_guess, s.front.affine, track=True, keyframe=False, map_iters=0,
                      frame_id=t, timestamp=float(ctx.seq.timestamps[t]), track_depth=False, feature_dim=s.feature_dim)
    with ctx.log.stage("reloc"):
        _, out = run_step(ctx, s, inp, False)
        w2c = np.asarray(out.w2c, np.float64)
        v = map_check(ctx, s, rgb, w2c if np.all(np.isfinite(w2c)) else w2c_guess)
    if v.accepted:
        ctx.log(f"frame {t}: PnP failed but the map confirms the tracked pose ({v.inliers} inliers against its "
                f"render, ZNCC {v.zncc:.2f}): not lost")
        return None, v
    return (f"PnP against keyframe {s.front.kf} failed ({guess.inliers} inliers) and the map does not confirm the "
            f"tracked pose ({v.inliers} inliers against its render, ZNCC {v.zncc:.2f}, {v.cover:.0%} covered)"), v


def lose_frame(ctx: Context, s: RunState, t: int, why: str, count: bool = True) -> RunState:
    """Frame t is lost: no pose, no mask, no mapping; the first of a loss is logged. ``count``
    false: the loss starts at t but t itself is still to try a relocalisation (:func:`relocalise`
    counts it when that fails)."""
    f = s.front
    events, since = f.loss_events, f.lost_since
    if since is None:
        since = t
        events = events + ({"frame": t, "reason": why},)
        ctx.log(f"warning: frame {t}: tracking lost: {why}; the frames get no pose and are not mapped until one "
                "relocalises against the mapped keyframes")
    lost = f.lost + (t,) if count else f.lost
    s = dataclasses.replace(s, front=dataclasses.replace(f, lost_since=since, lost=lost, loss_events=events))
    if count and ctx.progress is not None:
        ctx.progress(t, ctx.n, dict(loss=float("nan"), keyframes=len(s.keyframes), gaussians=int(jnp.sum(s.pool.active))))
    return s


def keyframe_rgb(store, k: int) -> np.ndarray:
    """Keyframe k's image (uint8), read alone where the store can."""
    return store.rgb_u8(k) if hasattr(store, "rgb_u8") else store.get(k).rgb_u8()


def reloc_hypotheses(ctx: Context, s: RunState, rgb: np.ndarray) -> tuple[list[reloc.Hypothesis], dict]:
    """Pose hypotheses of a lost frame, most inliers first: DIS flow + PnP from the last reference
    keyframe (the camera came back) and from the best candidate, ORB + PnP against it and the
    reloc.candidates keyframes most like the frame by the global descriptor. -> (hypotheses, the
    keyframes' descriptors: FrontEnd.reloc_descriptors with the ones computed here)."""
    rc, f, store = reloc_settings(ctx), s.front, s.keyframes
    K = np.asarray(s.camera.K, np.float64)
    c2w, preset = s.poses.c2w, ctx.cfg["flow"]["preset"]

    def depth_of(k: int):
        if k == f.kf:
            return f.kf_depth, f.kf_weight
        kf = store.get(k)
        return kf.depth, reloc.weight_from_confidence(kf.confidence)

    descs = dict(f.reloc_descriptors)
    for k in store.frames:
        if k not in descs:
            descs[k] = reloc.global_descriptor(keyframe_rgb(store, k))
    ranked = reloc.rank_keyframes(reloc.global_descriptor(rgb), list(descs.items()), int(rc["candidates"]))
    cands = [f.kf] + [k for k in ranked if k != f.kf]
    hyps = []
    for k in cands[:2]:
        d, wt = depth_of(k)
        h = reloc.flow_hypothesis(keyframe_rgb(store, k), rgb, d, wt, c2w[k], K, keyframe=k, preset=preset, dis=ctx.dis)
        if h is not None:
            hyps.append(h)
    orb_t = reloc.OrbFrame(rgb, rc["orb_features"])
    for k in cands:
        d, wt = depth_of(k)
        h = reloc.orb_hypothesis(orb_t, reloc.OrbFrame(keyframe_rgb(store, k), rc["orb_features"]), d, wt, c2w[k], K,
                                 keyframe=k, threshold_px=reloc.ORB_THRESHOLD_PX * ctx.px,
                                 min_inliers=int(rc["orb_min_inliers"]))
        if h is not None:
            hyps.append(h)
    return sorted(hyps, key=lambda h: (-h.inliers, h.keyframe, h.via)), descs


def relocalise(ctx: Context, s: RunState, t: int, rgb: np.ndarray, tex) -> RunState:
    """A lost frame t tries to relocalise: its pose hypotheses (:func:`reloc_hypotheses`) are
    judged against the map (``reloc.refine_against_map``), the best reloc.candidates + 1 of them,
    until one is accepted; then frame t becomes a keyframe at that pose whose pseudo-depth is the
    map's (the sensor's / prior's in those modes), tracking resumes from it, and the masker's
    local window starts afresh. Otherwise t is lost too."""
    rc = reloc_settings(ctx)
    best, hyps = None, []
    with ctx.log.stage("reloc"):
        if len(s.keyframes) and int(jnp.sum(s.pool.active)):
            hyps, descs = reloc_hypotheses(ctx, s, rgb)
            s = dataclasses.replace(s, front=dataclasses.replace(s.front, reloc_descriptors=descs))
        for h in hyps[:int(rc["candidates"]) + 1]:
            v = map_check(ctx, s, rgb, h.w2c)
            if best is None or (v.accepted, v.zncc) > (best[1].accepted, best[1].zncc):
                best = (h, v)
            if v.accepted:
                break
    if best is None or not best[1].accepted:
        return lose_frame(ctx, s, t, "")
    h, v = best
    f = s.front
    lost_from, n_lost = f.lost_since, t - f.lost_since
    depth_t = prior_depth(ctx, t) if ctx.mode != "monocular" else None
    if depth_t is None:
        depth_t = v.depth.astype(np.float32)
    weight_t = np.where(depth_t > 0, frontend.DEPTH_CARRY_CAP, 0.0).astype(np.float32)
    forget_window(s.masker)
    s, mask_t = motion_mask(ctx, s, t, rgb, v.w2c)
    static_t = (~mask_t).astype(np.float32)
    s, out = add_keyframe(ctx, s, t, v.w2c, depth_t, weight_t, track=True, iters=int(ctx.cfg["mapping"]["iters"]),
                          static=static_t)
    guess = frontend.PoseGuess(np.eye(4), v.inliers, True)
    front, w2c_t, loss = checked_pose(ctx, s.front, t, out, guess, v.w2c)
    poses = s.poses.with_frame(t, w2c_t, t, np.eye(4))
    event = {"frame": t, "keyframe": h.keyframe, "via": h.via, "lost_from": lost_from, "lost_frames": n_lost,
             "matches": h.inliers, "inliers": v.inliers, "zncc": round(v.zncc, 3), "cover": round(v.cover, 3)}
    after = f"after {n_lost} lost frames ({lost_from}-{t - 1})" if n_lost else "at once (the frame it was lost at)"
    ctx.log(f"frame {t}: relocalised against keyframe {h.keyframe} {after}: {h.via} PnP {h.inliers} inliers, then "
            f"{v.inliers} against the map's render, ZNCC {v.zncc:.2f} over {v.cover:.0%} of the frame; tracking "
            "resumes from it as a keyframe")
    front = dataclasses.replace(front, kf=t, kf_pose=poses.c2w[t], kf_depth=depth_t, kf_weight=weight_t * static_t,
                                prev=(t,), lost_since=None, relocalised=front.relocalised + (event,),
                                sharpness=(front.sharpness + (tex.sharpness,))[-reloc.SHARPNESS_WINDOW:])
    s = dataclasses.replace(s, poses=poses, front=front)
    if ctx.progress is not None:
        ctx.progress(t, ctx.n, dict(loss=loss, keyframes=len(s.keyframes), gaussians=int(out.n_active)))
    return s


def forget_window(masker) -> None:
    """After a relocalisation the masker's local window (the frames before the loss, seen from
    elsewhere) must not vote on the new frames: it starts afresh (the long-term keyframes stay)."""
    st = getattr(masker, "state", None)
    if st is not None and hasattr(st, "recent"):
        st.recent = []
        st.prev_flows = {}


def finish(ctx: Context, s: RunState) -> RunState:
    """After the last frame: the masker's online masks become the run's mask store; the online
    part's time (every frame tracked, its pose and mask written) is timed as "online"."""
    ctx.log.timings["online"] = time.perf_counter() - ctx.t_start
    if int(s.poses.ok.sum()) < 2:
        raise InputError(f"{ctx.seq.path}: fewer than 2 usable frames")
    if float(ctx.cfg["mapping"]["carve"]) > 0:
        ctx.log(f"online free-space carving: {s.front.carved} Gaussians that a keyframe saw through removed")
    release_features(s)  # the back end needs the model only in the reseed
    return dataclasses.replace(s, masks=s.masker.masks.copy())
