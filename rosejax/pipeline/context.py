"""What every stage reads and none writes: the sequence, the settings derived from the config,
the frame reader, and the one place where timings and log lines are collected."""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from rosejax.backend.refine import RefineParams
from rosejax.config.build import mask_config, step_params
from rosejax.config.validate import validate_config
from rosejax.core.constants import REFERENCE_WIDTH
from rosejax.core.step import StepParams
from rosejax.errors import InputError
from rosejax.frontend import flow as flowmod
from rosejax.frontend.masks import MaskConfig
from rosejax.geometry.epipolar import FundamentalMemo
from rosejax.io import Sequence
from rosejax.io.images import read_depth

#: files in SEQ_DIR/depth_prior/ (see README "Depth priors")
DEPTH_PRIOR_DIR: str = "depth_prior"
#: frames kept decoded: the loop only looks back a few frames
FRAME_CACHE_SIZE: int = 64
#: depth modes of the ``prior.depth`` setting
MODES: dict[str, str] = {"flow": "monocular", "sensor": "RGB-D", "files": "depth prior"}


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
            if len(self._rgb) > FRAME_CACHE_SIZE:
                self._rgb.pop(next(iter(self._rgb)))
        return self._rgb[i]


class RunLog:
    """Seconds per stage, milliseconds per frame and the log lines of a run, in one place."""

    FRAME_KEYS = ("flow", "mask", "features", "track", "keyframe")

    def __init__(self, log: Callable[[str], None] = print):
        self.log = log
        self.timings: dict[str, float] = {"init": 0.0, "flow": 0.0, "step_track": 0.0, "step_map": 0.0, "ba": 0.0,
                                          "refine": 0.0}
        self.frame_ms: dict[str, list[float]] = {k: [] for k in self.FRAME_KEYS}
        self._inner: list[float] = []  # the open stages' time spent in stages inside them

    @contextlib.contextmanager
    def stage(self, name: str, frame_key: str | None = None):
        """Adds the block's seconds to timings[name] (and its milliseconds to frame_ms[frame_key]).
        A stage inside another is that stage's time only: the outer one gets the rest, so the
        stages add up to no more than the run (the time budget)."""
        t0 = time.perf_counter()
        self._inner.append(0.0)
        try:
            yield
        finally:
            dt = time.perf_counter() - t0
            own = dt - self._inner.pop()
            if self._inner:
                self._inner[-1] += dt
            self.timings[name] = self.timings.get(name, 0.0) + own
            if frame_key is not None:
                self.frame_ms[frame_key].append(1000 * dt)

    def budget(self, n_frames: int) -> tuple[dict, str]:
        """The time budget: stage -> {"s", "s_per_frame"} (the stages, then "online": until the
        last frame was tracked and masked, and "total"), and its one-line summary."""
        return budget_table(self.timings, n_frames)

    def __call__(self, msg: str) -> None:
        self.log(msg)


def budget_table(timings: dict, n_frames: int, title: str = "time budget") -> tuple[dict, str]:
    """stage -> {"s", "s_per_frame"} of ``timings`` (seconds per stage; "online" and "total" are
    sums of the others and come last), the stages by cost, and its one-line summary."""
    stages = {k: v for k, v in timings.items() if k not in ("online", "total") and v > 0}
    order = sorted(stages, key=stages.get, reverse=True) + [k for k in ("online", "total") if k in timings]
    n = max(n_frames, 1)
    table = {k: {"s": round(timings[k], 2), "s_per_frame": round(timings[k] / n, 4)} for k in order}
    return table, f"{title} (s/frame): " + ", ".join(f"{k} {table[k]['s_per_frame']:.3f}" for k in order)


@dataclass(frozen=True)
class Context:
    seq: Sequence
    cfg: dict  # the resolved config (saved with the outputs)
    mode: str  # monocular / RGB-D / depth prior
    size: tuple[int, int]  # working (width, height)
    px: float  # pixel quantities of the config are given at REFERENCE_WIDTH: this scales them
    params: StepParams
    rparams: RefineParams
    mcfg: MaskConfig  # the online masks
    mcfg_rounds: MaskConfig  # the offline mask rounds
    cache: FrameCache
    dis: cv2.DISOpticalFlow
    log: RunLog
    progress: Callable | None = None
    #: the person segmenter of M_seg (masks.person_segments; None: off or its model unavailable)
    person: Callable | None = None
    #: folder the stages' inputs are recorded into (None: not recorded); see rosejax.pipeline.replay
    record: Path | None = None
    t_start: float = field(default_factory=time.perf_counter)
    #: non-keyframe images of the refinement views, decoded once for all the refinements (the
    #: frame cache is bounded)
    _views: dict = field(default_factory=dict)
    #: the F fits of the masks' flows, remembered for the mask rounds (a pure cache)
    fits: FundamentalMemo = field(default_factory=FundamentalMemo)

    def view_rgb(self, t: int) -> np.ndarray | None:
        if t not in self._views:
            self._views[t] = self.cache.rgb(t)
        return self._views[t]

    def held_rgb(self, t: int) -> np.ndarray | None:
        """Frame t at the working size: the refinement views' decoded image when they hold it
        (the mask rounds read every frame again), else from the frame cache."""
        rgb = self._views.get(t)
        return self.cache.rgb(t) if rgb is None else rgb

    @property
    def n(self) -> int:
        return len(self.seq)

    @property
    def mode_cfg(self) -> str:
        return self.cfg["prior"]["depth"]

    @property
    def uses_ba(self) -> bool:
        """The keyframe bundle adjustment runs (with a depth prior the flow-only adjustment throws
        the depth away: by default it runs in monocular mode only)."""
        b = self.cfg["ba"]
        return bool(b["enabled"]) and (self.mode == "monocular" or bool(b["with_depth_prior"]))


def calibration_arg(value: str):
    """data.calibration -> open_sequence's argument ('none': ignore any calibration file)."""
    return None if value == "none" else value


def open_configured(path, cfg: dict) -> Sequence:
    """The sequence at ``path`` opened as the ``data`` settings say."""
    from rosejax.io import open_sequence

    d = cfg["data"]
    return open_sequence(path, fps=d["fps"], size=tuple(d["size"]) if d["size"] else None, max_diff=d["max_diff"],
                         calibration=calibration_arg(d["calibration"]))


def build_context(seq: Sequence, cfg: dict, log=print, progress=None, record=None) -> Context:
    """The run's context: validated settings, the step and mask parameters, the frame reader.
    Bad input (too few frames, a depth mode the sequence can't give) -> InputError."""
    validate_config(cfg)
    n = len(seq)
    if n < 2:
        raise InputError(f"{seq.path}: {n} frame(s); SLAM needs at least 2")
    mode_cfg = cfg["prior"]["depth"]
    if mode_cfg == "sensor" and not seq.has_depth:
        raise InputError(f"{seq.path}: prior.depth=sensor but the sequence has no depth images")
    if mode_cfg == "files" and not (Path(seq.path) / DEPTH_PRIOR_DIR).is_dir():
        raise InputError(f"{Path(seq.path) / DEPTH_PRIOR_DIR}: prior.depth=files but the folder does not exist")
    params, rparams = step_params(cfg, semantic=bool(cfg["features"]["enabled"]))
    runlog = log if isinstance(log, RunLog) else RunLog(log)
    masks = cfg["masks"]
    person = None
    if masks["enabled"] and masks["person_segments"]:
        from rosejax.features.person import make_person_segmenter

        person = make_person_segmenter(log=runlog)
    return Context(seq=seq, cfg=cfg, mode=MODES[mode_cfg], size=tuple(seq.size), px=seq.size[0] / REFERENCE_WIDTH,
                   params=params, rparams=rparams, mcfg=mask_config(cfg), mcfg_rounds=mask_config(cfg, "rounds"),
                   cache=FrameCache(seq, runlog), dis=flowmod.make_dis(cfg["flow"]["preset"]), log=runlog,
                   progress=progress, person=person, record=None if record is None else Path(record))


def prior_depth(ctx: Context, i: int) -> np.ndarray | None:
    """Depth prior (H, W) metres-or-units for frame i, or None (sensor: the dataset's depth;
    files: SEQ_DIR/depth_prior/<stem>.npy or .png)."""
    seq, size = ctx.seq, ctx.size
    if ctx.mode_cfg == "sensor":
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
    return np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)
