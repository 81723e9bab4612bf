"""A run folder (the outputs of ``python -m rosejax.run``) read into one immutable record.

Required: trajectory.txt, intrinsics.json, frames.txt, metrics.json. Everything else is
optional and its absence only removes a section of the report: keyframes.txt, masks/,
semantics/, config.yaml, log.txt, groundtruth.txt and preview/ (written by
:func:`rosejax.report.extras.save_previews` at the end of a run: input frames and keyframe
renders, which the run folder does not hold otherwise).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rosejax.errors import InputError
from rosejax.io import Trajectory, read_calibration, read_tum_trajectory
from rosejax.io.calibration import Calibration
from rosejax.io.frames import HINT, KEYFRAMES_FILE, FrameRow, read_frame_rows, read_run_frames

REQUIRED = ("trajectory.txt", "intrinsics.json", "frames.txt", "metrics.json")
#: ground truth at the frames' timestamps, written by the run when the sequence has one
GT_FILE = "groundtruth.txt"
PREVIEW_DIR = "preview"
#: what the run knew about its input that the outputs do not say (sequence path, format)
SOURCE_FILE = "source.json"


@dataclass(frozen=True)
class RunDir:
    path: Path
    trajectory: Trajectory  # (N,) every input frame, camera-to-world
    calibration: Calibration  # at the input resolution
    frames: list[FrameRow]
    keyframes: list[FrameRow]
    metrics: dict
    config_text: str = ""
    log_lines: list[str] = field(default_factory=list)
    groundtruth: Trajectory | None = None
    source: dict = field(default_factory=dict)
    #: the run's name where the folder's is not (a run writes its report in a temporary folder)
    title: str = ""

    @property
    def name(self) -> str:
        return self.title or self.path.resolve().name

    def file(self, *parts: str) -> Path:
        return self.path.joinpath(*parts)

    def mask_path(self, stem: str) -> Path | None:
        p = self.file("masks", f"{stem}.png")
        return p if p.is_file() else None

    def semantic_paths(self) -> list[Path]:
        return sorted(self.file("semantics").glob("*.png")) if self.file("semantics").is_dir() else []

    def preview_path(self, kind: str, stem: str) -> Path | None:
        """preview/<kind>/<stem>.jpg (kind: input, render, depth), or None."""
        p = self.file(PREVIEW_DIR, kind, f"{stem}.jpg")
        return p if p.is_file() else None

    def anchor(self, n: int) -> np.ndarray | None:
        """(n,) int32 preview/anchor.npy (keyframe that spawned each Gaussian of gaussians.ply),
        or None when the run has none, or one of another length (a map that was rewritten)."""
        p = self.file(PREVIEW_DIR, "anchor.npy")
        a = np.load(p) if p.is_file() else None
        return a if a is not None and len(a) == n else None

    @property
    def warnings(self) -> list[str]:
        return [ln for ln in self.log_lines if "warning" in ln.lower()]


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise InputError(f"{path}: not valid JSON ({err.msg}, line {err.lineno}); rerun python -m rosejax.run") from None


def check_run_dir(path: Path, required=REQUIRED) -> Path:
    """``path`` if it is a run folder holding ``required``, else an InputError naming what is missing."""
    path = Path(path)
    if not path.is_dir():
        raise InputError(f"{path}: no such folder ({HINT})")
    for name in required:
        if not (path / name).is_file():
            raise InputError(f"{path / name}: missing ({HINT}; rerun it to write this file)")
    return path


def read_run_dir(path: str | Path, title: str = "") -> RunDir:
    """Read a run folder; missing or malformed required files raise a one-line InputError."""
    path = check_run_dir(Path(path))
    traj = read_tum_trajectory(path / "trajectory.txt")
    frames = read_run_frames(path, len(traj))
    kf_path = path / KEYFRAMES_FILE
    keyframes = read_frame_rows(kf_path) if kf_path.is_file() else []
    opt_text = lambda name: (path / name).read_text() if (path / name).is_file() else ""  # noqa: E731
    gt = read_tum_trajectory(path / GT_FILE) if (path / GT_FILE).is_file() else None
    source = _read_json(path / SOURCE_FILE) if (path / SOURCE_FILE).is_file() else {}
    return RunDir(path=path, trajectory=traj, calibration=read_calibration(path / "intrinsics.json"),
                  frames=frames, keyframes=keyframes, metrics=_read_json(path / "metrics.json"),
                  config_text=opt_text("config.yaml"), log_lines=opt_text("log.txt").splitlines(),
                  groundtruth=gt, source=source, title=title)


def frame_stems(run: RunDir) -> np.ndarray:
    """(N,) the stems of every frame, in trajectory order."""
    return np.array([r.stem for r in run.frames])
