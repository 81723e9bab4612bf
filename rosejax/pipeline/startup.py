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


class CalibrationFrames:
    """The clip's frames for the self-calibration, indexable like a list: decoded on demand at
    the native resolution (sharper flow, measured more accurate), shrunk to ``max_width``, kept
    once read (the pair search reads a bounded number of frames). An unreadable frame raises
    InputError (the search then skips that pair)."""

    def __init__(self, seq, max_width: int):
        self.native = open_sequence(seq.path, size=None, calibration=None, fps=seq.fps,
                                    format=seq.format) if seq.size != seq.native_size else seq
        nw, nh = self.native.size
        scale = min(1.0, max_width / nw)
        self.size = (int(round(nw * scale)), int(round(nh * scale))) if scale < 1.0 else (nw, nh)
        self._frames: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.native)

    def __getitem__(self, i: int) -> np.ndarray:
        if i not in self._frames:
            try:
                img = self.native.load_rgb(i)
            except (OSError, cv2.error) as err:
                raise InputError(f"frame {i}: {err}") from None
            if img.shape[1::-1] != self.size:
                img = cv2.resize(img, self.size, interpolation=cv2.INTER_AREA)
            self._frames[i] = img
        return self._frames[i]

    @property
    def read(self) -> int:
        return len(self._frames)


def estimate_camera(ctx: Context) -> tuple[Camera, str, tuple[int, ...]]:
    """The working-resolution camera, where it came from ('calibration' / 'self-calibrated') and
    the frames where the self-calibration found parallax (reference frames of its wide pairs,
    in order; empty with a calibration): where the map can start."""
    from rosejax.geometry.epipolar import principal_point
    from rosejax.init.focal import estimate_focal

    seq, cfg = ctx.seq, ctx.cfg
    w, h = seq.size
    if seq.calibration is not None:
        c = seq.calibration
        return Camera(c.fx, c.fy, c.cx, c.cy, w, h), "calibration", ()
    frames = CalibrationFrames(seq, int(cfg["init"]["calib_max_width"]))
    first = next((i for i in range(len(frames)) if _readable(frames, i)), None)
    if first is None or len(frames) < 2:
        raise InputError(f"{seq.path}: fewer than 2 readable frames to self-calibrate from")
    t0 = time.perf_counter()
    est = estimate_focal(frames, refs=int(cfg["init"]["calib_frames"]), max_pairs=int(cfg["init"]["calib_pairs"]),
                         preset=cfg["flow"]["preset"])
    f = est.focal
    nw, nh = frames.size
    ctx.log(f"self-calibrated focal {f:.1f} px at {nw}x{nh} from {len(est.pairs)} pairs ({len(est.wide)} with "
            f"parallax, {est.searched} searched over {len(frames)} frames; BA rms {est.rms_px:.2f} px, "
            f"{time.perf_counter() - t0:.1f} s)")
    cx, cy = principal_point(nw, nh)
    return Camera(f, f, cx, cy, nw, nh).scaled(w, h), "self-calibrated", tuple(sorted({i for i, _ in est.wide}))


def _readable(frames, i: int) -> bool:
    try:
        frames[i]
    except InputError:
        return False
    return True


#: frames tried as the first keyframe at most (each costs up to ~15 pairs at the working size):
#: the first readable frame, the self-calibration's frames with parallax, frames spread evenly
START_CANDIDATES: int = 12


def start_candidates(n: int, first: int, hints: tuple[int, ...], limit: int = START_CANDIDATES) -> list[int]:
    """Frames to try as the first keyframe, in order: the first readable frame (no frame is then
    left before the map), the frames where the self-calibration found parallax, then frames
    spread evenly over the clip in coarse-to-fine order (a calibrated clip has no hints); at
    most ``limit``."""
    from rosejax.init.focal import reference_frames

    out = [first] + sorted(i for i in hints if i > first) + [i for i in reference_frames(n, limit) if i > first]
    return list(dict.fromkeys(out))[:limit]


def first_keyframe_depth(ctx: Context, camera: Camera, hints: tuple[int, ...] = ()
                         ) -> tuple[int, np.ndarray, np.ndarray, float]:
    """(first frame, its pseudo-depth, the depth filter's weight, depth scale): two-view
    triangulation against a second frame with enough parallax (monocular; scale 1), or the first
    frame with a sensor / prior depth (scale: its median depth).

    Monocular: the map starts at the first of :func:`start_candidates` that has a partner with
    parallax within init.max_gap frames (:func:`rosejax.init.twoview.find_start_pair`), so a
    camera that waits or only turns at first starts where it moves; the frames before it get
    their poses from ``online.track_before_start``."""
    from rosejax.init.twoview import find_start_pair, initialize_two_view

    seq, cfg, cache, n = ctx.seq, ctx.cfg, ctx.cache, ctx.n
    readable = [i for i in range(n) if cache.rgb(i) is not None] if n <= 2 else None
    first = next((i for i in range(n) if cache.rgb(i) is not None), None)
    if first is None or (readable is not None and len(readable) < 2):
        raise InputError(f"{seq.path}: fewer than 2 readable frames")
    if ctx.mode == "monocular":
        K = np.asarray(camera.K, np.float64)
        candidates = start_candidates(n, first, hints)
        frames = _CachedFrames(cache, n)
        first, second, _ = find_start_pair(frames, candidates, max_gap=int(cfg["init"]["max_gap"]),
                                           preset=cfg["flow"]["preset"], dis=ctx.dis)
        init = initialize_two_view(cache.rgb(first), cache.rgb(second), K, preset=cfg["flow"]["preset"])
        kf_depth, kf_weight = frontend.plausible_depth(init.depth0, init.conf0.astype(np.float32))
        ctx.log(f"initialised from frames {first} and {second}: median flow {init.median_flow:.1f} px, "
                f"F inliers {init.inlier_ratio:.0%}, {np.mean(init.conf0 > 0.5):.0%} of pixels with depth confidence "
                "> 0.5" + (f"; frames 0-{first - 1} are tracked back from it" if first > 0 else ""))
        return first, kf_depth, kf_weight, 1.0
    for i in range(first, n):
        if cache.rgb(i) is not None:
            kf_depth = prior_depth(ctx, i)
            if kf_depth is not None:
                kf_weight = np.where(kf_depth > 0, frontend.DEPTH_CARRY_CAP, 0.0).astype(np.float32)
                return i, kf_depth, kf_weight, float(np.median(kf_depth[kf_depth > 0]))
    raise InputError(f"{seq.path}: no frame has a {ctx.mode_cfg} depth")


class _CachedFrames:
    """The frame cache as an indexable sequence (None: unreadable)."""

    def __init__(self, cache, n: int):
        self.cache, self.n = cache, n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int):
        return self.cache.rgb(i)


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
    provider = make_provider(fc["provider"], seq, log=ctx.log, **opts)
    stride = max(1, int(fc["ae_stride"]))
    idx = [i for i in range(first, len(seq), stride) if cache.rgb(i) is not None][: int(fc["ae_frames"])]
    ae, err = fit_sequence_autoencoder(provider, ((cache.rgb(i), i, seq.stems[i]) for i in idx),
                                       n_frames=len(idx), samples_per_frame=int(fc["ae_samples_per_frame"]),
                                       d_sem=int(fc["d_sem"]), seed=int(fc["seed"]), steps=int(fc["ae_steps"]))
    ctx.log(f"semantic features: {provider.description}; auto-encoder {provider.dim} -> {ae.d_sem} trained on "
            f"{len(idx)} frames (held-out relative error {err:.3f})")
    return (provider, ae), ae.d_sem
