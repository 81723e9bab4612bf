"""The back-end stages over the run's state: the keyframe bundle adjustment (then frame filling),
the photometric refinement (with the wide-baseline reseed before the final fit) and the offline
mask rounds. Each takes a RunState and returns a new one."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from rosejax.backend.carving import in_free_space
from rosejax.backend.fill import fill_frames
from rosejax.backend.refine import VIEW_DTYPES, Views, compact_view, refine_global
from rosejax.backend.reseed import depth_is_off, seed_from_depth, seeded_before
from rosejax.backend.rounds import remask_with_map
from rosejax.backend.views import map_views
from rosejax.core.state import GaussianPool, add_gaussians
from rosejax.core.types import Camera
from rosejax.errors import InputError
from rosejax.frontend import depth as frontend
from rosejax.pipeline.context import Context
from rosejax.pipeline.online import apply_mask_edits, encoded_features, release_features, step_params_at
from rosejax.pipeline.records import RunState, invert
from rosejax.pipeline.segments import segmented_adjustment


def move_anchored(pool: GaussianPool, frame_ids, T_world: np.ndarray) -> GaussianPool:
    """Move the Gaussians anchored at keyframe frame_ids[k] by the world motion T_world[k]
    (4, 4): means and orientations (host side, after a bundle adjustment)."""
    import equinox as eqx

    from rosejax.io.trajectory import quat_to_rotmat, rotmat_to_quat

    g = pool.gaussians
    anchor = np.asarray(pool.anchor)
    means, quats = np.asarray(g.means, np.float64), np.asarray(g.quats, np.float64)
    for fid, T in zip(frame_ids, T_world):
        sel = np.flatnonzero(anchor == fid)
        if len(sel) == 0:
            continue
        means[sel] = means[sel] @ T[:3, :3].T + T[:3, 3]
        q = quats[sel] / np.maximum(np.linalg.norm(quats[sel], axis=1, keepdims=True), 1e-12)
        quats[sel] = rotmat_to_quat(T[:3, :3][None] @ quat_to_rotmat(q))
    g = eqx.tree_at(lambda x: (x.means, x.quats), g, (jnp.asarray(means, jnp.float32), jnp.asarray(quats, jnp.float32)))
    return pool.with_gaussians(g)


def keyframe_adjustment(ctx: Context, s: RunState):
    """The keyframes (wide baselines) on their flow tracks: first over ba.coarse_span, whose longer
    tracks tie the chain's scale, then over ba.span from there. -> (w2c (K, 4, 4), K, rms, n_obs,
    structure, stars)."""
    from rosejax.backend.ba import bundle_adjust_poses
    from rosejax.backend.tracks import keyframe_stars

    b, preset = ctx.cfg["ba"], ctx.cfg["flow"]["preset"]
    images = [np.round(k.rgb * 255).astype(np.uint8) for k in s.keyframes.items]
    keyframes, span = s.keyframes.frames, int(b["span"])
    fix_focal = s.focal_source == "calibration" or not b["focal"]
    kf_masks = [k.static < 0.5 for k in s.keyframes.items]
    K = np.asarray(s.camera.K, np.float64)
    w2c_start, K_start = np.stack([invert(c) for c in s.kf_c2w()]), K
    coarse = int(b["coarse_span"])
    if coarse > span:
        try:
            stars_c = keyframe_stars(images, keyframes, coarse, preset=preset, masks=kf_masks)
            w2c_start, K_start, rms_c, _ = bundle_adjust_poses(stars_c, keyframes, w2c_start, K, fix_focal=fix_focal)
            ctx.log(f"bundle adjustment over span {coarse} first: rms {rms_c:.2f} px")
        except InputError as err:  # the span adjustment still runs, from the online poses
            ctx.log(f"warning: bundle adjustment over span {coarse} skipped: {err}")
    stars = keyframe_stars(images, keyframes, span, preset=preset, masks=kf_masks)
    w2c_kf, K_ba, rms, n_obs, structure = bundle_adjust_poses(stars, keyframes, w2c_start, K_start,
                                                              fix_focal=fix_focal, return_structure=True)
    return w2c_kf, K_ba, rms, n_obs, structure, stars


def bundle_adjust(ctx: Context, s: RunState) -> RunState:
    """Keyframe bundle adjustment, then every other frame by PnP against its keyframe's adjusted
    points; the Gaussians move with the keyframe that spawned them, frames the adjustment did not
    see keep their pose relative to their keyframe."""
    keyframes = s.keyframes.frames
    if not ctx.uses_ba or len(keyframes) < 3:
        return s
    with ctx.log.stage("ba"):
        try:
            # each map segment alone (split at relocalisations across a view change the flow cannot bridge)
            w2c_kf, K_ba, rms, n_obs, structure, stars = segmented_adjustment(ctx, s, keyframe_adjustment)
            kf_ba = {k: invert(T) for k, T in zip(keyframes, w2c_kf)}
            ba_c2w = dict(kf_ba)
            ba_c2w.update(fill_frames(structure, s.front.extra_views, s.poses.rel, kf_ba, K_ba, ctx.size[0]))
            observed = sorted(ba_c2w)
            w2c_ba = [invert(ba_c2w[f]) for f in observed]
        except InputError as err:
            ctx.log(f"warning: bundle adjustment skipped: {err}")
            return s
        ba_c2w = {f: invert(T) for f, T in zip(observed, w2c_ba)}
        c2w = s.poses.c2w
        old_kf_c2w = s.kf_c2w()
        new_kf_c2w = np.stack([ba_c2w.get(k, c2w[k]) for k in keyframes])
        pool = move_anchored(s.pool, keyframes, new_kf_c2w @ np.stack([invert(c) for c in old_kf_c2w]))
        poses = s.poses.reanchored(keyframes, new_kf_c2w).with_poses(
            {**{k: new_kf_c2w[i] for i, k in enumerate(keyframes)}, **ba_c2w})
        w, h = ctx.size
        camera = Camera(K_ba[0, 0], K_ba[1, 1], K_ba[0, 2], K_ba[1, 2], w, h)
    ctx.log(f"bundle adjustment of {len(observed)} frames ({len(keyframes)} keyframes): {len(stars)} stars, "
            f"{n_obs} keyframe observations, rms {rms:.2f} px, focal {float(s.camera.fx):.2f} -> {K_ba[0, 0]:.2f} px "
            f"({ctx.log.timings['ba']:.1f} s)")
    return dataclasses.replace(s.with_pool(pool), poses=poses, camera=camera)


#: bytes a pixel of one refinement view as ``compact_view`` holds it (13: uint8 rgb, float32 depth
#: and confidence, float16 static)
VIEW_BYTES_PER_PIXEL: int = sum(np.dtype(d).itemsize * (3 if n == "rgb" else 1) for n, d in VIEW_DTYPES.items())


def thinned(frames: list[int], n: int) -> list[int]:
    """At most ``n`` of ``frames`` (sorted), evenly spread (the first kept, and the last when n > 1)."""
    if len(frames) <= n:
        return list(frames)
    return [frames[i] for i in np.unique(np.linspace(0, len(frames) - 1, n).round().astype(int))] if n > 0 else []


def view_budget(max_view_mib: float, view_bytes: int) -> int | None:
    """How many views fit refine.max_view_mib MiB of ``view_bytes`` each (None: no limit; at least 1)."""
    if max_view_mib is None or max_view_mib <= 0 or view_bytes <= 0:
        return None
    return max(int(max_view_mib * 2**20) // int(view_bytes), 1)


def refine_frames(keyframes: list[int], tracked: list[int], views: str, max_views: int,
                  max_view_mib: float = 0.0, view_bytes: int = 0) -> list[int]:
    """The frames the global refinement fits: the keyframes, and with views='all' the other
    tracked frames too, evenly thinned so that at most max_views frames are held (keyframes
    always stay), and, with ``max_view_mib`` > 0, no more than fit that many MiB of
    ``view_bytes`` each: a memory bound, so that when the keyframes alone are over it they are
    thinned too (evenly)."""
    kf = sorted(set(keyframes))
    fit = view_budget(max_view_mib, view_bytes)
    if fit is not None and len(kf) >= fit:
        return thinned(kf, fit)
    if views == "keyframes":
        return kf
    others = sorted(set(tracked) - set(kf))
    room = max((max_views if fit is None else min(max_views, fit)) - len(kf), 0)
    return sorted(kf + thinned(others, room))


def refine_views(ctx: Context, s: RunState) -> tuple[list[int], Views]:
    """The refinement's views: the keyframes with their pseudo-depth, every other frame (refine.views:
    all) by its colour off its motion mask (a region a mover hid in every keyframe is filled from
    the frames that saw it), as many as refine.max_views and refine.max_view_mib allow. Each of
    Views' arrays is filled on the host in its compact dtype (``compact_view``) and moved to the
    device before the next one is made (the host holds at most one: the depths or the
    confidences, under a third of the views' bytes). -> (frames, Views)."""
    w, h = ctx.size
    r = ctx.cfg["refine"]
    max_mib = float(r["max_view_mib"])
    if not np.isfinite(max_mib) or max_mib < 0:
        raise InputError(f"config refine.max_view_mib = {r['max_view_mib']!r}: expected MiB >= 0 (0: no limit)")
    frames = refine_frames(s.keyframes.frames, s.poses.tracked(), r["views"], int(r["max_views"]), max_mib,
                           VIEW_BYTES_PER_PIXEL * w * h)
    store = s.keyframes
    is_kf = {t: store.slot(t) is not None for t in frames}
    used = [t for t in frames if is_kf[t] or ctx.view_rgb(t) is not None]
    zeros = np.zeros((h, w), np.float32)

    def other_static(t):
        m = s.masks.get(t)
        return np.ones((h, w), np.float32) if m is None else (~m).astype(np.float32)

    others = {"rgb": ctx.view_rgb, "depth": lambda t: zeros,
              "confidence": lambda t: zeros, "static": other_static}

    def stacked(name: str, shape: tuple):  # on the host in the compact dtype, then to the device
        out = np.empty((len(used),) + shape, np.dtype(VIEW_DTYPES[name]))
        for i, t in enumerate(used):
            out[i] = compact_view(name, store.array(t, name) if is_kf[t] else others[name](t))
        return jax.device_put(out)

    rgb = stacked("rgb", (h, w, 3))
    depth, conf, static = (stacked(name, (h, w)) for name in ("depth", "confidence", "static"))
    w2c = np.stack([invert(s.poses.c2w[t]) for t in used])
    return used, Views(rgb=rgb, depth=depth, confidence=conf, static=static, w2c=jnp.asarray(w2c, jnp.float32))


def refine(ctx: Context, s: RunState, iters: int, seed: int, *, reset: bool, final: bool = False) -> RunState:
    """The photometric refinement over the keyframes and (refine.views: all) the other tracked
    frames. ``reset``: start with the opacity reset (the first and the last refinement). ``final``:
    the final fit, after the wide-baseline reseed, whose pseudo-depth weight is
    refine.final_w_depth in monocular mode (RGB-D and depth priors keep mapping.w_depth)."""
    if final:
        s = wide_reseed(ctx, s)
    if iters <= 0:
        return s
    frames, views = refine_views(ctx, s)
    rp = ctx.rparams
    final_w_depth = float(ctx.cfg["refine"]["final_w_depth"]) if ctx.mode == "monocular" else None
    params = dataclasses.replace(rp, step=step_params_at(ctx, s.capacity),
                                 opacity_reset=rp.opacity_reset if reset else 0.0,
                                 w_depth=final_w_depth if final else None)
    pool, w2c_ref, camera, _, _ = refine_global(s.pool, s.camera, views, iters, s.depth_scale, params, seed=seed,
                                                log=ctx.log)
    s = dataclasses.replace(s.with_pool(pool), camera=camera, refine_views=len(frames))
    if rp.refine_poses:
        c2w_ref = {t: invert(T) for t, T in zip(frames, w2c_ref)}
        kf_c2w = np.stack([c2w_ref[k] for k in s.keyframes.frames])
        # the other refined frames keep their own refined pose
        s = dataclasses.replace(s, poses=s.poses.reanchored(s.keyframes.frames, kf_c2w).with_poses(c2w_ref))
    return s


def refine_first(ctx: Context, s: RunState) -> RunState:
    """The first global refinement (the final one when no mask round follows)."""
    r = ctx.cfg["refine"]
    if r["iters"] <= 0:
        return dataclasses.replace(s, masks=dict(s.masks))
    with ctx.log.stage("refine"):
        f_before = float(s.camera.fx)
        s = refine(ctx, s, int(r["iters"]), 0, reset=True, final=mask_rounds(ctx) == 0)
    ctx.log(f"global refinement: {r['iters']} iterations over {s.refine_views} frames ({len(s.keyframes)} keyframes; "
            f"poses {'on' if ctx.rparams.refine_poses else 'off'}, focal {f_before:.2f} -> {float(s.camera.fx):.2f} px, "
            f"{ctx.log.timings['refine']:.1f} s)")
    return s


def mask_rounds(ctx: Context) -> int:
    """How many offline mask rounds run (none without masks or without a refinement)."""
    r = ctx.cfg["refine"]
    return int(r["remask_rounds"]) if ctx.mcfg.enabled and r["iters"] > 0 else 0


def mask_round(ctx: Context, s: RunState, r: int) -> RunState:
    """Offline mask round r (0-based): masks again against the refined map at the final poses,
    the Gaussians a keyframe seeded inside its new mask removed, the map refined with the new
    masks (the last round's refinement is the final fit: longer, after an opacity reset)."""
    import time

    rounds = mask_rounds(ctx)
    t0 = time.perf_counter()
    with ctx.log.stage("remask"):
        mcfg = dataclasses.replace(ctx.mcfg_rounds, map_veto=round_veto(ctx, r))
        new = remask_with_map(s.poses.tracked(), ctx.held_rgb, s.poses.c2w, s.keyframes.frames, s.pool, s.camera, mcfg,
                               ctx.person, ctx.fits)
        n_before = int(jnp.sum(s.pool.active))
        kf_new = {k: new[k] for k in s.keyframes.frames if k in new}
        keep = seen_static_elsewhere(ctx, s, new)
        s = apply_mask_edits(ctx, s, kf_new, mask_confidence=True, poses=s.poses.c2w, log=False, keep=keep)
        removed = n_before - int(jnp.sum(s.pool.active))
        kept = spared(s, kf_new, keep)
        s = dataclasses.replace(s, masks={**s.masks, **new})
    t1 = time.perf_counter()
    last = r == rounds - 1
    iters = int(ctx.cfg["refine"]["final_iters" if last else "remask_iters"])
    with ctx.log.stage("refine_rounds"):
        s = refine(ctx, s, iters, r + 1, reset=last, final=last)
    ctx.log(f"mask round {r + 1}/{rounds}: {len(new)} frames re-masked against the refined map "
            f"(mean dynamic {np.mean([m.mean() for m in new.values()]):.1%}), {removed} Gaussians seeded inside "
            f"the new masks removed ({kept} kept: another keyframe saw them as static surface), {iters} refinement "
            "iterations "
            f"({t1 - t0:.1f} + {time.perf_counter() - t1:.1f} s)")
    return s


def seen_static_elsewhere(ctx: Context, s: RunState, masks: dict):
    """(capacity,) bool: the Gaussians that some keyframe other than the one that seeded them saw
    as static surface (:func:`carving.on_static_surface`, within mapping.carve of its confident
    pseudo-depth, on a pixel static by ``masks``, the round's new masks, else its own). A round
    removes a keyframe's Gaussians inside its new mask only when no other view vouches for them:
    a mover's remnant lies off every other keyframe's surface (the mover was elsewhere then), a
    static surface that one round's mask falsely covers is seen by the others; removing it would
    leave a hole that the next round's test against the map fires on again."""
    from rosejax.backend.carving import on_static_surface

    pool, store = s.pool, s.keyframes
    K = jnp.asarray(np.asarray(s.camera.K, np.float64), jnp.float32)
    margin, min_conf = float(ctx.cfg["mapping"]["carve"]), float(ctx.cfg["mapping"]["seed_min_confidence"])
    keep = jnp.zeros(pool.capacity, bool)
    if margin <= 0:
        return keep
    for j in store.frames:
        depth = np.where(store.array(j, "confidence") >= min_conf, store.array(j, "depth"), 0.0).astype(np.float32)
        static = ~masks[j] if j in masks else store.array(j, "static") > 0.5
        seen = on_static_surface(pool.gaussians.means, jnp.asarray(invert(s.poses.c2w[j]), jnp.float32), K,
                                 jnp.asarray(depth), jnp.asarray(static), margin)
        keep = keep | (seen & (pool.anchor != j))
    return keep


def spared(s: RunState, masks: dict, keep) -> int:
    """How many active Gaussians that a keyframe seeded inside its mask in ``masks`` are in ``keep``."""
    from rosejax.frontend.masks.backfill import anchored_in_mask

    K = jnp.asarray(np.asarray(s.camera.K, np.float64), jnp.float32)
    g, n = s.pool.gaussians, 0
    for f, m in masks.items():
        sel = anchored_in_mask(g.means, s.pool.anchor, jnp.int32(f), jnp.asarray(invert(s.poses.c2w[f]), jnp.float32), K,
                               jnp.asarray(m))
        n += int(jnp.sum(sel & keep & s.pool.active))
    return n


def round_veto(ctx: Context, r: int) -> bool:
    """masks.map_veto in round r: from round refine.remask_veto_from on (0: never), when the rounds trust the map."""
    veto_from = int(ctx.cfg["refine"]["remask_veto_from"])
    return bool(ctx.mcfg_rounds.map_photo) and 0 < veto_from <= r + 1


def wide_reseed(ctx: Context, s: RunState) -> RunState:
    """Before the final fit: every keyframe triangulated against a wide-baseline partner at the
    final poses (``frontend.wide_baseline_depth``); where the map's surface is further than
    refine.reseed_depth_diff (relative) from that depth, Gaussians are seeded on it; with
    refine.reseed_carve > 0 the Gaussians in the free space in front of any keyframe's
    wide-baseline depth (nearer than 1 - reseed_carve of it) are then removed."""
    keyframes, r = s.keyframes.frames, ctx.cfg["refine"]
    if ctx.mode != "monocular" or not r["wide_reseed"] or len(keyframes) < 2:
        return s
    with ctx.log.stage("reseed"):
        seeds, used, observed = wide_seeds(ctx, s)
        release_features(s)  # its last use: the final fit has no feature term
        pool, n_new = s.pool, 0
        for k, g in seeds:
            pool = add_gaussians(pool, g, anchor=k)
            n_new += g.count
        active = pool.active
        K_j = jnp.asarray(np.asarray(s.camera.K, np.float64), jnp.float32)
        for w2c_k, d_obs in observed:  # after the seeding: a seed in front of another view's surface goes too
            active = active & ~in_free_space(pool.gaussians.means, jnp.asarray(w2c_k, jnp.float32), K_j,
                                             jnp.asarray(d_obs, jnp.float32), float(r["reseed_carve"]))
        n_carved = int(jnp.sum(pool.active) - jnp.sum(active))
        pool = pool.with_active(active)
    ctx.log(f"wide-baseline reseed: {used} of {len(keyframes)} keyframes triangulated against a wide-baseline "
            f"partner, {n_new} Gaussians seeded where the map's depth was off, {n_carved} in front of the "
            f"wide-baseline surfaces removed ({ctx.log.timings['reseed']:.1f} s)")
    return s.with_pool(pool)


def wide_seeds(ctx: Context, s: RunState):
    """The reseed's new Gaussians per keyframe, the number of keyframes with a wide partner, and
    the (w2c, static wide-baseline depth) views to carve with. -> (seeds, used, observed)."""
    r = ctx.cfg["refine"]
    Kf = np.asarray(s.camera.K, np.float64)
    poses = {k: s.poses.c2w[k] for k in s.keyframes.frames}
    fdim = s.pool.gaussians.features.shape[1]
    seeds, used, observed, seeded = [], 0, [], []
    carve, tol = float(r["reseed_carve"]), float(r["reseed_depth_diff"])
    stride = int(ctx.cfg["mapping"]["seed_stride"])
    for k, w2c_k, d_map, _ in map_views(s.keyframes.frames, poses, s.pool, s.camera):
        others = {j: c for j, c in poses.items() if j != k}
        nearest = min(float(np.linalg.norm((w2c_k @ c)[:3, 3])) for c in others.values())
        x = frontend.wide_partner(w2c_k, others, nearest)
        if x is None:
            continue
        used += 1
        kf_k, kf_x = s.keyframes.get(k), s.keyframes.get(x)
        rgb_k = kf_k.rgb_u8()
        d_wide, _ = frontend.wide_baseline_depth(rgb_k, kf_x.rgb_u8(), w2c_k @ poses[x], Kf,
                                                 preset=ctx.cfg["flow"]["preset"], dis=ctx.dis,
                                                 static_x=kf_x.static > 0.5)
        static_k = kf_k.static > 0.5
        if carve > 0:
            observed.append((w2c_k, np.where(static_k, d_wide, 0.0)))
        off = depth_is_off(d_wide, d_map, static_k, tol)
        if seeded:  # a surface an earlier keyframe of this reseed seeded is not seeded again
            off &= ~seeded_before(np.concatenate(seeded), w2c_k, Kf, d_wide, stride, tol)
        if not off.any():
            continue
        # the final fit has no feature term: the new Gaussians take their pixel's semantic features
        z = encoded_features(ctx, s, k, rgb_k)
        g = seed_from_depth(rgb_k[None], d_wide[None], ~off[None], poses[k][None], Kf, stride, fdim,
                            None if z is None else z[None])
        if g.count:
            seeds.append((k, g))
            seeded.append(np.asarray(g.means, np.float64))
    return seeds, used, observed
