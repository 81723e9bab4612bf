"""A small run folder written by hand, in the layout python -m rosejax.run leaves (plus the
report's preview/), over a real image-folder sequence: what the report, export and viewer
tests read. Nothing here runs the SLAM."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from rosejax.config import load_config, save_config
from rosejax.io import Trajectory, pose_from_tq, write_tum_trajectory
from rosejax.io.calibration import Calibration, write_calibration_json
from rosejax.io.ply import write_gaussians_ply
from rosejax.io.trajectory import invert_rigid
from rosejax.report.extras import depth_picture, write_jpg
from tests.helpers import random_gaussians

SIZE = (64, 48)
N = 10
KEYFRAMES = (0, 3, 6, 9)
UNTRACKED = 5
CALIB = Calibration(50.0, 52.0, 31.5, 23.5, *SIZE)
#: the GT is the estimate under this similarity plus noise: ATE is the noise
GT_SCALE, GT_NOISE_M = 2.0, 0.003


def stem(i: int) -> str:
    return f"frame{i:03d}"


def frame_rgb(i: int) -> np.ndarray:
    """(H, W, 3) uint8 textured frame that shifts with i."""
    w, h = SIZE
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    r = (127 + 120 * np.sin((u + 2 * i) / 5.0)).astype(np.uint8)
    g = (127 + 120 * np.cos(v / 4.0)).astype(np.uint8)
    return np.dstack([r, g, np.full_like(r, 90)])


def mask(i: int) -> np.ndarray:
    """(H, W) bool: a square that moves right."""
    m = np.zeros(SIZE[::-1], bool)
    m[10:26, 4 + 3 * i:20 + 3 * i] = True
    return m


def poses(n: int = N) -> np.ndarray:
    """(n, 4, 4) c2w: a sideways walk with a slow turn about y."""
    ang = np.linspace(0, 0.2, n)
    q = np.stack([np.cos(ang / 2), np.zeros(n), np.sin(ang / 2), np.zeros(n)], 1)
    t = np.stack([np.linspace(0, 0.5, n), 0.05 * np.sin(np.arange(n)), 0.1 * np.linspace(0, 1, n)], 1)
    return pose_from_tq(t, q)


def make_sequence(folder: Path) -> Path:
    folder.mkdir(parents=True)
    for i in range(N):
        cv2.imwrite(str(folder / f"{stem(i)}.png"), cv2.cvtColor(frame_rgb(i), cv2.COLOR_RGB2BGR))
    (folder / "calibration.txt").write_text(
        f"width {SIZE[0]}\nheight {SIZE[1]}\nfx {CALIB.fx}\nfy {CALIB.fy}\ncx {CALIB.cx}\ncy {CALIB.cy}\n")
    return folder


def make_run_dir(root: Path, previews: bool = True, gt: bool = True) -> Path:
    """root/seq (the input) and root/run (the outputs) -> the run folder."""
    seq_dir = make_sequence(root / "seq")
    run = root / "run"
    (run / "masks").mkdir(parents=True)
    ts = np.arange(N) / 30.0
    c2w = poses()
    write_tum_trajectory(run / "trajectory.txt", Trajectory(ts, c2w))
    write_calibration_json(run / "intrinsics.json", CALIB)
    (run / "frames.txt").write_text("# frame_index timestamp stem tracked\n" + "".join(
        f"{i} {ts[i]:.6f} {stem(i)} {int(i != UNTRACKED)}\n" for i in range(N)))
    (run / "keyframes.txt").write_text("# frame_index timestamp stem\n" + "".join(
        f"{k} {ts[k]:.6f} {stem(k)}\n" for k in KEYFRAMES))
    for i in range(N):
        cv2.imwrite(str(run / "masks" / f"{stem(i)}.png"), mask(i).astype(np.uint8) * 255)
    g = random_gaussians(240, seed=3, depth=(2.0, 4.0), spread=1.0)
    write_gaussians_ply(run / "gaussians.ply", g)
    save_config(load_config(None, []), run / "config.yaml")
    (run / "log.txt").write_text("10:00:00 sequence seq: 10 frames, calibration given\n"
                                 "10:00:01 warning: frame 5: PnP against keyframe 3 failed (4 inliers)\n"
                                 "mask 1 0.0800 0.0500 0.0100 -1 2 0 12.0\n")
    metrics = {"mode": "monocular", "focal_source": "calibration", "frames": N, "frames_tracked": N - 1,
               "keyframes": len(KEYFRAMES), "gaussians": 240, "tracking_failures": 1, "fx": CALIB.fx, "fy": CALIB.fy,
               "seconds_total": 12.5, "seconds_per_frame": 1.25,
               "timings": {"init": 1.0, "tracking": 4.0, "mapping": 5.0, "refine": 2.0, "total": 12.5}}
    if gt:
        rng = np.random.default_rng(0)
        gt_c2w = c2w.copy()
        gt_c2w[:, :3, 3] = GT_SCALE * c2w[:, :3, 3] + [1.0, 2.0, 0.5] + rng.normal(0, GT_NOISE_M, (N, 3))
        write_tum_trajectory(run / "groundtruth.txt", Trajectory(ts, gt_c2w))
        metrics["ate_sim3_cm"], metrics["ate_pairs"] = 0.3, N
    (run / "metrics.json").write_text(json.dumps(metrics, indent=2))
    (run / "source.json").write_text(json.dumps({"path": str(seq_dir.resolve()), "name": "seq", "format": "images",
                                                 "frames": N, "native_size": list(SIZE), "working_size": list(SIZE)}))
    if previews:
        write_previews(run)
    return run


def write_previews(run: Path) -> None:
    for kind in ("input", "render", "depth"):
        (run / "preview" / kind).mkdir(parents=True)
    (run / "semantics").mkdir()
    for i in range(N):
        write_jpg(run / "preview" / "input" / f"{stem(i)}.jpg", frame_rgb(i))
    for k in KEYFRAMES:
        write_jpg(run / "preview" / "render" / f"{stem(k)}.jpg", (0.8 * frame_rgb(k)).astype(np.uint8))
        write_jpg(run / "preview" / "depth" / f"{stem(k)}.jpg", depth_picture(np.full(SIZE[::-1], 2.0 + k)))
        cv2.imwrite(str(run / "semantics" / f"{stem(k)}.png"), frame_rgb(k)[..., ::-1])
    anchor = np.array([KEYFRAMES[i % len(KEYFRAMES)] for i in range(240)], np.int32)
    anchor[:5] = -1
    np.save(run / "preview" / "anchor.npy", anchor)


def visible_anchor(run: Path) -> None:
    """Rewrite preview/anchor.npy so that each Gaussian's keyframe is one that sees it."""
    from rosejax.io.ply import read_gaussians_ply

    pts = np.asarray(read_gaussians_ply(run / "gaussians.ply").means, np.float64)
    c2w = poses()
    anchor = np.full(len(pts), -1, np.int32)
    for k in KEYFRAMES[::-1]:
        w2c = invert_rigid(c2w[k])
        pc = pts @ w2c[:3, :3].T + w2c[:3, 3]
        uv = pc[:, :2] / pc[:, 2:] * [CALIB.fx, CALIB.fy] + [CALIB.cx, CALIB.cy]
        inside = (pc[:, 2] > 0) & (uv[:, 0] > 0) & (uv[:, 0] < SIZE[0] - 1) & (uv[:, 1] > 0) & (uv[:, 1] < SIZE[1] - 1)
        anchor[inside] = k
    np.save(run / "preview" / "anchor.npy", anchor)
