"""What a run knows in memory that its outputs do not hold, saved for the report, the viewer
and the exports: the input frames (the sequence may be a temporary folder, as the demo's is),
renders of the final map at the keyframes, the ground truth and where the input came from.

Layout inside the run folder::

    source.json                 sequence path, format, native size, frame count
    groundtruth.txt             TUM, camera-to-world, GT at the frames' timestamps (when present)
    preview/input/<stem>.jpg    input frames at the working size: every keyframe plus up to
                                PREVIEW_FRAMES frames evenly spaced
    preview/render/<stem>.jpg   the final map's colour at each keyframe (working size)
    preview/depth/<stem>.jpg    ... its depth, colour-mapped (near = bright)
    preview/anchor.npy          (G,) int32: the keyframe frame index that spawned each Gaussian
                                of gaussians.ply, same row order (-1: none)
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import cv2
import numpy as np

from rosejax.report.rundir import GT_FILE, PREVIEW_DIR, SOURCE_FILE

#: input frames kept for the mask animation (besides the keyframes)
PREVIEW_FRAMES = 48
JPEG_QUALITY = 90


def preview_indices(n: int, keyframes: list[int], count: int = PREVIEW_FRAMES) -> list[int]:
    """Frame indices to keep: every keyframe and ``count`` frames evenly spaced over ``n``."""
    spaced = np.unique(np.linspace(0, n - 1, min(count, n)).round().astype(int))
    return sorted(set(spaced.tolist()) | set(int(k) for k in keyframes))


def write_jpg(path: Path, rgb: np.ndarray) -> None:
    """(H, W, 3) uint8 RGB -> JPEG."""
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])


def depth_picture(depth: np.ndarray) -> np.ndarray:
    """(H, W) metres (0: none) -> (H, W, 3) uint8, inverse depth over its 2-98 % range (black: none)."""
    valid = depth > 0
    inv = np.where(valid, 1.0 / np.maximum(depth, 1e-9), 0.0)
    lo, hi = np.percentile(inv[valid], [2, 98]) if valid.any() else (0.0, 1.0)
    x = np.clip((inv - lo) / max(hi - lo, 1e-12), 0, 1)
    pic = cv2.applyColorMap((x * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)[..., ::-1]
    return np.where(valid[..., None], pic, 0).astype(np.uint8)


def source_record(seq) -> dict:
    return {"path": str(Path(seq.path).resolve()), "name": seq.name, "format": seq.format,
            "frames": len(seq), "native_size": list(seq.native_size), "working_size": list(seq.size)}


def save_inputs(out: Path, seq, indices: list[int]) -> int:
    """preview/input/<stem>.jpg for ``indices``; frames that cannot be read are skipped."""
    from rosejax.errors import InputError

    out.mkdir(parents=True, exist_ok=True)
    saved = 0
    for i in indices:
        try:
            rgb = seq.load_rgb(i)
        except (InputError, OSError, cv2.error):
            continue
        write_jpg(out / f"{seq.stems[i]}.jpg", rgb)
        saved += 1
    return saved


def save_renders(run_dir: Path, size: tuple[int, int]) -> int:
    """preview/render and preview/depth at the keyframes, rendered from the written outputs."""
    from rosejax.raster.__main__ import render_run

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "r"
        n = render_run(run_dir, out, frames="keyframes", size=size, log=lambda *_: None)
        for kind in ("render", "depth"):
            (run_dir / PREVIEW_DIR / kind).mkdir(parents=True, exist_ok=True)
        for p in sorted(out.glob("*.png")):
            rgb = cv2.imread(str(p))[..., ::-1]
            write_jpg(run_dir / PREVIEW_DIR / "render" / f"{p.stem}.jpg", rgb)
            depth = cv2.imread(str(out / "depth" / p.name), cv2.IMREAD_UNCHANGED).astype(np.float64) / 5000.0
            write_jpg(run_dir / PREVIEW_DIR / "depth" / f"{p.stem}.jpg", depth_picture(depth))
    return n


def save_previews(run_dir: str | Path, result) -> None:
    """Write source.json, groundtruth.txt, preview/ into ``run_dir`` (a :class:`RunResult`'s outputs)."""
    from rosejax.io import write_tum_trajectory

    run_dir = Path(run_dir)
    seq = result.sequence
    (run_dir / SOURCE_FILE).write_text(json.dumps(source_record(seq), indent=2) + "\n")
    if seq.has_gt:
        write_tum_trajectory(run_dir / GT_FILE, seq.gt_trajectory())
    save_inputs(run_dir / PREVIEW_DIR / "input", seq, preview_indices(len(seq), result.keyframes))
    active = np.flatnonzero(np.asarray(result.pool.active))  # the rows write_outputs put in gaussians.ply
    np.save(run_dir / PREVIEW_DIR / "anchor.npy", np.asarray(result.pool.anchor)[active].astype(np.int32))
    save_renders(run_dir, tuple(seq.size))
