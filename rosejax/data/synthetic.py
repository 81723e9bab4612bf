"""Synthetic dynamic scenes with exact ground truth, in TUM RGB-D layout.

A textured room (brick, plaster, wallpaper walls, tiled floor, panelled ceiling; a table with a
book, a mug and a vase, a bookshelf, a sideboard with a box and a globe, a sofa, a plant pot, a
bin, crates), seen by a hand-held-like camera, is ray cast EXACTLY against its analytic surfaces
(boxes, cylinders, spheres, elliptic capsules; numpy, no Gaussian rasterizer involved). Movers
per preset:

============  =======================================================================================
preset        movers (default frames, size)
============  =======================================================================================
static        none (60, 320x240): for a given seed, frames and size, the clean background of walker
static_moved  none (90): for a given seed, frames and size, moved's camera path without the chair
              (moved's static twin: ``static`` sweeps a wider pan, so its ATE is no baseline for moved's)
walker        a person-sized walker (0.45 x 0.3 x 1.8 m, ~0.8 m/s) crossing behind the table (60)
demo          the walker scene, 48 frames at 320x240 (the embedded demo and test data)
moved         a chair, still, then picked up and carried ~0.78 m over ~1 s, then still (90): the
              long-term case; its mask is 255 in EVERY frame where it is visible
crowd         two walkers in opposite directions and a rolling ball (60)
============  =======================================================================================

Command line::

    python -m rosejax.data.synthetic OUT_DIR --preset NAME [--frames N] [--size WxH]
                                     [--seed S] [--overwrite] [--preview PNG] [--workers N]

writes (atomically: built in a temporary folder beside OUT_DIR, then renamed into place)::

    rgb/<stem>.png      8-bit RGB                     depth/<stem>.png  16-bit, metres * 5000, 0 = invalid
    masks/<stem>.png    255 where a dynamic object is the nearest surface at the pixel centre
    rgb.txt depth.txt associations.txt                TUM lists (`timestamp rgb/<stem>.png`)
    groundtruth.txt     camera-to-world, `timestamp tx ty tz qx qy qz qw`, one per frame, 30 Hz
    calibration.txt     width height fx fy cx cy k1..k3 depth_png_scale (the form of
                        shared/data/tum_fr3_teddy/calibration.txt)
    static_cloud.ply    static surface samples (world, ~1.5 cm spacing, shaded colours) seen in
                        at least one frame
    meta.json           preset, seed, sizes, intrinsics, room and furniture, every dynamic
                        object with its world pose per frame and visibility, the move of `moved`

Conventions: world metres, z up, floor z = 0; OpenCV camera (x right, y down, z forward); pixel
(row v, col u) has its centre at (u, v), u = fx x / z + cx; fx = fy = 0.9 W, cx = (W-1)/2,
cy = (H-1)/2; depth = camera-space z of the hit through the pixel centre (not the ray length).
Colour is the shaded hit of the pixel-centre ray, or the mean of 2x2 sub-pixel rays at pixels
that see more than one surface patch (edges); textures are band-limited, shading is
view-independent Lambert (ambient + a directional light + a soft point lamp), no noise.
Everything is deterministic for a given (preset, frames, size, seed), whatever the number of
workers. Bad arguments raise :class:`rosejax.errors.InputError` (the CLI: one line, exit 2).

Library: :func:`generate` -> :class:`SyntheticSequence` (in-memory arrays), :func:`write`,
:func:`generate_to_dir` (streams frames to disk; what the CLI runs), :func:`contact_sheet`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from rosejax.data import _scene
from rosejax.data._scene import CHAIR_PAN, FPS, Scene
from rosejax.errors import InputError, cli_main

#: depth PNG value per metre (TUM)
DEPTH_PNG_SCALE: float = 5000.0
#: largest frame count and image side accepted
MAX_FRAMES: int = 10000
MIN_SIDE, MAX_SIDE = 16, 4096
#: in-memory generate() refuses sequences larger than this (use generate_to_dir)
MAX_IN_MEMORY_BYTES: int = 8 << 30
GENERATOR = "rosejax.data.synthetic"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class Preset:
    movers: tuple[str, ...]
    frames: int
    size: tuple[int, int]  # (width, height)
    description: str
    pan: float | None = None  # camera_path's pan; None: the movers' default (CHAIR_PAN with the chair)


PRESETS: dict[str, Preset] = {
    "demo": Preset(("walker",), 48, (320, 240),
                   "the walker scene, short: the embedded demo and test data"),
    "static": Preset((), 60, (320, 240), "no movers (the clean background of walker)"),
    "walker": Preset(("walker",), 60, (320, 240),
                     "a person-sized walker (0.45 x 0.3 x 1.8 m) crossing the room at ~0.8 m/s "
                     "behind the table"),
    "moved": Preset(("chair",), 90, (320, 240),
                    "a chair still, then picked up and carried ~0.78 m over ~1 s, then still"),
    "static_moved": Preset((), 90, (320, 240),
                           "no movers, on moved's camera path (its static twin: the room without the chair)",
                           pan=CHAIR_PAN),
    "crowd": Preset(("walker_a", "walker_b", "ball"), 60, (320, 240),
                    "two walkers in opposite directions and a rolling ball"),
}


@dataclass(frozen=True, eq=False)
class SyntheticSequence:
    """An in-memory synthetic sequence. T frames of H x W pixels; M static cloud points.

    rgb (T, H, W, 3) uint8; depth (T, H, W) float32 metres (camera z, exact, never 0 inside the
    closed room); masks (T, H, W) bool (True where a dynamic object is the nearest surface at
    the pixel centre); instance (T, H, W) uint8 (0 static, k + 1 = meta["dynamic_objects"][k]);
    c2w (T, 4, 4) float64 camera-to-world (OpenCV axes); K (3, 3) float64; timestamps (T,)
    float64 seconds (30 Hz); static_points (M, 3) float32 world; static_colors (M, 3) uint8;
    meta: the dict written as meta.json.
    """

    rgb: np.ndarray
    depth: np.ndarray
    masks: np.ndarray
    instance: np.ndarray
    c2w: np.ndarray
    K: np.ndarray
    timestamps: np.ndarray
    static_points: np.ndarray
    static_colors: np.ndarray
    meta: dict

    @property
    def frames(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def height(self) -> int:
        return int(self.rgb.shape[1])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[2])

    @property
    def stems(self) -> list[str]:
        """File stems of the frames (the timestamps as TUM writes them)."""
        return [_stem(t) for t in self.timestamps]

    @property
    def w2c(self) -> np.ndarray:
        """(T, 4, 4) world-to-camera."""
        return np.linalg.inv(self.c2w)

    def camera(self):
        """The intrinsics as a :class:`rosejax.core.types.Camera`."""
        from rosejax.core.types import Camera

        K = self.K
        return Camera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], self.width, self.height)


# --- arguments ------------------------------------------------------------------------------

def parse_size(text: str) -> tuple[int, int]:
    """'WxH' -> (W, H); InputError unless both sides are in [16, 4096]."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(text))
    if not m:
        raise InputError(f"--size {text!r}: expected WIDTHxHEIGHT, e.g. 320x240")
    w, h = int(m.group(1)), int(m.group(2))
    _check_size((w, h), f"--size {text}")
    return w, h


def _check_size(size, what="size") -> tuple[int, int]:
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected (width, height), got {size!r}") from None
    if not (MIN_SIDE <= w <= MAX_SIDE and MIN_SIDE <= h <= MAX_SIDE):
        raise InputError(f"{what}: width and height must be in [{MIN_SIDE}, {MAX_SIDE}] pixels, "
                         f"got {w}x{h}")
    if not 0.5 <= w / h <= 4.0:  # fx = fy = 0.9 W: the vertical field of view would be absurd
        raise InputError(f"{what}: width / height must be in [0.5, 4], got {w}x{h}")
    return w, h


def _resolve(preset: str, frames, size, seed) -> tuple[Preset, int, tuple[int, int], int]:
    if preset not in PRESETS:
        raise InputError(f"unknown preset {preset!r} (choose from {', '.join(PRESETS)})")
    p = PRESETS[preset]
    frames = p.frames if frames is None else frames
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)):
        raise InputError(f"frames: expected an integer, got {frames!r}")
    if not 2 <= int(frames) <= MAX_FRAMES:
        raise InputError(f"frames: must be in [2, {MAX_FRAMES}], got {frames}")
    size = p.size if size is None else (parse_size(size) if isinstance(size, str) else _check_size(size))
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= int(seed) < 2 ** 63:
        raise InputError(f"seed: expected an integer in [0, 2^63), got {seed!r}")
    return p, int(frames), (int(size[0]), int(size[1])), int(seed)


def _stem(t: float) -> str:
    return f"{t:.6f}"


# --- rendering ------------------------------------------------------------------------------

def build_scene(preset: str, frames: int | None = None, size=None, seed: int = 0) -> Scene:
    """The scene (geometry, textures, camera path, mover poses) of a preset, without rendering.
    ``Scene.render(i)``, ``Scene.cast_rays(i, origins, dirs)`` and friends work on it."""
    p, frames, (w, h), seed = _resolve(preset, frames, size, seed)
    scene = Scene(list(p.movers), frames, w, h, seed, pan=p.pan)
    scene.preset = preset
    return scene


@dataclass
class _FrameFacts:
    """What one rendered frame contributes to meta.json and the static cloud."""

    i: int
    counts: np.ndarray  # (n_dynamic,) masked pixels per dynamic object
    cells: np.ndarray  # static cloud cells seen (unique)
    depth_range: tuple[float, float]
    arrays: tuple | None  # (rgb, depth, instance) when asked for


def _frame_job(scene: Scene, i: int, tmp: str | None, want_arrays: bool, fine: bool) -> _FrameFacts:
    rgb, depth, inst, cells = scene.render(i)
    seen = cells[cells >= 0]
    if fine:
        seen = np.concatenate([seen, scene.fine_cells(i)])
    if tmp is not None:
        _write_pngs(Path(tmp), _stem(scene.timestamps[i]), rgb, depth, inst > 0)
    counts = np.bincount(inst.ravel(), minlength=len(scene.dynamic_objects) + 1)[1:]
    return _FrameFacts(i, counts, np.unique(seen), (float(depth.min()), float(depth.max())),
                       (rgb, depth, inst) if want_arrays else None)


_FORK_SCENE: Scene | None = None  # the scene that forked worker processes inherit


def _fork_job(args) -> _FrameFacts:
    return _frame_job(_FORK_SCENE, *args)


def _run_frames(scene: Scene, tmp, want_arrays, workers: int | None,
                processes: bool = False) -> Iterator[_FrameFacts]:
    """Render (and with tmp, write) every frame; facts in frame order. workers > 1 renders in
    threads, or with processes=True in forked processes (only safe in a fresh process, e.g.
    the command line, where no JAX backend runs yet)."""
    global _FORK_SCENE
    step = max(1, math.ceil(scene.T / FINE_FRAMES))
    fine = set(range(0, scene.T, step)) | {scene.T - 1} if scene.fine_factor() > 1 else set()
    jobs = [(i, None if tmp is None else str(tmp), want_arrays(i), i in fine) for i in range(scene.T)]
    workers = max(1, min(workers or 1, scene.T))
    if workers > 1 and processes:
        import multiprocessing

        try:
            ctx = multiprocessing.get_context("fork")
        except ValueError:  # no fork on this platform: threads
            processes = False
        else:
            _FORK_SCENE = scene
            try:
                with ctx.Pool(workers) as pool:
                    yield from pool.imap(_fork_job, jobs)
            finally:
                _FORK_SCENE = None
            return
    if workers <= 1:
        for job in jobs:
            yield _frame_job(scene, *job)
        return
    with ThreadPoolExecutor(workers) as pool:
        pending = []
        nxt = 0
        for _ in jobs:
            while len(pending) < 2 * workers and nxt < len(jobs):
                pending.append(pool.submit(_frame_job, scene, *jobs[nxt]))
                nxt += 1
            yield pending.pop(0).result()


#: at low resolutions the fine static-cloud pass runs on about this many frames
FINE_FRAMES = 12


class _Tracker:
    """Accumulates the per-frame facts that meta.json and the static cloud need."""

    def __init__(self, scene: Scene):
        self.scene = scene
        self.seen = scene.cloud.new_seen()
        self.counts = np.zeros((len(scene.dynamic_objects), scene.T), np.int64)
        self.depth_range = [np.inf, 0.0]

    def add(self, f: _FrameFacts) -> None:
        self.seen[f.cells] = True
        self.counts[:, f.i] = f.counts
        self.depth_range = [min(self.depth_range[0], f.depth_range[0]),
                            max(self.depth_range[1], f.depth_range[1])]

    def cloud(self):
        pts, _, cols = self.scene.cloud.samples(np.flatnonzero(self.seen))
        return pts.astype(np.float32), cols


def generate(preset: str, frames: int | None = None, size=None, seed: int = 0,
             workers: int = 1) -> SyntheticSequence:
    """Render a preset in memory. size: (width, height) or 'WxH'; None: the preset's default
    frames / size; workers > 1 renders in that many threads. Same arguments -> identical
    arrays. Bad arguments -> InputError."""
    p, T, (w, h), seed = _resolve(preset, frames, size, seed)
    need = T * w * h * (3 + 4 + 1 + 1)
    if need > MAX_IN_MEMORY_BYTES:
        raise InputError(f"{T} frames of {w}x{h} need {need / 2 ** 30:.1f} GiB in memory; "
                         "use generate_to_dir (or the command line), which streams to disk")
    scene = build_scene(preset, T, (w, h), seed)
    rgb = np.empty((T, h, w, 3), np.uint8)
    depth = np.empty((T, h, w), np.float32)
    inst = np.empty((T, h, w), np.uint8)
    tracker = _Tracker(scene)
    for f in _run_frames(scene, None, lambda i: True, workers):
        rgb[f.i], depth[f.i], inst[f.i] = f.arrays
        tracker.add(f)
    pts, cols = tracker.cloud()
    meta = _meta(scene, tracker, len(pts))
    return SyntheticSequence(rgb, depth, inst > 0, inst, scene.c2w.copy(), scene.K.copy(),
                             scene.timestamps.copy(), pts, cols, meta)


# --- metadata -------------------------------------------------------------------------------

def _r(x, nd=6):
    return np.round(np.asarray(x, np.float64), nd).tolist()


def _object_meta(obj, k=None, counts=None) -> dict:
    d = {"name": obj.name, "kind": obj.kind,
         "parts": [{"name": p.name, "shape": p.prim.kind, **{a: _r(b) for a, b in p.prim.params().items()},
                    "material": p.material, "pose_in_object": _r(p.local)} for p in obj.parts]}
    if obj.dynamic:
        d["instance_id"] = k + 1
        d["poses_object_to_world"] = _r(obj.poses)
        d["pixel_counts"] = counts.tolist()
        d["visible_frames"] = np.flatnonzero(counts > 0).tolist()
        speed = np.linalg.norm(np.diff(obj.poses[:, :3, 3], axis=0), axis=1) * FPS
        d["mean_speed_mps"] = round(float(speed.mean()), 4) if speed.size else 0.0
    else:
        d["pose_object_to_world"] = _r(obj.poses[0])
    d.update(obj.info)
    return d


def _rotation_deg(Ra, Rb) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))


def _meta(scene: Scene, tracker: _Tracker, n_points: int) -> dict:
    K = scene.K
    c2w = scene.c2w
    pos = c2w[:, :3, 3]
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    rot_steps = [_rotation_deg(c2w[i, :3, :3], c2w[i + 1, :3, :3]) for i in range(scene.T - 1)]
    p = PRESETS[scene.preset]
    return {
        "generator": GENERATOR, "format_version": FORMAT_VERSION,
        "preset": scene.preset, "description": p.description, "seed": scene.seed,
        "frames": scene.T, "width": scene.W, "height": scene.H, "fps": FPS,
        "t0": _scene.T0, "stems": [_stem(t) for t in scene.timestamps],
        "intrinsics": {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
                       "width": scene.W, "height": scene.H, "depth_png_scale": DEPTH_PNG_SCALE},
        "conventions": {
            "world": "metres, z up, floor at z = 0",
            "camera": "OpenCV (x right, y down, z forward); pixel (v, u) centre at (u, v); "
                      "u = fx x / z + cx",
            "poses": "groundtruth.txt and poses_object_to_world are object/camera -> world",
            "depth": "camera-space z of the nearest hit of the ray through the pixel centre",
            "mask": "255 where that nearest hit belongs to a dynamic object (movable objects are "
                    "masked in every frame where visible, also while still)",
            "color": "pixel-centre ray; 2x2 sub-pixel rays at pixels that see several surface "
                     "patches; band-limited textures; view-independent Lambert shading"},
        "camera_path": {
            "length_m": round(float(steps.sum()), 4),
            "extent_m": _r(pos.max(0) - pos.min(0), 4),
            "max_speed_mps": round(float(steps.max() * FPS), 4) if steps.size else 0.0,
            "rotation_first_to_last_deg": round(_rotation_deg(c2w[0, :3, :3], c2w[-1, :3, :3]), 3),
            "max_rotation_per_frame_deg": round(max(rot_steps), 4) if rot_steps else 0.0,
            "description": "smooth hand-held-like sweep with 3-9 Hz shake (~1.5 mm, ~0.15 deg), "
                           "looking into the room"},
        "depth_range_m": _r(tracker.depth_range, 4),
        "room": scene.static_objects[0].info,
        "static_objects": [_object_meta(o) for o in scene.static_objects[1:]],
        "dynamic_objects": [_object_meta(o, k, tracker.counts[k])
                            for k, o in enumerate(scene.dynamic_objects)],
        "static_cloud": {"file": "static_cloud.ply", "points": int(n_points),
                         "spacing_m": _scene.CLOUD_SPACING, "frame": "world",
                         "rule": "every static surface (room and furniture) is cut into cells of "
                                 "side <= spacing_m (cylinder caps: half) and each cell has one "
                                 "sample, the surface point at its centre; a sample is written when "
                                 "its cell is seen: hit by a pixel-centre ray in some frame (below "
                                 "~200 px wide also by the rays of a finer grid on every ~T/12th "
                                 "frame, so the cloud stays dense); so every static depth pixel's 3D "
                                 "point lies within spacing_m / sqrt(2) of a sample; colours are "
                                 "the shaded albedo"},
        "files": {"rgb": "rgb/<stem>.png", "depth": "depth/<stem>.png", "masks": "masks/<stem>.png",
                  "lists": ["rgb.txt", "depth.txt", "associations.txt"],
                  "groundtruth": "groundtruth.txt", "calibration": "calibration.txt",
                  "static_cloud": "static_cloud.ply"},
    }


# --- writing --------------------------------------------------------------------------------

def _check_target(out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists() or out_dir.is_symlink():
        if not out_dir.is_dir():
            raise InputError(f"{out_dir}: exists and is not a directory")
        if any(out_dir.iterdir()):
            if not overwrite:
                raise InputError(f"{out_dir}: exists and is not empty (use --overwrite)")
            if not _is_ours(out_dir):
                raise InputError(f"{out_dir}: refusing to overwrite a directory that is not a "
                                 "rosejax synthetic sequence (no meta.json from this generator)")


def _is_ours(path: Path) -> bool:
    try:
        return json.loads((path / "meta.json").read_text()).get("generator") == GENERATOR
    except (OSError, ValueError, AttributeError):
        return False


def _write_pngs(folder: Path, stem: str, rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray) -> None:
    """rgb/<stem>.png (8-bit RGB), depth/<stem>.png (uint16 metres * 5000, 0 = invalid or beyond
    13.1 m), masks/<stem>.png (0 / 255)."""
    import cv2

    d = np.rint(np.nan_to_num(depth, nan=0.0, posinf=0.0) * DEPTH_PNG_SCALE)
    d = np.where((d > 0) & (d <= 65535), d, 0).astype(np.uint16)
    ok = cv2.imwrite(str(folder / "rgb" / f"{stem}.png"), np.ascontiguousarray(rgb[..., ::-1]))
    ok &= cv2.imwrite(str(folder / "depth" / f"{stem}.png"), d)
    ok &= cv2.imwrite(str(folder / "masks" / f"{stem}.png"), np.where(mask, 255, 0).astype(np.uint8))
    if not ok:
        raise OSError(f"could not write the PNGs of frame {stem} under {folder}")


class _DirWriter:
    """Writes a sequence into a temporary folder beside out_dir and renames it into place on
    commit(); abort() (or an exception inside ``with``) removes it."""

    def __init__(self, out_dir, overwrite: bool):
        self.out = Path(out_dir)
        _check_target(self.out, overwrite)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.tmp-", dir=self.out.parent))
        os.chmod(self.tmp, 0o755)  # mkdtemp makes it private; the result is an ordinary folder
        for d in ("rgb", "depth", "masks"):
            (self.tmp / d).mkdir()
        self.overwrite = overwrite

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self.abort()
        return False

    def frame(self, stem: str, rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray) -> None:
        _write_pngs(self.tmp, stem, rgb, depth, mask)

    def finish(self, c2w, timestamps, K, width, height, points, colors, meta) -> Path:
        from scipy.spatial.transform import Rotation

        stems = [_stem(t) for t in timestamps]
        label = f"rosejax synthetic preset {meta['preset']} seed {meta['seed']}"
        lines = ["# color images", f"# file: '{label}'", "# timestamp filename"]
        (self.tmp / "rgb.txt").write_text("\n".join(lines + [f"{s} rgb/{s}.png" for s in stems]) + "\n")
        lines = ["# depth maps", f"# file: '{label}'", "# timestamp filename"]
        (self.tmp / "depth.txt").write_text("\n".join(lines + [f"{s} depth/{s}.png" for s in stems]) + "\n")
        (self.tmp / "associations.txt").write_text(
            "\n".join(f"{s} rgb/{s}.png {s} depth/{s}.png" for s in stems) + "\n")
        q = Rotation.from_matrix(c2w[:, :3, :3]).as_quat()  # (x, y, z, w)
        q = q * np.where(q[:, 3:] < 0, -1.0, 1.0)
        gt = ["# ground truth trajectory (camera-to-world, exact)", f"# file: '{label}'",
              "# timestamp tx ty tz qx qy qz qw"]
        gt += [f"{s} " + " ".join(f"{v:.9f}" for v in (*c2w[i, :3, 3], *q[i])) for i, s in enumerate(stems)]
        (self.tmp / "groundtruth.txt").write_text("\n".join(gt) + "\n")
        (self.tmp / "calibration.txt").write_text(
            f"# {label}: pinhole, no distortion, pixel centres at integer coordinates\n"
            f"width {width}\nheight {height}\n"
            f"fx {K[0, 0]:.10g}\nfy {K[1, 1]:.10g}\ncx {K[0, 2]:.10g}\ncy {K[1, 2]:.10g}\n"
            f"k1 0 k2 0 p1 0 p2 0 k3 0\n"
            f"depth_png_scale {DEPTH_PNG_SCALE:g}   # depth[m] = png_value / {DEPTH_PNG_SCALE:g} ; 0 = invalid\n")
        write_ply(self.tmp / "static_cloud.ply", points, colors)
        (self.tmp / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
        return self.commit()

    def commit(self) -> Path:
        out = self.out
        trash = None
        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            _check_target(out, self.overwrite)  # the target may have changed meanwhile
            trash = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.replace(out, trash / out.name)
        elif out.exists():
            out.rmdir()  # empty directory: replace it
        os.replace(self.tmp, out)
        if trash is not None:
            shutil.rmtree(trash, ignore_errors=True)
        return out

    def abort(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)


def write_ply(path, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Binary PLY point cloud via trimesh (float vertices, optional uint8 colours)."""
    import trimesh

    cloud = trimesh.PointCloud(np.asarray(points, np.float64),
                               colors=None if colors is None else np.asarray(colors, np.uint8))
    Path(path).write_bytes(cloud.export(file_type="ply"))


def write(seq: SyntheticSequence, out_dir, overwrite: bool = False) -> Path:
    """Write an in-memory sequence to out_dir (TUM layout, see the module docstring)."""
    with _DirWriter(out_dir, overwrite) as w:
        for i, stem in enumerate(seq.stems):
            w.frame(stem, seq.rgb[i], seq.depth[i], seq.masks[i])
        return w.finish(seq.c2w, seq.timestamps, seq.K, seq.width, seq.height,
                        seq.static_points, seq.static_colors, seq.meta)


def generate_to_dir(out_dir, preset: str, frames: int | None = None, size=None, seed: int = 0,
                    overwrite: bool = False, workers: int | None = 1, processes: bool = False,
                    keep_frames: tuple[int, ...] = ()) -> tuple[Path, dict, dict]:
    """Render a preset straight to disk, frame by frame (any length fits in memory), atomically.
    workers > 1: threads, or forked processes with processes=True (a fresh process only).
    Returns (out_dir, meta, {i: (rgb, depth, mask)} for the frames in keep_frames)."""
    p, T, size, seed = _resolve(preset, frames, size, seed)
    out_dir = Path(out_dir)
    _check_target(out_dir, overwrite)  # fail before rendering anything
    scene = build_scene(preset, T, size, seed)
    kept = {}
    with _DirWriter(out_dir, overwrite) as w:
        tracker = _Tracker(scene)
        for f in _run_frames(scene, w.tmp, lambda i: i in keep_frames, workers, processes):
            tracker.add(f)
            if f.arrays is not None:
                rgb, depth, inst = f.arrays
                kept[f.i] = (rgb, depth, inst > 0)
        pts, cols = tracker.cloud()
        meta = _meta(scene, tracker, len(pts))
        w.finish(scene.c2w, scene.timestamps, scene.K, scene.W, scene.H, pts, cols, meta)
    return out_dir, meta, kept


# --- preview --------------------------------------------------------------------------------

def contact_sheet(frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]], labels=None,
                  max_depth: float = 6.0) -> np.ndarray:
    """[(rgb, depth, mask)] -> (3 H, n W, 3) uint8: row 1 rgb, row 2 depth (turbo colour map,
    0..max_depth m), row 3 rgb with the mask in red."""
    import cv2

    cols = []
    for j, (rgb, depth, mask) in enumerate(frames):
        d = np.clip(depth / max_depth * 255.0, 0, 255).astype(np.uint8)
        dcol = cv2.applyColorMap(d, cv2.COLORMAP_TURBO)[..., ::-1]
        over = rgb.copy()
        over[mask] = (0.4 * over[mask] + 0.6 * np.array([255, 0, 0])).astype(np.uint8)
        col = np.concatenate([rgb, dcol, over], axis=0)
        if labels is not None:
            col = np.ascontiguousarray(col)
            cv2.putText(col, str(labels[j]), (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                        (255, 255, 255), 1, cv2.LINE_AA)
        cols.append(col)
    return np.concatenate(cols, axis=1)


def _sheet_frames(T: int, n: int = 4) -> tuple[int, ...]:
    return tuple(sorted(set(int(round(x)) for x in np.linspace(0, T - 1, n))))


# --- command line ---------------------------------------------------------------------------

class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit code 2 via cli_main, no usage dump
        raise InputError(f"{message} (see --help)")


def _int_arg(name):
    def conv(text):
        try:
            return int(text)
        except ValueError:
            raise InputError(f"{name} {text!r}: expected an integer") from None
    return conv


@cli_main
def main(argv: list[str] | None = None) -> int:
    presets = "\n".join(f"  {k:8s} {v.description} ({v.frames} frames)" for k, v in PRESETS.items())
    ap = _Parser(prog="python -m rosejax.data.synthetic",
                 formatter_class=argparse.RawDescriptionHelpFormatter,
                 description="Write a synthetic dynamic scene with exact ground truth in TUM layout:\n"
                             "rgb/ depth/ masks/ (PNG), rgb.txt depth.txt associations.txt,\n"
                             "groundtruth.txt (camera-to-world), calibration.txt, static_cloud.ply, "
                             "meta.json.\n\npresets:\n" + presets)
    ap.add_argument("out_dir", help="output folder (created; must be empty or absent)")
    ap.add_argument("--preset", required=True, help=f"one of: {', '.join(PRESETS)}")
    ap.add_argument("--frames", type=_int_arg("--frames"), default=None,
                    help="number of frames (>= 2; default: the preset's)")
    ap.add_argument("--size", default=None, help="WIDTHxHEIGHT (default: the preset's, 320x240)")
    ap.add_argument("--seed", type=_int_arg("--seed"), default=0, help="random seed (default 0)")
    ap.add_argument("--overwrite", action="store_true",
                    help="replace an existing sequence written by this generator")
    ap.add_argument("--preview", default=None, metavar="PNG",
                    help="also save a contact sheet of 4 frames (rgb / depth / mask) here")
    ap.add_argument("--workers", type=_int_arg("--workers"), default=None,
                    help="render processes (default: min(2, CPUs))")
    args = ap.parse_args(argv)
    size = parse_size(args.size) if args.size is not None else None
    p, T, size, seed = _resolve(args.preset, args.frames, size, args.seed)
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers {args.workers}: must be >= 1")
    t0 = time.perf_counter()
    keep = _sheet_frames(T) if args.preview else ()
    workers = args.workers or min(2, os.cpu_count() or 1)
    out, meta, kept = generate_to_dir(args.out_dir, args.preset, T, size, seed, args.overwrite,
                                      workers, processes=True, keep_frames=keep)
    if args.preview:
        import cv2

        sheet = contact_sheet([kept[i] for i in keep], labels=[f"{args.preset} #{i}" for i in keep])
        Path(args.preview).parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(args.preview), np.ascontiguousarray(sheet[..., ::-1])):
            raise InputError(f"--preview {args.preview}: could not write the image "
                             "(the sequence itself was written)")
    print(f"wrote {T} frames {size[0]}x{size[1]} of preset {args.preset} (seed {seed}) to {out} "
          f"in {time.perf_counter() - t0:.2f} s; camera path {meta['camera_path']['length_m']:.2f} m, "
          f"{len(meta['dynamic_objects'])} dynamic object(s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
