"""The host loop of ``python -m rosejax.run``: I/O, initialisation, flow and keyframe decisions
around the jitted :func:`rosejax.core.step.slam_step`, the global refinement, and the outputs.

Host-side (and why): reading and resizing frames (files); OpenCV DIS flow and RANSAC PnP (no
JAX equivalent); the keyframe decision and the keyframe pseudo-depth (data-dependent control
flow on flow statistics); growing the Gaussian capacity and the intersection buffer (they change
array shapes, i.e. re-compile); writing outputs. Everything that touches the map is in the step.
Deterministic: fixed RANSAC seeds, PRNG keys derived from the frame index, a seeded shuffle in
the refinement, no decision that depends on timing; two back-to-back runs on the synthetic
walker (BA, a refinement and a mask round included) wrote identical trajectories, maps and
masks. Not always so on teddy_walker_dev: of three runs of one version, two (each beside another
run) wrote identical outputs and one (beside pytest) diverged after the sixth backfill event
(ATE 1.21 / 1.40 cm); the source is not found (the native kernels, seeds and iteration orders
were checked). On another CPU (an AMD EPYC) three runs, two side by side, were identical, but far
from those (3.27 cm): across machines small float differences take the keyframe bundle adjustment
into another of its minima of equal reprojection error (README, "Dynamic scenes").
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from rosejax.frontend import depth as frontend
from rosejax.errors import InputError
from rosejax.frontend import flow as flowmod
from rosejax.init import twoview
from rosejax.io import Sequence, Trajectory, open_sequence
from rosejax.features import PROVIDER_NAMES, encode_map, fit_sequence_autoencoder, make_provider
from rosejax.io.images import read_depth
from rosejax.frontend.masks import MaskConfig, MotionMasker, anchored_in_mask, validate_mask_config
from rosejax.backend.carving import carving_depth, in_free_space, seen_through
from rosejax.backend.reseed import depth_is_off, seed_from_depth
from rosejax.backend.refine import RefineParams, Views, refine_global
from rosejax.raster import capacity_for, render_with_capacity, required_capacity
from rosejax.core.step import StepInputs, StepParams, max_spawn, slam_step
from rosejax.core.state import GaussianPool, add_gaussians, grow, init_state, without_features
from rosejax.core.tracking import TrackingConfig, pyramid_targets
from rosejax.core.types import Camera

#: the keyframe flow threshold and other pixel quantities of the config are given for a
#: 320-pixel-wide image and scale with the working width
REFERENCE_WIDTH: int = 320
#: files in SEQ_DIR/depth_prior/ (see README "Depth priors")
DEPTH_PRIOR_DIR: str = "depth_prior"
#: seed of OpenCV's global random generator for a run (PnP / F RANSAC): runs are repeatable
RANSAC_SEED: int = 0
#: the intersection buffer stops doubling here (2^28 entries: ~3 GB of buffers)
MAX_CAPACITY: int = 1 << 28
#: a tracking step whose loss exceeds this multiple of the running median is reported
LOSS_ALARM_FACTOR: float = 3.0
#: online free-space carving (mapping.carve): a keyframe carves with its pixels of at least this
#: pseudo-depth confidence (static ones only) ...
CARVE_MIN_CONFIDENCE: float = 0.5
#: ... each taking the least depth within this many pixels (at 320 wide; mapping.carving_depth) ...
CARVE_EDGE_PX: float = 2.0
#: ... and a new keyframe's Gaussians are tested against this many earlier keyframes
CARVE_KEYFRAMES: int = 8


@dataclass
class RunResult:
    sequence: Sequence
    camera: Camera  # at the working resolution, refined
    trajectory: Trajectory  # every frame that was read, camera-to-world
    frame_ok: np.ndarray  # (N,) bool: frame read and tracked
    keyframes: list[int]
    pool: GaussianPool
    kf_depths: np.ndarray  # (K, H, W) rendered depth of the final map at each keyframe
    kf_c2w: np.ndarray  # (K, 4, 4)
    mode: str  # monocular / RGB-D / depth prior
    focal_source: str
    timings: dict = field(default_factory=dict)
    log_lines: list = field(default_factory=list)
    masks: dict = field(default_factory=dict)  # frame index -> (H, W) bool dynamic (working res)
    capacity: int = 0
    failures: list = field(default_factory=list)
    #: per-frame milliseconds: flow + PnP, motion mask, tracking steps, keyframe steps
    frame_ms: dict = field(default_factory=dict)
    #: per-frame motion-mask statistics (fraction dynamic, evidence, track, I*, ms)
    mask_log: list = field(default_factory=list)
    #: (H, W, 3) uint8 PCA picture of the rendered semantic features at each keyframe
    semantics: list = field(default_factory=list)
    feature_provider: str = "off"


def step_params(cfg: dict, semantic: bool = True) -> tuple[StepParams, RefineParams]:
    """Static step settings from the config. ``semantic``: a feature provider runs (without one
    the feature terms are exactly 0, so L_sem and L_sc are switched off rather than computed)."""
    t, m, r = cfg["tracking"], cfg["mapping"], cfg["refine"]
    tracking = TrackingConfig(levels=tuple(int(x) for x in t["levels"]), iters=tuple(int(x) for x in t["iters"]),
                              lr_rotation=t["lr_rotation"], lr_translation=t["lr_translation"],
                              lr_exposure=t["lr_exposure"], tau_sil=t["tau_sil"], w_color=t["w_color"],
                              w_depth=t["w_depth"], w_sem=t["w_sem"] if semantic else 0.0, tol=t["tol"])
    sp = StepParams(tracking=tracking, seed_stride=int(m["seed_stride"]), densify_tau=m["densify_tau"],
                    densify_depth_ratio=m["densify_depth_ratio"], seed_min_confidence=m["seed_min_confidence"],
                    lr_means=m["lr_means"], lr_log_scales=m["lr_log_scales"], lr_quats=m["lr_quats"],
                    lr_opacity_logits=m["lr_opacity_logits"], lr_colors=m["lr_colors"],
                    lr_features=m["lr_features"], w_depth=m["w_depth"], newest_fraction=m["newest_fraction"],
                    prune_opacity=m["prune_opacity"], prune_relative_size=m["prune_relative_size"],
                    w_sem=m["w_sem"] if semantic else 0.0,
                    w_sc=m["w_sc"] if semantic and m["semantic_consistency"] else 0.0,
                    sc_factor=int(m["sc_factor"]), sc_every=int(m["sc_every"]), sc_prev_grad=bool(m["sc_prev_grad"]),
                    occlusion_aware=bool(m["occlusion_aware"]), w_occ=m["w_occ"], occ_gain=m["occ_gain"])
    rp = RefineParams(step=sp, lr_rotation=r["lr_rotation"], lr_translation=r["lr_translation"],
                      lr_focal=r["lr_focal"], refine_poses=r["poses"], refine_focal=r["focal"],
                      opacity_reset=r["opacity_reset"], prune_opacity=r["prune_opacity"])
    return sp, rp


def mask_config(cfg: dict) -> MaskConfig:
    """The ``masks`` section as a MaskConfig (unknown keys -> InputError)."""
    sec = dict(cfg.get("masks") or {})
    names = {f.name for f in dataclasses.fields(MaskConfig)}
    bad = sorted(set(sec) - names)
    if bad:
        raise InputError(f"config masks.{bad[0]}: unknown key (expected one of {', '.join(sorted(names))})")
    return MaskConfig(**sec)


def validate_config(cfg: dict) -> None:
    """Absurd values -> InputError naming the key."""
    def need(ok, key, what):
        if not ok:
            raise InputError(f"config {key} = {_get(cfg, key)!r}: expected {what}")
    size = cfg["data"]["size"]
    need(size is None or (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and 16 <= v <= 8192
                                                                             for v in size)),
         "data.size", "[width, height] in pixels (16..8192) or null")
    need(cfg["prior"]["depth"] in ("flow", "sensor", "files"), "prior.depth", "flow, sensor or files")
    need(cfg["keyframes"]["flow_px"] > 0, "keyframes.flow_px", "a positive number of pixels")
    need(cfg["keyframes"]["max_gap"] >= 1, "keyframes.max_gap", "an integer >= 1")
    need(2 <= cfg["keyframes"]["ring_size"] <= 64, "keyframes.ring_size", "an integer in 2..64")
    need(cfg["mapping"]["iters"] >= 0 and cfg["mapping"]["init_iters"] >= 0, "mapping.iters", "iterations >= 0")
    need(1 <= cfg["mapping"]["seed_stride"] <= 64, "mapping.seed_stride", "an integer in 1..64")
    need(isinstance(cfg["mapping"]["carve"], (int, float)) and math.isfinite(cfg["mapping"]["carve"])
         and 0.0 <= cfg["mapping"]["carve"] < 1.0, "mapping.carve", "a fraction in [0, 1) (0: off)")
    need(cfg["refine"]["iters"] >= 0, "refine.iters", "iterations >= 0")
    need(isinstance(cfg["refine"]["remask_trust_map"], bool), "refine.remask_trust_map", "true or false")
    need(isinstance(cfg["refine"]["remask_veto_from"], int) and 0 <= cfg["refine"]["remask_veto_from"] <= 10,
         "refine.remask_veto_from", "a round number in 0..10 (0: never)")
    need(isinstance(cfg["ba"]["span"], int) and 1 <= cfg["ba"]["span"] <= 16, "ba.span", "an integer in 1..16")
    need(isinstance(cfg["ba"]["coarse_span"], int) and 0 <= cfg["ba"]["coarse_span"] <= 16, "ba.coarse_span",
         "an integer in 0..16 (0: off)")
    need(isinstance(cfg["refine"]["remask_rounds"], int) and 0 <= cfg["refine"]["remask_rounds"] <= 10,
         "refine.remask_rounds", "an integer in 0..10")
    need(isinstance(cfg["refine"]["remask_rigid_factor"], (int, float))
         and math.isfinite(cfg["refine"]["remask_rigid_factor"]) and 0.0 < cfg["refine"]["remask_rigid_factor"] <= 100.0,
         "refine.remask_rigid_factor", "a factor in (0, 100]")
    need(0.0 < cfg["refine"]["reseed_depth_diff"] <= 10.0, "refine.reseed_depth_diff", "a number in (0, 10]")
    need(isinstance(cfg["refine"]["reseed_carve"], (int, float)) and math.isfinite(cfg["refine"]["reseed_carve"])
         and 0.0 <= cfg["refine"]["reseed_carve"] < 1.0, "refine.reseed_carve", "a fraction in [0, 1)")
    need(math.isfinite(cfg["refine"]["final_w_depth"]) and 0.0 <= cfg["refine"]["final_w_depth"] <= 100.0,
         "refine.final_w_depth", "a weight in [0, 100]")
    for key in ("remask_iters", "final_iters"):
        need(isinstance(cfg["refine"][key], int) and cfg["refine"][key] >= 0, f"refine.{key}", "iterations >= 0")
    need(0 <= cfg["refine"]["opacity_reset"] < 1, "refine.opacity_reset", "an opacity in [0, 1) (0: off)")
    need(0 <= cfg["refine"]["prune_opacity"] < 1, "refine.prune_opacity", "an opacity in [0, 1)")
    need(cfg["refine"]["views"] in ("keyframes", "all"), "refine.views", "'keyframes' or 'all'")
    need(isinstance(cfg["refine"]["max_views"], int) and cfg["refine"]["max_views"] >= 1,
         "refine.max_views", "an integer >= 1")
    need(cfg["init"]["calib_frames"] >= 2, "init.calib_frames", "an integer >= 2")
    for key in ("lr_rotation", "lr_translation", "lr_exposure"):
        v = cfg["tracking"][key]
        need(math.isfinite(v) and 0 <= v < 1, f"tracking.{key}", "a step size in [0, 1)")
    for key, v in cfg["mapping"].items():
        if key.startswith("lr_"):
            need(math.isfinite(v) and 0 <= v < 1, f"mapping.{key}", "a step size in [0, 1)")
    validate_mask_config(mask_config(cfg))
    fc = cfg["features"]
    need(fc["provider"] in PROVIDER_NAMES, "features.provider", ", ".join(PROVIDER_NAMES))
    need(isinstance(fc["d_sem"], int) and 1 <= fc["d_sem"] <= 64, "features.d_sem", "an integer in 1..64")
    need(isinstance(fc["ae_frames"], int) and fc["ae_frames"] >= 1, "features.ae_frames", "an integer >= 1")
    need(fc["ae_steps"] >= 1 and fc["ae_samples_per_frame"] >= 16, "features.ae_steps", "ae_steps >= 1 and "
         "ae_samples_per_frame >= 16")
    for key in ("w_sem", "w_sc", "w_occ", "occ_gain"):
        v = cfg["mapping"][key]
        need(math.isfinite(v) and v >= 0, f"mapping.{key}", "a weight >= 0")
    need(cfg["mapping"]["sc_factor"] in (1, 2, 4), "mapping.sc_factor", "1, 2 or 4")
    need(cfg["mapping"]["sc_every"] >= 1, "mapping.sc_every", "an integer >= 1")


def _get(cfg, dotted):
    node = cfg
    for k in dotted.split("."):
        node = node[k]
    return node


class FrameCache:
    """Frames of the sequence at the working resolution, decoded on demand; unreadable frames
    are remembered (and logged once) so that the loop can skip them."""

    def __init__(self, seq: Sequence, log):
        self.seq, self.log = seq, log
        self._rgb: dict[int, np.ndarray] = {}
        self.bad: set[int] = set()

    def rgb(self, i: int) -> np.ndarray | None:
        if i in self.bad:
            return None
        if i not in self._rgb:
            try:
                img = self.seq.load_rgb(i)
            except (InputError, OSError, cv2.error) as err:
                self.bad.add(i)
                self.log(f"warning: skipping frame {i} ({self.seq.stems[i]}): {err}")
                return None
            self._rgb[i] = img
            if len(self._rgb) > 64:  # a bounded cache: the loop only looks back a few frames
                self._rgb.pop(next(iter(self._rgb)))
        return self._rgb[i]


def _prior_depth(seq: Sequence, i: int, mode: str, size: tuple[int, int]) -> np.ndarray | None:
    """Depth prior (H, W) metres-or-units for frame i, or None (sensor: the dataset's depth;
    files: SEQ_DIR/depth_prior/<stem>.npy or .png)."""
    if mode == "sensor":
        d = seq.load_depth(i)
    else:
        folder = Path(seq.path) / DEPTH_PRIOR_DIR
        stem = seq.stems[i]
        if (folder / f"{stem}.npy").is_file():
            try:
                d = np.load(folder / f"{stem}.npy").astype(np.float32)
            except (OSError, ValueError) as err:
                raise InputError(f"{folder / (stem + '.npy')}: cannot read depth prior ({err})") from None
            if d.ndim != 2:
                raise InputError(f"{folder / (stem + '.npy')}: expected an (H, W) depth array, got shape {d.shape}")
        elif (folder / f"{stem}.png").is_file():
            d = read_depth(folder / f"{stem}.png", seq.depth_scale)
        else:
            return None
        if d.shape[::-1] != tuple(size):
            d = cv2.resize(d, size, interpolation=cv2.INTER_NEAREST)
    if d is None:
        return None
    d = np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)
    return d


def _estimate_camera(seq: Sequence, cfg: dict, cache: FrameCache, log) -> tuple[Camera, str]:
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
    est = twoview.estimate_focal(frames)
    f = est.focal
    log(f"self-calibrated focal {f:.1f} px at {nw}x{nh} from {len(est.pairs)} pairs of the first {len(frames)} "
        f"frames (BA rms {est.rms_px:.2f} px, {time.perf_counter() - t0:.1f} s)")
    cx, cy = twoview.principal_point(nw, nh)
    return Camera(f, f, cx, cy, nw, nh).scaled(w, h), "self-calibrated"


def _inputs(rgb_u8, depth, conf, static, camera: Camera, cfg_t: TrackingConfig, w2c_guess, affine, *,
            track: bool, keyframe: bool, map_iters: int, frame_id: int, timestamp: float, track_depth: bool,
            features=None, feature_dim: int = 1):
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


class Stepper:
    """Runs slam_step with the host-side buffer management: keeps enough free Gaussian slots for
    a keyframe's spawn (doubling the capacity) and doubles the intersection buffer on overflow."""

    def __init__(self, params: StepParams, camera: Camera):
        self.params = params
        self.spawn = max_spawn(camera, params)

    def __call__(self, state, inputs: StepInputs, keyframe: bool):
        if keyframe:
            n_active = int(jnp.sum(state.pool.active))
            need = n_active + self.spawn
            if need > state.pool.capacity:
                state = eqx.tree_at(lambda s: s.pool, state, grow(state.pool, need))
        while True:
            new_state, out = slam_step(state, inputs, self.params)
            if not bool(out.overflow):
                return new_state, out
            if self.params.capacity >= MAX_CAPACITY:
                raise InputError(f"frame {int(inputs.frame_id)}: more than {MAX_CAPACITY} Gaussian-tile intersections; "
                                 "lower data.size or raise mapping.seed_stride")
            self.params = dataclasses.replace(self.params, capacity=self.params.capacity * 2)


@functools.partial(jax.jit, static_argnames=("capacity",))
def _map_view(pool: GaussianPool, w2c, camera: Camera, capacity: int):
    """Depth of the map's surface at a pose (0 where it is transparent, alpha <= 0.5) and its
    colour (uint8-range float, 0 where transparent), and whether the buffer overflowed (both 0 then)."""
    out = render_with_capacity(without_features(pool.renderable(w2c, camera)), w2c, camera, capacity=capacity)
    d = out.depth / jnp.maximum(out.alpha, 1e-6)
    seen = (out.alpha > 0.5) & jnp.isfinite(d)
    return jnp.where(seen, d, 0.0), jnp.where(seen[..., None], jnp.clip(out.color, 0, 1) * 255, 0.0), out.overflow


def mask_camera(camera: Camera, mcfg: MaskConfig) -> Camera:
    """The camera at masks.map_scale of the working size: the map view the masks test against."""
    s = float(mcfg.map_scale)
    return camera if s == 1.0 else camera.scaled(max(8, round(camera.width * s)), max(8, round(camera.height * s)))


def _map_views(frames, c2w: np.ndarray, pool: GaussianPool, camera: Camera):
    """(t, w2c (4, 4) float64, map depth, map colour uint8) of the map at each frame's pose."""
    poses = [jnp.asarray(_invert(c2w[t]), jnp.float32) for t in frames]
    if not poses:
        return
    cap = capacity_for(2 * max(int(required_capacity(pool.renderable(T, camera), T, camera)) for T in poses[::10]))
    for t, w2c in zip(frames, poses):
        d, c, overflow = _map_view(pool, w2c, camera, cap)
        while bool(overflow):  # a view needing more intersections than the sampled ones: grow, redo
            cap *= 2
            d, c, overflow = _map_view(pool, w2c, camera, cap)
        yield t, np.asarray(w2c, np.float64), np.asarray(d), np.asarray(c).astype(np.uint8)


def remask_with_map(frames, rgb_of, c2w: np.ndarray, keyframes, pool: GaussianPool, camera: Camera,
                    mcfg: MaskConfig) -> dict[int, np.ndarray]:
    """Motion masks recomputed, in frame order, by a fresh masker against the (refined) map
    rendered at the final poses ``c2w`` (N, 4, 4): its depth and colour drive the rigid-flow test,
    the long-term keyframes (``keyframes``) carry the rendered depth. The online masks were made
    against the map as it was at tracking time, with walker remnants and unfitted background;
    on teddy_walker_dev one such pass lifted the mean IoU from 0.41 to 0.68 (see README).
    ``rgb_of(t)``: frame t at the working size (None: unreadable, skipped). -> {frame: mask}."""
    masker = MotionMasker(np.asarray(camera.K, np.float64), (camera.width, camera.height), mcfg)
    kf = set(int(k) for k in keyframes)
    for t, w2c, d, c in _map_views(frames, c2w, pool, mask_camera(camera, mcfg)):
        rgb = rgb_of(t)
        if rgb is None:
            continue
        masker(t, rgb, w2c, d, c)
        if t in kf:
            masker.add_keyframe(t, rgb, d, w2c)
    return dict(masker.masks)


def _semantic_model(seq: Sequence, cfg: dict, cache: FrameCache, first: int, log):
    """(provider, frozen auto-encoder, d_sem) of the ``features`` config, or (None, None, 1)
    when features are off (the Gaussians then carry one unused feature channel)."""
    fc = cfg["features"]
    if not fc["enabled"]:
        return None, None, 1
    opts = {}
    if fc["provider"] in ("auto", "dino"):
        opts = {k: v for k, v in (fc.get("dino") or {}).items() if v is not None}
    provider = make_provider(fc["provider"], seq, **opts)
    stride = max(1, int(fc["ae_stride"]))
    idx = [i for i in range(first, len(seq), stride) if cache.rgb(i) is not None][: int(fc["ae_frames"])]
    ae, err = fit_sequence_autoencoder(provider, ((cache.rgb(i), i, seq.stems[i]) for i in idx),
                                       n_frames=len(idx), samples_per_frame=int(fc["ae_samples_per_frame"]),
                                       d_sem=int(fc["d_sem"]), seed=int(fc["seed"]), steps=int(fc["ae_steps"]))
    log(f"semantic features: {provider.description}; auto-encoder {provider.dim} -> {ae.d_sem} trained on "
        f"{len(idx)} frames (held-out relative error {err:.3f})")
    return provider, ae, ae.d_sem


def feature_pictures(feats: list[np.ndarray], n_sample: int = 20000, seed: int = 0) -> list[np.ndarray]:
    """(H, W, d) feature maps -> (H, W, 3) uint8 pictures: one PCA (3 components, fitted on a
    sample of all maps) so that colours are comparable across keyframes; 1-99 % range."""
    rng = np.random.default_rng(seed)
    x = np.concatenate([f.reshape(-1, f.shape[-1]) for f in feats])
    x = x[np.isfinite(x).all(1)]
    sample = x[rng.choice(len(x), min(n_sample, len(x)), replace=False)] if len(x) else np.zeros((1, feats[0].shape[-1]))
    mean = sample.mean(0)
    _, _, vt = np.linalg.svd(sample - mean, full_matrices=False)
    comp = vt[:3].T
    proj = (sample - mean) @ comp
    lo, hi = np.percentile(proj, 1, axis=0), np.percentile(proj, 99, axis=0)
    out = []
    for f in feats:
        p = (np.nan_to_num(f.reshape(-1, f.shape[-1])) - mean) @ comp
        p = np.clip((p - lo) / np.maximum(hi - lo, 1e-9), 0, 1)
        if p.shape[1] < 3:
            p = np.pad(p, ((0, 0), (0, 3 - p.shape[1])))
        out.append((p.reshape(f.shape[0], f.shape[1], 3) * 255).astype(np.uint8))
    return out


def _invert(T):
    return np.linalg.inv(T)


def move_anchored(pool: GaussianPool, frame_ids, T_world: np.ndarray) -> GaussianPool:
    """Move the Gaussians anchored at keyframe frame_ids[k] by the world motion T_world[k]
    (4, 4): means and orientations (host side, after a bundle adjustment)."""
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


def refine_frames(keyframes: list[int], tracked: list[int], views: str, max_views: int) -> list[int]:
    """The frames the global refinement fits: the keyframes, and with views='all' the other
    tracked frames too, evenly thinned so that at most max_views frames are held (keyframes
    always stay)."""
    kf = sorted(set(keyframes))
    if views == "keyframes":
        return kf
    others = sorted(set(tracked) - set(kf))
    room = max(max_views - len(kf), 0)
    if len(others) > room:
        others = [others[i] for i in np.unique(np.linspace(0, len(others) - 1, room).round().astype(int))] if room else []
    return sorted(kf + others)


def run_slam(seq: Sequence, cfg: dict, log=print, progress=None) -> RunResult:
    """The whole job on an opened sequence (see module doc). ``progress(i, n, info)`` is called
    after every frame."""
    validate_config(cfg)
    cv2.setRNGSeed(RANSAC_SEED)  # OpenCV's RANSAC (PnP, F) draws from its global generator
    timings = {"init": 0.0, "flow": 0.0, "step_track": 0.0, "step_map": 0.0, "ba": 0.0, "refine": 0.0}
    frame_ms: dict[str, list] = {"flow": [], "mask": [], "features": [], "track": [], "keyframe": []}
    n = len(seq)
    if n < 2:
        raise InputError(f"{seq.path}: {n} frame(s); SLAM needs at least 2")
    mode_cfg = cfg["prior"]["depth"]
    if mode_cfg == "sensor" and not seq.has_depth:
        raise InputError(f"{seq.path}: prior.depth=sensor but the sequence has no depth images")
    if mode_cfg == "files" and not (Path(seq.path) / DEPTH_PRIOR_DIR).is_dir():
        raise InputError(f"{Path(seq.path) / DEPTH_PRIOR_DIR}: prior.depth=files but the folder does not exist")
    mode = {"flow": "monocular", "sensor": "RGB-D", "files": "depth prior"}[mode_cfg]
    t_start = time.perf_counter()
    cache = FrameCache(seq, log)
    w, h = seq.size
    camera, focal_source = _estimate_camera(seq, cfg, cache, log)
    params, rparams = step_params(cfg, semantic=bool(cfg["features"]["enabled"]))
    K = np.asarray(camera.K, np.float64)
    mcfg = mask_config(cfg)
    masker = MotionMasker(K, (w, h), mcfg)
    cam_mask = mask_camera(camera, mcfg)
    mask_log: list[dict] = []
    dis = flowmod.make_dis(cfg["flow"]["preset"])
    px = w / REFERENCE_WIDTH

    # --- the first keyframe: its pseudo-depth from the sensor / prior, or two-view triangulation
    readable = [i for i in range(n) if cache.rgb(i) is not None] if n <= 2 else None
    first = next((i for i in range(n) if cache.rgb(i) is not None), None)
    if first is None or (readable is not None and len(readable) < 2):
        raise InputError(f"{seq.path}: fewer than 2 readable frames")
    if mode == "monocular":
        window = [cache.rgb(i) for i in range(first, min(n, first + cfg["init"]["max_gap"] + 1))]
        idx = [i for i, im in zip(range(first, n), window) if im is not None]
        frames = [im for im in window if im is not None]
        if len(frames) < 2:
            raise InputError(f"{seq.path}: fewer than 2 readable frames")
        j_local, _ = twoview.select_second_frame(frames, 0, preset=cfg["flow"]["preset"])
        init = twoview.initialize_two_view(frames[0], frames[j_local], K, preset=cfg["flow"]["preset"])
        kf_depth, kf_weight = frontend.plausible_depth(init.depth0, init.conf0.astype(np.float32))
        log(f"initialised from frames {idx[0]} and {idx[j_local]}: median flow {init.median_flow:.1f} px, "
            f"F inliers {init.inlier_ratio:.0%}, {np.mean(init.conf0 > 0.5):.0%} of pixels with depth confidence > 0.5")
        depth_scale = 1.0
    else:
        kf_depth = None
        for i in range(first, n):
            if cache.rgb(i) is not None:
                kf_depth = _prior_depth(seq, i, mode_cfg, (w, h))
                if kf_depth is not None:
                    first = i
                    break
        if kf_depth is None:
            raise InputError(f"{seq.path}: no frame has a {mode_cfg} depth")
        kf_weight = np.where(kf_depth > 0, frontend.DEPTH_CARRY_CAP, 0.0).astype(np.float32)
        depth_scale = float(np.median(kf_depth[kf_depth > 0]))
    timings["init"] = time.perf_counter() - t_start

    # semantic features: a provider (files / DINOv2 / plain) and the auto-encoder to d_sem,
    # trained on the first frames and frozen; only keyframes need features (the mapping target)
    t0 = time.perf_counter()
    provider, ae, feature_dim = _semantic_model(seq, cfg, cache, first, log)
    timings["features"] = time.perf_counter() - t0

    def encoded_features(i, rgb):
        """(h, w, d_sem) the provider's features of frame i through the frozen encoder (None: no provider)."""
        if provider is None:
            return None
        return np.asarray(encode_map(ae, jnp.asarray(provider(rgb, i, seq.stems[i])), (w, h)))

    def semantic_target(i, rgb):
        t1 = time.perf_counter()
        z = encoded_features(i, rgb)
        if z is not None:
            frame_ms["features"].append(1000 * (time.perf_counter() - t1))
        return z

    state = init_state(camera, n, int(cfg["keyframes"]["ring_size"]), feature_dim=feature_dim,
                       capacity=capacity_for(max_spawn(camera, params)), depth_scale=depth_scale)
    stepper = Stepper(params, camera)
    c2w = np.tile(np.eye(4), (n, 1, 1))
    ok = np.zeros(n, bool)
    affine = np.zeros(2)
    keyframes: list[int] = []
    kf_store: list[tuple] = []  # (rgb f32, depth, conf, static) of every keyframe
    ref_of = np.full(n, -1)  # reference keyframe of each frame
    rel = np.tile(np.eye(4), (n, 1, 1))  # w2c_t @ c2w_ref at tracking time (for re-anchoring)
    failures = []
    losses = []
    poor_since = None  # first frame of a run of frames with an alarming tracking loss
    extra_views: dict[int, list] = {}  # keyframe -> [(frame, grid obs, usable)] for the bundle adjustment

    def add_keyframe(i, w2c_guess, depth, weight, track, iters, static):
        nonlocal state, affine
        rgb = cache.rgb(i)
        conf = frontend.confidence_from_weight(weight) if mode == "monocular" else (depth > 0).astype(np.float32)
        conf = conf * static  # a mover's pseudo-depth is meaningless
        inp = _inputs(rgb, depth, conf, static, camera, params.tracking, w2c_guess, affine, track=track,
                      keyframe=True, map_iters=iters, frame_id=i, timestamp=float(seq.timestamps[i]),
                      track_depth=mode != "monocular", features=semantic_target(i, rgb), feature_dim=feature_dim)
        t0 = time.perf_counter()
        state, out = stepper(state, inp, True)
        jax.block_until_ready(out.w2c)
        timings["step_map"] += time.perf_counter() - t0
        frame_ms["keyframe"].append(1000 * (time.perf_counter() - t0))
        keyframes.append(i)
        kf_store.append([np.asarray(inp.rgb), depth, conf, static])
        if carve > 0:
            carve_seen_through(i, np.asarray(out.w2c, np.float64), depth, conf)
        masker.add_keyframe(i, rgb, depth * static, np.asarray(out.w2c, np.float64))
        affine = np.asarray(out.affine, np.float64)
        return out

    def motion_mask(t, rgb, w2c_guess):
        """M_t, with the static map's depth and colour at the guessed pose (rigid-flow test, track check)."""
        t0 = time.perf_counter()
        d_map = c_map = None
        if mcfg.enabled and int(jnp.sum(state.pool.active)) > 0:
            # at masks.map_scale of the working size (the masker resizes it): the intersection
            # buffer shrinks with the area, so does the render's cost
            cap = capacity_for(int(stepper.params.capacity * (cam_mask.width / camera.width) ** 2))
            w2c = jnp.asarray(w2c_guess, jnp.float32)
            d_map, c_map, over = _map_view(state.pool, w2c, cam_mask, cap)
            if bool(over):
                d_map, c_map, _ = _map_view(state.pool, w2c, cam_mask, stepper.params.capacity)
            d_map, c_map = np.asarray(d_map), np.asarray(c_map).astype(np.uint8)
        res = masker(t, rgb, w2c_guess, d_map, c_map)
        res.stats["ms"] = 1000 * (time.perf_counter() - t0)
        frame_ms["mask"].append(res.stats["ms"])
        mask_log.append(dict(frame=t, **res.stats))
        if res.changed:
            apply_backfill(res.changed)
        return res.mask

    def apply_backfill(changed):
        """Earlier masks grew (a mover that was there before): keyframes among them drop the
        Gaussians they seeded inside the new mask, and their stored masks follow."""
        nonlocal state
        pool = state.pool
        removed = 0
        for f, m in changed.items():
            if f in kf_slot:
                k = kf_slot[f]
                kf_store[k][3] = (~m).astype(np.float32)
                sel = anchored_in_mask(pool.gaussians.means, pool.anchor, jnp.int32(f),
                                       jnp.asarray(_invert(c2w[f]), jnp.float32), jnp.asarray(K, jnp.float32),
                                       jnp.asarray(m))
                removed += int(jnp.sum(sel & pool.active))
                pool = pool.with_active(pool.active & ~sel)
        ring = state.keyframes
        for s_, fid in enumerate(np.asarray(ring.frame_ids)):
            if int(fid) in changed:
                ring = eqx.tree_at(lambda r: r.masks, ring, ring.masks.at[s_].set(jnp.asarray(changed[int(fid)])))
        state = eqx.tree_at(lambda s: (s.pool, s.keyframes), state, (pool, ring))
        if removed:
            log(f"backfill: masks of {len(changed)} earlier frames grew; {removed} Gaussians seeded on the mover removed")

    carve = float(cfg["mapping"]["carve"])
    carve_views: list[tuple[np.ndarray, np.ndarray]] = []  # (w2c, carving depth) of the last keyframes
    carved = 0

    def carve_seen_through(i, w2c_k, depth, conf):
        """Online free-space carving (mapping.seen_through) after keyframe i was mapped: its
        confident pseudo-depth (``conf`` is zero on its mask) against the Gaussians of the others,
        the last CARVE_KEYFRAMES keyframes' against those it spawned."""
        nonlocal state, carve_views, carved
        d_k = carving_depth(depth, conf, CARVE_MIN_CONFIDENCE, max(0, int(round(CARVE_EDGE_PX * px))))
        Ts = np.stack([T for T, _ in carve_views]) if carve_views else np.zeros((0, 4, 4))
        ds = np.stack([d for _, d in carve_views]) if carve_views else np.zeros((0, h, w), np.float32)
        pool = state.pool
        hit = seen_through(pool.gaussians.means, pool.anchor, jnp.int32(i), jnp.asarray(w2c_k, jnp.float32),
                           jnp.asarray(d_k), jnp.asarray(Ts, jnp.float32), jnp.asarray(ds), jnp.asarray(K, jnp.float32),
                           jnp.float32(carve))
        hit = hit & pool.active
        carved += int(jnp.sum(hit))
        state = eqx.tree_at(lambda s_: s_.pool, state, pool.with_active(pool.active & ~hit))
        carve_views = (carve_views + [(w2c_k, d_k)])[-CARVE_KEYFRAMES:]

    kf_slot: dict[int, int] = {}
    static0 = (~motion_mask(first, cache.rgb(first), np.eye(4))).astype(np.float32)
    kf_slot[first] = 0
    out = add_keyframe(first, np.eye(4), kf_depth, kf_weight, track=False, iters=int(cfg["mapping"]["init_iters"]),
                       static=static0)
    kf_weight = kf_weight * static0
    c2w[first], ok[first], ref_of[first] = np.eye(4), True, first
    kf, kf_pose = first, np.eye(4)  # reference keyframe and its c2w
    log(f"frame {first}: first keyframe, {int(out.n_active)} Gaussians")
    prev = [first]
    for t in range(first + 1, n):
        rgb = cache.rgb(t)
        if rgb is None:
            continue
        t0 = time.perf_counter()
        fl = flowmod.flow_with_check(cache.rgb(kf), rgb, preset=cfg["flow"]["preset"], dis=dis)
        # constant velocity in the world frame, then PnP against the keyframe's pseudo-depth
        w2c_prev = _invert(c2w[prev[-1]])
        if len(prev) >= 2:
            vel = w2c_prev @ c2w[prev[-2]]
            w2c_cv = vel @ w2c_prev
        else:
            w2c_cv = w2c_prev
        guess = frontend.pnp_guess(kf_depth, kf_weight, fl, K, w2c_cv @ kf_pose)
        timings["flow"] += time.perf_counter() - t0
        frame_ms["flow"].append(1000 * (time.perf_counter() - t0))
        if not guess.ok:
            failures.append(t)
            log(f"warning: frame {t}: PnP against keyframe {kf} failed ({guess.inliers} inliers); "
                "tracking from constant velocity and making it a keyframe")
        w2c_guess = guess.T_rt @ _invert(kf_pose)
        static_t = (~motion_mask(t, rgb, w2c_guess)).astype(np.float32)
        med = frontend.median_flow(fl)
        is_kf = (med > cfg["keyframes"]["flow_px"] * px or t - kf >= cfg["keyframes"]["max_gap"] or not guess.ok
                 or t == n - 1)
        depth_t, weight_t = None, None
        if is_kf:
            if mode == "monocular":
                depth_t, weight_t = frontend.fuse_keyframe_depth(kf_depth, kf_weight, fl, guess.T_rt, K)
            else:
                depth_t = _prior_depth(seq, t, mode_cfg, (w, h))
                if depth_t is None:
                    is_kf = False  # wait for a frame with depth
                else:
                    weight_t = np.where(depth_t > 0, frontend.DEPTH_CARRY_CAP, 0.0).astype(np.float32)
        if is_kf:
            kf_slot[t] = len(keyframes)
            out = add_keyframe(t, w2c_guess, depth_t, weight_t, track=True, iters=int(cfg["mapping"]["iters"]),
                               static=static_t)
            weight_t = weight_t * static_t  # PnP of the next frames ignores the mover
        else:
            if cfg["ba"]["enabled"] and (mode == "monocular" or cfg["ba"]["with_depth_prior"]):
                g_obs, g_use = twoview.grid_observations(fl)
                g_use = g_use & ~twoview.point_in_mask(static_t < 0.5, g_obs)  # not on a mover in t
                extra_views.setdefault(kf, []).append((t, g_obs, g_use))
            d_track = _prior_depth(seq, t, mode_cfg, (w, h)) if mode != "monocular" else None
            dz = np.zeros((h, w), np.float32) if d_track is None else d_track
            # the photometric refinement of a non-keyframe only feeds the bundle adjustment's start
            # (which re-estimates it); by default it runs on keyframes and when PnP failed
            track = bool(cfg["tracking"]["every_frame"]) or not guess.ok
            inp = _inputs(rgb, dz, (dz > 0).astype(np.float32), static_t, camera, params.tracking, w2c_guess,
                          affine, track=track, keyframe=False, map_iters=0, frame_id=t,
                          timestamp=float(seq.timestamps[t]), track_depth=d_track is not None,
                          feature_dim=feature_dim)
            t1 = time.perf_counter()
            state, out = stepper(state, inp, False)
            jax.block_until_ready(out.w2c)
            timings["step_track"] += time.perf_counter() - t1
            frame_ms["track"].append(1000 * (time.perf_counter() - t1))
        w2c_t = np.asarray(out.w2c, np.float64)
        affine = np.asarray(out.affine, np.float64)
        loss = float(out.track_loss)
        if np.isfinite(loss):
            ref_loss = float(np.median(losses[-50:])) if len(losses) > 10 else None
            losses.append(loss)
            poor = ref_loss is not None and loss > LOSS_ALARM_FACTOR * ref_loss
            if poor and poor_since is None:
                poor_since = t
                log(f"warning: frame {t}: tracking loss {loss:.4f} is {loss / ref_loss:.1f}x the recent median "
                    "(occlusion, blur or a poor map view); PnP on the flow keeps the pose")
            elif not poor and poor_since is not None:
                log(f"frame {t}: tracking loss back to normal after {t - poor_since} frames")
                poor_since = None
            if poor and guess.ok:
                w2c_t = w2c_guess  # the photometric refinement is not trusted against a poor view
        c2w[t], ok[t], ref_of[t] = _invert(w2c_t), True, kf
        rel[t] = w2c_t @ kf_pose
        if is_kf:
            kf, kf_pose, kf_depth, kf_weight = t, c2w[t], depth_t, weight_t
            ref_of[t] = t
            rel[t] = np.eye(4)
        prev = (prev + [t])[-2:]
        if progress is not None:
            progress(t, n, dict(loss=loss, keyframes=len(keyframes), gaussians=int(out.n_active)))
    if ok.sum() < 2:
        raise InputError(f"{seq.path}: fewer than 2 usable frames")

    if carve > 0:
        log(f"online free-space carving: {carved} Gaussians that a keyframe saw through removed")

    # --- global bundle adjustment of the keyframes (flow tracks), then the photometric refinement;
    # the other frames keep their pose relative to their reference keyframe, Gaussians move with
    # the keyframe that spawned them
    kf_c2w = c2w[keyframes]
    pool = state.pool
    cam_final = camera
    slot = {k: s for s, k in enumerate(keyframes)}

    def reanchor(new_kf_c2w):
        for t in np.flatnonzero(ok):
            c2w[t] = _invert(rel[t] @ _invert(new_kf_c2w[slot[ref_of[t]]]))

    # with a depth prior the flow-only adjustment throws the depth away (teddy RGB-D: 1.49 cm with it,
    # 0.8 cm without): by default it runs in monocular mode only
    use_ba = cfg["ba"]["enabled"] and (mode == "monocular" or cfg["ba"]["with_depth_prior"])
    if use_ba and len(keyframes) >= 3:
        t0 = time.perf_counter()
        images = [np.round(k[0] * 255).astype(np.uint8) for k in kf_store]
        span = int(cfg["ba"]["span"])
        fix_focal = focal_source == "calibration" or not cfg["ba"]["focal"]
        try:
            # 1) the keyframes (wide baselines) on their flow tracks: first over the coarse span,
            # whose longer tracks tie the chain's scale (its solution hardly depends on the start),
            # then over the span from there (the short tracks' minima are many and equally deep:
            # teddy_walker_dev, one run's keyframes: 3.14 cm from the online poses, 1.69 cm from
            # the span-5 solution, rms 0.41 / 0.40 px; tum_fr3_teddy 1.65 cm either way)
            kf_masks = [k[3] < 0.5 for k in kf_store]
            w2c_start, K_start = np.stack([_invert(c) for c in kf_c2w]), K
            coarse = int(cfg["ba"]["coarse_span"])
            if coarse > span:
                try:
                    stars_c = twoview.keyframe_stars(images, keyframes, coarse, preset=cfg["flow"]["preset"],
                                                     masks=kf_masks)
                    w2c_start, K_start, rms_c, _ = twoview.bundle_adjust_poses(stars_c, keyframes, w2c_start, K,
                                                                               fix_focal=fix_focal)
                    log(f"bundle adjustment over span {coarse} first: rms {rms_c:.2f} px")
                except InputError as err:  # the span-3 adjustment still runs, from the online poses
                    log(f"warning: bundle adjustment over span {coarse} skipped: {err}")
            stars = twoview.keyframe_stars(images, keyframes, span, preset=cfg["flow"]["preset"], masks=kf_masks)
            w2c_kf, K_ba, rms, n_obs, structure = twoview.bundle_adjust_poses(
                stars, keyframes, w2c_start, K_start, fix_focal=fix_focal, return_structure=True)
            kf_ba = {k: _invert(T) for k, T in zip(keyframes, w2c_kf)}
            # 2) every other frame: motion-only PnP against the adjusted points of its reference
            # keyframe, observed through its flow from that keyframe on the same grid (a joint
            # adjustment of all frames let the short-baseline frames pull the keyframes: teddy
            # keyframe ATE 1.36 cm alone, 2.17 cm jointly; this is also ~40 s cheaper)
            points = {ref: (pts, z, good) for ref, pts, z, good in structure}
            ba_c2w = dict(kf_ba)
            for ref, views in extra_views.items():
                if ref not in points:
                    continue
                pts, z, good = points[ref]
                idx = twoview.grid_index(pts, w)
                X = frontend.lift_dense(z, pts, K_ba)[good]
                for f, obs, usable in views:
                    sel = usable[idx[good]]
                    g = frontend.pnp_points(X[sel], obs[idx[good]][sel].astype(np.float64), K_ba, rel[f])
                    if g.ok:
                        ba_c2w[f] = _invert(g.T_rt @ _invert(kf_ba[ref]))
            observed = sorted(ba_c2w)
            w2c_ba = [_invert(ba_c2w[f]) for f in observed]
        except InputError as err:
            log(f"warning: bundle adjustment skipped: {err}")
        else:
            ba_c2w = {f: _invert(T) for f, T in zip(observed, w2c_ba)}
            new_kf_c2w = np.stack([ba_c2w.get(k, c2w[k]) for k in keyframes])
            pool = move_anchored(pool, keyframes, new_kf_c2w @ np.stack([_invert(c) for c in kf_c2w]))
            reanchor(new_kf_c2w)  # frames the adjustment did not see keep their relative pose
            for f, c in ba_c2w.items():
                c2w[f] = c
            kf_c2w = new_kf_c2w
            cam_final = Camera(K_ba[0, 0], K_ba[1, 1], K_ba[0, 2], K_ba[1, 2], w, h)
            timings["ba"] = time.perf_counter() - t0
            log(f"bundle adjustment of {len(observed)} frames ({len(keyframes)} keyframes): {len(stars)} stars, "
                f"{n_obs} keyframe observations, rms {rms:.2f} px, focal {float(camera.fx):.2f} -> {K_ba[0, 0]:.2f} px "
                f"({timings['ba']:.1f} s)")

    refine_views = [0]  # frames the last refinement fitted (for the log)
    view_rgb: dict[int, np.ndarray | None] = {}  # non-keyframe views, uint8, kept across the refinements

    def refine(pool, kf_c2w, cam, iters, seed, masks, reset, final=False):
        """The photometric refinement over the keyframes and (refine.views: all) the other tracked
        frames: the keyframes bring their pseudo-depth, every frame its colour off its motion mask
        (a region a mover hid in every keyframe is filled from the frames that saw it). ``reset``:
        start with the opacity reset (the first and the last refinement: the fit needs ~600
        iterations to recover from it, so a reset before each 300-iteration round loses more than
        it gains; teddy_walker_dev, final map, 300 / 600 / 1200 iterations after a reset: 18.0 /
        18.6 / 19.0 dB behind the walker, 17.5 dB without). ``final``: the final fit, whose
        pseudo-depth weight is refine.final_w_depth in monocular mode (the flow pseudo-depth of the
        far background is the least reliable; RGB-D and depth priors keep mapping.w_depth), after
        the wide-baseline reseed."""
        if final:
            pool = wide_reseed(pool)
        if iters <= 0:
            return pool, kf_c2w, cam
        frames = refine_frames(keyframes, [int(t) for t in np.flatnonzero(ok)], cfg["refine"]["views"],
                               int(cfg["refine"]["max_views"]))
        rgb, depth, conf, static, w2c, used = [], [], [], [], [], []
        for t in frames:
            if t in slot:
                k = kf_store[slot[t]]
                rgb.append(k[0]), depth.append(k[1]), conf.append(k[2]), static.append(k[3])
                w2c.append(_invert(kf_c2w[slot[t]])), used.append(t)
                continue
            if t not in view_rgb:  # decoded once for all the refinements (the frame cache is bounded)
                view_rgb[t] = cache.rgb(t)
            if view_rgb[t] is None:
                continue
            used.append(t)
            rgb.append(view_rgb[t].astype(np.float32) / 255.0)
            depth.append(np.zeros((h, w), np.float32)), conf.append(np.zeros((h, w), np.float32))
            m = masks.get(t)
            static.append(np.ones((h, w), np.float32) if m is None else (~m).astype(np.float32))
            w2c.append(_invert(c2w[t]))
        views = Views(rgb=jnp.asarray(np.stack(rgb)), depth=jnp.asarray(np.stack(depth)),
                      confidence=jnp.asarray(np.stack(conf)), static=jnp.asarray(np.stack(static)),
                      w2c=jnp.asarray(np.stack(w2c), jnp.float32))
        del rgb, depth, conf, static
        frames = used
        refine_views[0] = len(frames)
        pool, w2c_ref, cam, _, _ = refine_global(pool, cam, views, iters, depth_scale,
                                                 dataclasses.replace(rparams, step=stepper.params,
                                                                     opacity_reset=rparams.opacity_reset if reset else 0.0,
                                                                     w_depth=final_w_depth if final else None),
                                                 seed=seed, log=log)
        if rparams.refine_poses:
            c2w_ref = {t: _invert(T) for t, T in zip(frames, w2c_ref)}
            kf_c2w = np.stack([c2w_ref[k] for k in keyframes])
            reanchor(kf_c2w)
            for t, c in c2w_ref.items():  # the other refined frames keep their own refined pose
                c2w[t] = c
        return pool, kf_c2w, cam

    def wide_reseed(pool):
        """Before the final fit: every keyframe triangulated against a wide-baseline partner at the
        final poses (``frontend.wide_baseline_depth``); where the map's surface is further than
        refine.reseed_depth_diff (relative) from that depth, Gaussians are seeded on it. The online
        keyframe depth comes from neighbours a few cm apart, whose parallax of a far background is
        a few px, near the flow noise; the final fit, after its opacity reset, keeps what the views
        agree with. refine.reseed_carve > 0: then the Gaussians in the free space in front of any
        keyframe's wide-baseline depth (nearer than 1 - reseed_carve of it) are removed. Both were
        added when the keyframe filter weighted by the triangulated point's own angle and the
        online far background sat at 0.15-0.8 x its depth (``frontend.fuse_keyframe_depth``)."""
        if mode != "monocular" or not cfg["refine"]["wide_reseed"] or len(keyframes) < 2:
            return pool
        t0 = time.perf_counter()
        Kf = np.asarray(cam_final.K, np.float64)
        poses = {k: kf_c2w[s_] for s_, k in enumerate(keyframes)}
        fdim = pool.gaussians.features.shape[1]
        kf_rgb = lambda j: np.rint(kf_store[slot[j]][0] * 255).astype(np.uint8)  # noqa: E731 (stored as u8 / 255)
        seeds, used, observed = [], 0, []
        carve = float(cfg["refine"]["reseed_carve"])
        for k, w2c_k, d_map, _ in _map_views(keyframes, poses, pool, cam_final):
            others = {j: c for j, c in poses.items() if j != k}
            nearest = min(float(np.linalg.norm((w2c_k @ c)[:3, 3])) for c in others.values())
            x = frontend.wide_partner(w2c_k, others, nearest)
            if x is None:
                continue
            used += 1
            rgb_k = kf_rgb(k)
            d_wide, _ = frontend.wide_baseline_depth(rgb_k, kf_rgb(x), w2c_k @ poses[x], Kf, preset=cfg["flow"]["preset"],
                                                     dis=dis, static_x=kf_store[slot[x]][3] > 0.5)
            static_k, tol = kf_store[slot[k]][3] > 0.5, float(cfg["refine"]["reseed_depth_diff"])
            if carve > 0:
                observed.append((w2c_k, np.where(static_k, d_wide, 0.0)))
            off = depth_is_off(d_wide, d_map, static_k, tol)
            if not off.any():
                continue
            # the final fit has no feature term: the new Gaussians take their pixel's semantic
            # features (the keyframe's mapping target, recomputed: ~0.2 s with DINOv2)
            z = encoded_features(k, rgb_k)
            g = seed_from_depth(rgb_k[None], d_wide[None], ~off[None], poses[k][None], Kf,
                                int(cfg["mapping"]["seed_stride"]), fdim, None if z is None else z[None])
            if g.count:
                seeds.append((k, g))
        n_new = 0
        for k, g in seeds:
            pool = add_gaussians(pool, g, anchor=k)
            n_new += g.count
        active = pool.active
        K_j = jnp.asarray(Kf, jnp.float32)
        for w2c_k, d_obs in observed:  # after the seeding: a seed in front of another view's surface goes too
            active = active & ~in_free_space(pool.gaussians.means, jnp.asarray(w2c_k, jnp.float32), K_j,
                                             jnp.asarray(d_obs, jnp.float32), carve)
        n_carved = int(jnp.sum(pool.active) - jnp.sum(active))
        pool = pool.with_active(active)
        timings["reseed"] = time.perf_counter() - t0
        log(f"wide-baseline reseed: {used} of {len(keyframes)} keyframes triangulated against a wide-baseline "
            f"partner, {n_new} Gaussians seeded where the map's depth was off, {n_carved} in front of the "
            f"wide-baseline surfaces removed ({timings['reseed']:.1f} s)")
        return pool

    rounds = int(cfg["refine"]["remask_rounds"]) if mcfg.enabled and cfg["refine"]["iters"] > 0 else 0
    final_w_depth = float(cfg["refine"]["final_w_depth"]) if mode == "monocular" else None
    if cfg["refine"]["iters"] > 0:
        t0 = time.perf_counter()
        f_before = float(cam_final.fx)
        pool, kf_c2w, cam_final = refine(pool, kf_c2w, cam_final, int(cfg["refine"]["iters"]), 0, masker.masks, True,
                                         final=rounds == 0)
        timings["refine"] = time.perf_counter() - t0
        log(f"global refinement: {cfg['refine']['iters']} iterations over {refine_views[0]} frames "
            f"({len(keyframes)} keyframes; poses "
            f"{'on' if rparams.refine_poses else 'off'}, focal {f_before:.2f} -> {float(cam_final.fx):.2f} px, "
            f"{timings['refine']:.1f} s)")

    # --- offline mask rounds: masks again against the refined map at the final poses, Gaussians
    # their keyframe seeded inside the new masks removed, the map refined with the new masks
    masks_out = dict(masker.masks)
    timings["remask"] = 0.0
    trust_map = bool(cfg["refine"]["remask_trust_map"])
    mcfg_rounds = dataclasses.replace(mcfg, rigid_factor=float(cfg["refine"]["remask_rigid_factor"]),
                                      map_photo=trust_map, backfill_map=trust_map, backfill_extent=trust_map,
                                      rest=trust_map)
    veto_from = int(cfg["refine"]["remask_veto_from"])
    for r in range(rounds):
        t0 = time.perf_counter()
        tracked = [int(t) for t in np.flatnonzero(ok)]
        veto = trust_map and 0 < veto_from <= r + 1
        new = remask_with_map(tracked, cache.rgb, c2w, keyframes, pool, cam_final,
                              dataclasses.replace(mcfg_rounds, map_veto=veto))
        K_f = jnp.asarray(np.asarray(cam_final.K), jnp.float32)
        active = pool.active
        for s_, (k, c) in enumerate(zip(keyframes, kf_c2w)):
            if k not in new:
                continue
            static = (~new[k]).astype(np.float32)
            kf_store[s_][2] = kf_store[s_][2] * static  # a mover's pseudo-depth is meaningless
            kf_store[s_][3] = static
            active = active & ~anchored_in_mask(pool.gaussians.means, pool.anchor, jnp.int32(k),
                                                jnp.asarray(_invert(c), jnp.float32), K_f, jnp.asarray(new[k]))
        removed = int(jnp.sum(pool.active) - jnp.sum(active))
        pool = pool.with_active(active)
        masks_out.update(new)
        t1 = time.perf_counter()
        last = r == rounds - 1  # the last round's refinement is the final fit: longer, after an opacity reset
        iters = int(cfg["refine"]["final_iters" if last else "remask_iters"])
        pool, kf_c2w, cam_final = refine(pool, kf_c2w, cam_final, iters, r + 1, masks_out, last, final=last)
        timings["remask"] += time.perf_counter() - t0
        log(f"mask round {r + 1}/{rounds}: {len(new)} frames re-masked against the refined map "
            f"(mean dynamic {np.mean([m.mean() for m in new.values()]):.1%}), {removed} Gaussians seeded inside "
            f"the new masks removed, {iters} refinement iterations "
            f"({t1 - t0:.1f} + {time.perf_counter() - t1:.1f} s)")

    # final renders at the keyframes (mesh)
    cap = capacity_for(max(int(required_capacity(pool.renderable(T, cam_final), T, cam_final))
                           for T in (jnp.asarray(_invert(c), jnp.float32) for c in kf_c2w)))
    rend = jax.jit(lambda T: render_with_capacity(pool.renderable(T, cam_final), T, cam_final, capacity=cap))
    kf_depths, kf_feats = [], []
    for c in kf_c2w:
        o = rend(jnp.asarray(_invert(c), jnp.float32))
        a = np.asarray(o.alpha)
        kf_depths.append(np.where(a > 0.5, np.asarray(o.depth) / np.maximum(a, 1e-6), 0.0))
        if provider is not None:
            kf_feats.append(np.asarray(o.features, np.float32) / np.maximum(a, 1e-6)[..., None])
    semantics = feature_pictures(kf_feats) if kf_feats else []
    timings["total"] = time.perf_counter() - t_start
    traj = Trajectory(seq.timestamps[ok], c2w[ok])
    return RunResult(sequence=seq, camera=cam_final, trajectory=traj, frame_ok=ok, keyframes=keyframes, pool=pool,
                     kf_depths=np.stack(kf_depths), kf_c2w=kf_c2w, mode=mode, focal_source=focal_source,
                     timings=timings, capacity=stepper.params.capacity, failures=failures, frame_ms=frame_ms,
                     masks=masks_out, mask_log=mask_log, semantics=semantics,
                     feature_provider=provider.name if provider is not None else "off")
