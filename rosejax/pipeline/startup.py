"""Start-up: the camera (calibration file or self-calibration), the first keyframe's pseudo-depth
(two-view triangulation, or the sensor / prior depth) and the semantic model."""

from __future__ import annotations

import time

import cv2
import numpy as np

from rosejax.core.types import Camera
from rosejax.errors import InputError
from rosejax.frontend import depth as frontend
from rosejax.io import open_sequence
from rosejax.pipeline.context import Context, prior_depth


def estimate_camera(ctx: Context) -> tuple[Camera, str]:
    """The working-resolution camera and where it came from ('calibration' / 'self-calibrated')."""
    from rosejax.geometry.epipolar import principal_point
    from rosejax.init.focal import estimate_focal

    seq, cfg = ctx.seq, ctx.cfg
    w, h = seq.size
    if seq.calibration is not None:
        c = seq.calibration
        return Camera(c.fx, c.fy, c.cx, c.cy, w, h), "calibration"
    # self-calibrate at the native resolution (sharper flow, measured more accurate) then scale
    n = min(len(seq), int(cfg["init"]["calib_frames"]))
    native = open_sequence(seq.path, size=None, calibration=None, fps=seq.fps,
                           format=seq.format) if seq.size != seq.native_size else seq
    frames = []
    for i in range(n):
        try:
            frames.append(native.load_rgb(i))
        except (InputError, OSError, cv2.error):
            continue
    if len(frames) < 2:
        raise InputError(f"{seq.path}: fewer than 2 readable frames among the first {n} to self-calibrate from")
    nw, nh = native.size
    t0 = time.perf_counter()
    scale = min(1.0, cfg["init"]["calib_max_width"] / nw)
    if scale < 1.0:
        sz = (int(round(nw * scale)), int(round(nh * scale)))
        frames = [cv2.resize(f, sz, interpolation=cv2.INTER_AREA) for f in frames]
        nw, nh = sz
    est = estimate_focal(frames)
    f = est.focal
    ctx.log(f"self-calibrated focal {f:.1f} px at {nw}x{nh} from {len(est.pairs)} pairs of the first {len(frames)} "
            f"frames (BA rms {est.rms_px:.2f} px, {time.perf_counter() - t0:.1f} s)")
    cx, cy = principal_point(nw, nh)
    return Camera(f, f, cx, cy, nw, nh).scaled(w, h), "self-calibrated"


def first_keyframe_depth(ctx: Context, camera: Camera) -> tuple[int, np.ndarray, np.ndarray, float]:
    """(first frame, its pseudo-depth, the depth filter's weight, depth scale): two-view
    triangulation against a second frame with enough parallax (monocular; scale 1), or the first
    frame with a sensor / prior depth (scale: its median depth)."""
    from rosejax.init.twoview import initialize_two_view, select_second_frame

    seq, cfg, cache, n = ctx.seq, ctx.cfg, ctx.cache, ctx.n
    readable = [i for i in range(n) if cache.rgb(i) is not None] if n <= 2 else None
    first = next((i for i in range(n) if cache.rgb(i) is not None), None)
    if first is None or (readable is not None and len(readable) < 2):
        raise InputError(f"{seq.path}: fewer than 2 readable frames")
    if ctx.mode == "monocular":
        window = [cache.rgb(i) for i in range(first, min(n, first + cfg["init"]["max_gap"] + 1))]
        idx = [i for i, im in zip(range(first, n), window) if im is not None]
        frames = [im for im in window if im is not None]
        if len(frames) < 2:
            raise InputError(f"{seq.path}: fewer than 2 readable frames")
        K = np.asarray(camera.K, np.float64)
        j_local, _ = select_second_frame(frames, 0, preset=cfg["flow"]["preset"])
        init = initialize_two_view(frames[0], frames[j_local], K, preset=cfg["flow"]["preset"])
        kf_depth, kf_weight = frontend.plausible_depth(init.depth0, init.conf0.astype(np.float32))
        ctx.log(f"initialised from frames {idx[0]} and {idx[j_local]}: median flow {init.median_flow:.1f} px, "
                f"F inliers {init.inlier_ratio:.0%}, {np.mean(init.conf0 > 0.5):.0%} of pixels with depth confidence "
                "> 0.5")
        return first, kf_depth, kf_weight, 1.0
    for i in range(first, n):
        if cache.rgb(i) is not None:
            kf_depth = prior_depth(ctx, i)
            if kf_depth is not None:
                kf_weight = np.where(kf_depth > 0, frontend.DEPTH_CARRY_CAP, 0.0).astype(np.float32)
                return i, kf_depth, kf_weight, float(np.median(kf_depth[kf_depth > 0]))
    raise InputError(f"{seq.path}: no frame has a {ctx.mode_cfg} depth")


def semantic_model(ctx: Context, first: int):
    """((provider, frozen auto-encoder), d_sem) of the ``features`` config, or (None, 1) when
    features are off (the Gaussians then carry one unused feature channel). The auto-encoder is
    trained on frames from ``first`` on and frozen; only keyframes need features (the mapping target)."""
    from rosejax.features import fit_sequence_autoencoder, make_provider

    fc, seq, cache = ctx.cfg["features"], ctx.seq, ctx.cache
    if not fc["enabled"]:
        return None, 1
    opts = {}
    if fc["provider"] in ("auto", "dino"):
        opts = {k: v for k, v in (fc.get("dino") or {}).items() if v is not None}
    provider = make_provider(fc["provider"], seq, **opts)
    stride = max(1, int(fc["ae_stride"]))
    idx = [i for i in range(first, len(seq), stride) if cache.rgb(i) is not None][: int(fc["ae_frames"])]
    ae, err = fit_sequence_autoencoder(provider, ((cache.rgb(i), i, seq.stems[i]) for i in idx),
                                       n_frames=len(idx), samples_per_frame=int(fc["ae_samples_per_frame"]),
                                       d_sem=int(fc["d_sem"]), seed=int(fc["seed"]), steps=int(fc["ae_steps"]))
    ctx.log(f"semantic features: {provider.description}; auto-encoder {provider.dim} -> {ae.d_sem} trained on "
            f"{len(idx)} frames (held-out relative error {err:.3f})")
    return (provider, ae), ae.d_sem
