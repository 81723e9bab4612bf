"""What a run returns: the final renders at the keyframes and the :class:`RunResult`."""

from __future__ import annotations

from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np

from rosejax.core.state import GaussianPool
from rosejax.core.types import Camera
from rosejax.io import Sequence, Trajectory
from rosejax.pipeline.context import Context
from rosejax.pipeline.records import RunState, invert
from rosejax.backend.views import pool_render
from rosejax.raster import capacity_for, required_capacity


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
    #: per-frame milliseconds: flow + PnP, motion mask, semantic features, tracking steps, keyframe steps
    frame_ms: dict = field(default_factory=dict)
    #: per-frame motion-mask statistics (fraction dynamic, evidence, track, I*, ms)
    mask_log: list = field(default_factory=list)
    #: (H, W, 3) uint8 PCA picture of the rendered semantic features at each keyframe
    semantics: list = field(default_factory=list)
    feature_provider: str = "off"
    #: the learned model files the run used: key -> "package==version sha256"
    models: dict = field(default_factory=dict)
    #: the time budget: stage -> {"s", "s_per_frame"} (RunLog.budget)
    budget: dict = field(default_factory=dict)
    #: tracking loss (rosejax.frontend.reloc): the frames lost (no pose: frame_ok False), each loss
    #: ({frame, reason}) and each relocalisation ({frame, keyframe, via, lost_from, lost_frames, ...})
    lost: list = field(default_factory=list)
    loss_events: list = field(default_factory=list)
    relocalised: list = field(default_factory=list)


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


def keyframe_renders(s: RunState) -> tuple[np.ndarray, list[np.ndarray]]:
    """The final map's depth (0 where alpha <= 0.5) and semantic features at every keyframe."""
    cam, pool = s.camera, s.pool
    poses = [jnp.asarray(invert(c), jnp.float32) for c in s.kf_c2w()]
    cap = capacity_for(max(int(required_capacity(pool.renderable(T, cam), T, cam)) for T in poses))
    depths, feats = [], []
    for T in poses:
        o = pool_render(pool, T, cam, cap)
        a = np.asarray(o.alpha)
        depths.append(np.where(a > 0.5, np.asarray(o.depth) / np.maximum(a, 1e-6), 0.0))
        if s.semantic is not None:
            feats.append(np.asarray(o.features, np.float32) / np.maximum(a, 1e-6)[..., None])
    return np.stack(depths), feats


def run_result(ctx: Context, s: RunState) -> RunResult:
    """The run's result: trajectory, map, masks, the final renders, timings."""
    import time

    with ctx.log.stage("final_renders"):
        kf_depths, kf_feats = keyframe_renders(s)
    ctx.log.timings["total"] = time.perf_counter() - ctx.t_start
    budget, line = ctx.log.budget(ctx.n)
    ctx.log(line)
    ok = s.poses.ok
    return RunResult(sequence=ctx.seq, camera=s.camera, trajectory=Trajectory(ctx.seq.timestamps[ok], s.poses.c2w[ok]),
                     frame_ok=ok, keyframes=s.keyframes.frames, pool=s.pool, kf_depths=kf_depths, kf_c2w=s.kf_c2w(),
                     mode=ctx.mode, focal_source=s.focal_source, timings=ctx.log.timings, capacity=s.capacity,
                     failures=list(s.front.failures), frame_ms=ctx.log.frame_ms, masks=s.masks,
                     mask_log=list(s.mask_log), semantics=feature_pictures(kf_feats) if kf_feats else [],
                     feature_provider=s.semantic[0].name if s.semantic is not None else "off",
                     models=models_used(ctx, s), budget=budget, lost=list(s.front.lost),
                     loss_events=list(s.front.loss_events), relocalised=list(s.front.relocalised))


def frame_status(result: RunResult) -> list[str]:
    """Each input frame's status for frames.txt: tracked, relocalised (the frame a relocalisation
    accepted; tracked from there), lost (tracking lost: no pose) or unread (could not be read)."""
    lost, reloc = set(result.lost), {e["frame"] for e in result.relocalised}
    return ["lost" if i in lost else "unread" if not ok else "relocalised" if i in reloc else "tracked"
            for i, ok in enumerate(result.frame_ok)]


def loss_metrics(result: RunResult) -> dict:
    """metrics.json's record of the tracking losses: the lost frames (and as ranges), each loss's
    first frame and reason, each relocalisation."""
    lost = sorted(int(i) for i in result.lost)
    ranges, start = [], None
    for k, i in enumerate(lost):
        start = i if start is None else start
        if k + 1 == len(lost) or lost[k + 1] != i + 1:
            ranges.append(f"{start}-{i}" if i > start else f"{start}")
            start = None
    return dict(lost_count=len(lost), lost_ranges=ranges, lost_frames=lost, losses=list(result.loss_events),
                relocalised=list(result.relocalised))


def models_used(ctx: Context, s: RunState) -> dict:
    """key -> "package==version sha256:..." of each learned model file the run used."""
    from rosejax.models import MODELS

    used = (["selfie"] if ctx.person is not None else []) + (
        ["dino"] if s.semantic is not None and s.semantic[0].name == "dino" else [])
    return {k: f"{MODELS[k].requirement} sha256:{MODELS[k].sha256}" for k in used}
