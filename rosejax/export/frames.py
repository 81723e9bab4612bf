"""What every export needs from a run folder: the exported frames, their poses, the camera, the
map's points, and the input images read back from the run's source sequence."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rosejax.errors import InputError
from rosejax.report.rundir import RunDir, read_run_dir

#: pixel centres: rosejax puts pixel (0, 0)'s centre at (0, 0); COLMAP and nerfstudio at (0.5, 0.5)
PIXEL_CENTRE_SHIFT = 0.5
FRAME_SETS = ("tracked", "keyframes", "all")


@dataclass(frozen=True)
class ExportFrames:
    run: RunDir
    rows: list  # FrameRow of the exported frames
    c2w: np.ndarray  # (F, 4, 4) camera-to-world, OpenCV camera axes
    points: np.ndarray  # (G, 3) Gaussian centres
    colors: np.ndarray  # (G, 3) uint8
    anchor: np.ndarray | None  # (G,) keyframe frame index that spawned each Gaussian, or None


def select_rows(run: RunDir, which: str) -> list:
    if which not in FRAME_SETS:
        raise InputError(f"--frames {which!r}: expected one of {', '.join(FRAME_SETS)}")
    if which == "keyframes":
        rows = [run.frames[k.index] for k in run.keyframes if 0 <= k.index < len(run.frames)]
    else:
        rows = [r for r in run.frames if which == "all" or r.tracked]
    if not rows:
        raise InputError(f"{run.path}: no {which} frames to export")
    return rows


def read_map(run: RunDir) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """gaussians.ply -> (G, 3) centres, (G, 3) uint8 colours, (G,) anchors or None."""
    from rosejax.io.ply import read_gaussians_ply

    p = run.file("gaussians.ply")
    if not p.is_file():
        raise InputError(f"{p}: missing (expected the output folder of python -m rosejax.run)")
    g = read_gaussians_ply(p)
    pts = np.asarray(g.means, np.float64)
    rgb = (np.clip(np.asarray(g.colors, np.float64), 0, 1) * 255 + 0.5).astype(np.uint8)
    return pts, rgb, run.anchor(len(pts))


def export_frames(run_dir: str | Path, which: str = "tracked") -> ExportFrames:
    run = read_run_dir(run_dir)
    rows = select_rows(run, which)
    pts, rgb, anchor = read_map(run)
    return ExportFrames(run, rows, run.trajectory.c2w[[r.index for r in rows]], pts, rgb, anchor)


def open_source(run: RunDir, seq_path: str | Path | None):
    """The run's input sequence at its native size (undistorted as the run saw it), or None
    when neither ``seq_path`` nor source.json names one that still exists."""
    from rosejax.config import load_config
    from rosejax.io import open_sequence
    from rosejax.pipeline.context import calibration_arg

    path = Path(seq_path) if seq_path else (Path(run.source["path"]) if run.source.get("path") else None)
    if path is None or not path.exists():
        if seq_path:
            raise InputError(f"{path}: no such file or folder (expected the run's input sequence)")
        return None
    cfg = run.file("config.yaml")
    d = load_config(str(cfg) if cfg.is_file() else None, [])["data"]
    seq = open_sequence(path, fps=d["fps"], size=None, max_diff=d["max_diff"], calibration=calibration_arg(d["calibration"]))
    stems = [r.stem for r in run.frames]
    if seq.stems != stems:
        raise InputError(f"{path}: its {len(seq)} frames are not the run's {len(stems)} (stems differ); pass the "
                         "sequence the run was made from with --seq")
    if tuple(seq.native_size) != run.calibration.size:
        raise InputError(f"{path}: frames are {seq.native_size[0]}x{seq.native_size[1]} but intrinsics.json is for "
                         f"{run.calibration.width}x{run.calibration.height}")
    return seq


def write_images(seq, rows, folder: Path, name) -> int:
    """folder/name(row) for every row: the undistorted input frame at the native size."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    for r in rows:
        cv2.imwrite(str(folder / name(r)), cv2.cvtColor(seq.load_rgb(r.index), cv2.COLOR_RGB2BGR))
    return len(rows)


def static_mask(run: RunDir, stem: str) -> np.ndarray | None:
    """(H, W) uint8, 255 where the pixel is static (train on it), 0 where the run masked motion:
    the convention of nerfstudio's mask_path and COLMAP's feature masks (0 = ignore)."""
    import cv2

    p = run.mask_path(stem)
    if p is None:
        return None
    m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
    return np.where(m > 127, 0, 255).astype(np.uint8)


def write_masks(run: RunDir, rows, folder: Path, name) -> int:
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    n = 0
    for r in rows:
        m = static_mask(run, r.stem)
        if m is not None:
            cv2.imwrite(str(folder / name(r)), m)
            n += 1
    return n
