"""Sequence readers: TUM RGB-D, Bonn RGB-D Dynamic, Wild-SLAM MoCap, image folders, videos.

``open_sequence(SEQ)`` looks at what SEQ contains and returns a :class:`Sequence`: metadata up
front, frames decoded lazily (``seq[i]``, ``for frame in seq``), each a :class:`Frame` with
``index, timestamp, stem, rgb (H, W, 3) uint8, depth (H, W) float32 metres or None,
gt_c2w (4, 4) float64 or None, gt_mask (H, W) bool or None``.

Format detection (``format="auto"``), in this order
---------------------------------------------------
1. SEQ is a video file (``.mp4 .avi .mov .mkv .m4v .webm``) -> ``video``.
2. SEQ holds ``rgb.txt`` -> a TUM-layout folder:
   ``bonn`` when the folder name or a ``#`` header line of rgb.txt contains ``rgbd_bonn``
   (Bonn's sequences and bags are all named ``rgbd_bonn_*``); ``wild_slam_mocap`` when the
   folder name is one of the Wild-SLAM MoCap sequences (ANYmal1, basketball, crowd, ...);
   otherwise ``tum`` (TUM RGB-D and anything else in its layout, e.g. M3DGR).
3. SEQ holds image files, or a ``rgb/`` sub-folder of images -> ``images``.
4. SEQ holds exactly one video file -> ``video``.
Anything else (an empty folder, a missing path) is an InputError.

TUM layout
----------
``rgb.txt``: ``timestamp filename`` lines (exactly 2 columns, timestamps strictly increasing,
file names relative to SEQ); optional ``depth.txt`` (same form) and ``groundtruth.txt``
(``timestamp tx ty tz qx qy qz qw``, camera-to-world); ``#`` lines are comments. Depth PNGs hold
metres x 5000 (``depth_png_scale`` in calibration.txt overrides), 0 = no measurement. Each RGB
frame gets the depth image and the GT pose with the NEAREST timestamp when
``|dt| <= max_diff`` (default 0.02 s, inclusive; ties go to the earlier one; one depth image or
pose may serve several frames); otherwise ``None``. ``Sequence.depth_index`` / ``gt_index``
hold the chosen rows (-1: none) and ``n_depth`` / ``n_gt`` count them. GT poses are not
interpolated.

Frame-index timestamps (M3DGR)
------------------------------
Some TUM-layout folders put the frame INDEX in the timestamp column (M3DGR: ``0 rgb/frame0000.jpg``).
A timestamp column counts as indices when every value is a non-negative integer below 1e6
(a real Unix time in seconds is above 1e9); pass ``index_timestamps=True/False`` to override.
Index timestamps are converted to seconds as ``index / fps``, with ``fps`` defaulting to 30 Hz
(:data:`DEFAULT_FPS`, the rate such cameras, M3DGR's RealSense among them, run at); the same
conversion applies to depth.txt and groundtruth.txt of that folder. ``Sequence.timestamps_from``
says which rule was used. ``fps`` is ignored when the files hold real timestamps.

Image folders and videos
------------------------
An image folder's frames are its image files in natural name order (``frame2`` before
``frame10``); a video's frames are decoded with OpenCV (random access seeks). Timestamps are
``index / fps``: ``fps`` option, else (video) the container's frame rate, else 30 Hz. Stems are
the file stems (image folder) or ``%06d`` indices (video).

GT masks
--------
A ``masks/`` folder beside ``rgb.txt`` (or the images) holds GT dynamic masks named by the
frame's stem (``masks/<stem>.png``, any image extension); a pixel is dynamic when its grey value
is above 127. ``Frame.gt_mask`` is None for frames without a mask file.

Calibration (``calibration="auto"``)
------------------------------------
``calibration.txt`` or ``calibration.json`` in SEQ (format: :mod:`rosejax.io.calibration`);
else None - the SLAM estimates the intrinsics (a folder without a calibration file is an
uncalibrated sequence, even when its name reveals the dataset). ``calibration="published"``
falls back instead to the dataset's published calibration for Bonn, Wild-SLAM MoCap (per
sequence) and TUM (freiburg1/2/3 recognised from the folder name or the rgb.txt header). ``calibration=None`` never uses any; a path or a
:class:`Calibration` is used as given. A calibration's width/height must be the images' size.

Undistortion and working resolution
-----------------------------------
With non-zero distortion and ``undistort=True`` (default) every RGB, depth and mask image is
remapped with OpenCV onto the same K (bilinear for colour, nearest for depth and masks; pixels
from outside the image become 0), and ``Sequence.calibration`` has zero distortion;
``Sequence.distortion`` keeps the coefficients that were removed. ``size=(width, height)``
resizes after undistortion (colour: area averaging when shrinking; depth and masks: nearest) and
scales the intrinsics so pixel centres stay at integer coordinates (cx' = (cx + 0.5) s - 0.5).

Bonn GT
-------
Bonn poses are corrected as the dataset prescribes (:mod:`rosejax.io.datasets`), then made
rigid: the 3x3 blocks (1.0593 x a rotation after the correction) are replaced by their nearest
rotations; camera positions are exactly the published formula's. The removed factor is in
``Sequence.notes`` and is also emitted as a warning.

Errors
------
Missing rgb.txt (with ``format="tum"``), empty folders, malformed list lines, GT lines with a
wrong column count or NaN values raise :class:`rosejax.errors.InputError` at ``open_sequence``
naming the file and line. Unreadable or wrongly sized images raise InputError naming the file
when that frame is loaded, so that the SLAM loop decides whether to skip it (exception: without
a calibration, ``open_sequence`` decodes the first image to learn the image size).
"""

from __future__ import annotations

import math
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence as SequenceT

import cv2
import numpy as np

from rosejax.errors import InputError
from rosejax.io import datasets
from rosejax.io.calibration import Calibration, read_calibration_with_depth_scale
from rosejax.io.images import (IMAGE_EXTENSIONS, TUM_DEPTH_SCALE, read_depth, read_mask,
                               read_rgb, remap, resize, undistort_maps)
from rosejax.io.trajectory import Trajectory, _data_lines, read_tum_trajectory

#: frame rate assumed for index timestamps, image folders and videos without a rate
DEFAULT_FPS: float = 30.0
#: default max |dt| (s) between an RGB frame and its depth image / GT pose (TUM's 20 ms)
DEFAULT_MAX_DIFF: float = 0.02
#: timestamps all below this and integral are frame indices (Unix seconds are > 1e9)
INDEX_TIMESTAMP_LIMIT: float = 1e6
VIDEO_EXTENSIONS: frozenset[str] = frozenset({".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm"})
FORMATS: tuple[str, ...] = ("tum", "bonn", "wild_slam_mocap", "images", "video")
CALIBRATION_FILES: tuple[str, ...] = ("calibration.txt", "calibration.json")
MASKS_DIR: str = "masks"


@dataclass(frozen=True)
class Frame:
    """One frame of a sequence (arrays at the sequence's working size)."""

    index: int
    timestamp: float  # seconds
    stem: str  # file stem of the RGB image (video: %06d index)
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray | None = None  # (H, W) float32 metres, 0 = no measurement
    gt_c2w: np.ndarray | None = None  # (4, 4) float64 camera-to-world
    gt_mask: np.ndarray | None = None  # (H, W) bool, True = dynamic


# --- helpers ---------------------------------------------------------------------------------


def _natural_key(name: str):
    return [int(p) if p.isdigit() else p.lower() for p in re.split(r"(\d+)", name)]


def _list_images(folder: Path) -> list[Path]:
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS]
    return sorted(files, key=lambda p: _natural_key(p.name))


def _list_videos(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in VIDEO_EXTENSIONS)


def associate_nearest(query: np.ndarray, ref: np.ndarray, max_diff: float) -> np.ndarray:
    """For each of the (N,) ``query`` times, the index into the (M,) ``ref`` times of the
    nearest one with |dt| <= max_diff (ties: the earlier time), else -1. ``ref`` need not be
    sorted. -> (N,) int64."""
    query = np.asarray(query, np.float64)
    ref = np.asarray(ref, np.float64)
    out = np.full(query.shape[0], -1, np.int64)
    if ref.size == 0 or query.size == 0:
        return out
    order = np.argsort(ref, kind="stable")
    srt = ref[order]
    hi = np.clip(np.searchsorted(srt, query, side="left"), 0, srt.size - 1)  # first >= q
    lo = np.clip(hi - 1, 0, srt.size - 1)
    d_hi = np.abs(srt[hi] - query)
    d_lo = np.abs(query - srt[lo])
    pick = np.where(d_lo <= d_hi, lo, hi)  # ties -> earlier
    d = np.minimum(d_lo, d_hi)
    ok = d <= max_diff
    out[ok] = order[pick[ok]]
    return out


def _read_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """A TUM ``timestamp filename`` list -> ((N,) times, N names)."""
    if not path.is_file():
        raise InputError(f"{path}: file not found (expected 'timestamp filename' lines)")
    times, names = [], []
    for lineno, tok in _data_lines(path):
        if len(tok) != 2:
            raise InputError(f"{path}:{lineno}: expected 2 columns 'timestamp filename', "
                             f"got {len(tok)}")
        try:
            t = float(tok[0])
        except ValueError:
            raise InputError(f"{path}:{lineno}: expected a timestamp (number), got {tok[0]!r}") from None
        if not math.isfinite(t):
            raise InputError(f"{path}:{lineno}: expected a finite timestamp, got {tok[0]}")
        times.append(t)
        names.append(tok[1])
    if not times:
        raise InputError(f"{path}: expected 'timestamp filename' lines, found none")
    return np.asarray(times, np.float64), names


def _list_header(path: Path) -> str:
    """The ``#`` comment lines of a list file, joined (TUM's name the source bag there)."""
    return " ".join(ln for ln in path.read_text(errors="replace").splitlines()
                    if ln.lstrip().startswith("#"))


def _check_increasing(path: Path, times: np.ndarray) -> None:
    bad = np.nonzero(np.diff(times) <= 0)[0]
    if bad.size:
        i = int(bad[0]) + 1
        raise InputError(f"{path}: data line {i + 1}: expected timestamps to increase, "
                         f"got {times[i]!r} after {times[i - 1]!r}")


def looks_like_indices(times: np.ndarray) -> bool:
    """True when a timestamp column holds frame indices, not seconds (see module docs)."""
    t = np.asarray(times, np.float64)
    return bool(t.size and np.all(t == np.floor(t)) and t.min() >= 0
                and t.max() < INDEX_TIMESTAMP_LIMIT)


def _mask_index(folder: Path) -> dict[str, Path]:
    if not folder.is_dir():
        return {}
    out: dict[str, Path] = {}
    for p in sorted(folder.iterdir(), key=lambda p: (p.suffix.lower() != ".png", p.name)):
        if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS:
            out.setdefault(p.stem, p)  # a .png wins over other extensions of the same stem
    return out


def _find_calibration_file(folder: Path) -> Path | None:
    for name in CALIBRATION_FILES:
        if (folder / name).is_file():
            return folder / name
    return None


# --- frame sources ---------------------------------------------------------------------------


class _ImageFiles:
    def __init__(self, paths: list[Path]):
        self.paths = paths

    def read(self, i: int) -> np.ndarray:
        return read_rgb(self.paths[i])

    def name(self, i: int) -> str:
        return str(self.paths[i])


class _VideoFrames:
    """Random access into a video through one OpenCV capture (sequential reads are cheap;
    any other index seeks)."""

    def __init__(self, path: Path, count: int):
        self.path, self.count = path, count
        self._cap: cv2.VideoCapture | None = None
        self._next = 0

    def read(self, i: int) -> np.ndarray:
        if self._cap is None:
            self._cap = cv2.VideoCapture(str(self.path))
            self._next = 0
        if i != self._next:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, i)
        ok, bgr = self._cap.read()
        if not ok or bgr is None:
            self._next = -1  # force a seek next time
            raise InputError(f"{self.path}: cannot decode video frame {i}")
        self._next = i + 1
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def name(self, i: int) -> str:
        return f"{self.path} frame {i}"

    def __getstate__(self):
        return {"path": self.path, "count": self.count, "_cap": None, "_next": 0}


def _video_info(path: Path) -> tuple[int, float, tuple[int, int]]:
    """(frame count, container fps or 0, (width, height)) of a video; the count is the
    container's when its last frame decodes, else counted by grabbing every frame."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(f"{path}: cannot open video (expected a video OpenCV can decode)")
    try:
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        trusted = False
        if n > 0:
            cap.set(cv2.CAP_PROP_POS_FRAMES, n - 1)
            trusted = cap.read()[0] and not cap.read()[0]
        if not trusted:  # container count missing or wrong: count exactly
            cap.release()
            cap = cv2.VideoCapture(str(path))
            n = 0
            while cap.grab():
                n += 1
    finally:
        cap.release()
    if n == 0 or size[0] <= 0 or size[1] <= 0:
        raise InputError(f"{path}: video has no decodable frames")
    return n, fps, size


# --- the sequence ----------------------------------------------------------------------------


class Sequence:
    """A video sequence: metadata plus lazily decoded frames (indexable, iterable).

    Attributes (all read-only by convention):
      path, name, format; size / native_size: (width, height) of the frames as yielded / as
      stored; calibration: :class:`Calibration` of the yielded frames or None;
      native_calibration: as read (with its distortion); distortion: the (k1, k2, p1, p2, k3)
      of the source images or None; timestamps: (N,) float64 s; stems: N file stems;
      timestamps_from: 'file', 'index/fps' or 'fps'; fps: the rate used or None;
      depth_index, gt_index: (N,) int rows of depth.txt / groundtruth.txt (-1: none);
      groundtruth: every GT pose of the file (corrected for Bonn) or None;
      max_diff: association limit (s); depth_scale; notes: human-readable remarks.
    """

    def __init__(self, *, path: Path, name: str, format: str, source, timestamps: np.ndarray,
                 stems: list[str], native_size: tuple[int, int], size: tuple[int, int],
                 native_calibration: Calibration | None, undistort: bool,
                 depth_paths: list[Path] | None = None, depth_index: np.ndarray | None = None,
                 depth_scale: float = TUM_DEPTH_SCALE, groundtruth: Trajectory | None = None,
                 gt_index: np.ndarray | None = None, mask_paths: dict[str, Path] | None = None,
                 max_diff: float = DEFAULT_MAX_DIFF, timestamps_from: str = "file",
                 fps: float | None = None, notes: SequenceT[str] = ()):
        n = len(stems)
        self.path, self.name, self.format = path, name, format
        self._source = source
        self.timestamps = np.asarray(timestamps, np.float64)
        self.stems = list(stems)
        self.native_size, self.size = tuple(native_size), tuple(size)
        self.native_calibration = native_calibration
        self.distortion = (native_calibration.dist if native_calibration is not None
                           and native_calibration.has_distortion else None)
        self._undistort = bool(undistort and self.distortion is not None)
        if native_calibration is None:
            self.calibration = None
        else:
            base = native_calibration.without_distortion() if self._undistort else native_calibration
            self.calibration = base.scaled(*self.size) if self.size != base.size else base
        self._maps = None
        self._depth_paths = depth_paths or []
        self.depth_index = depth_index if depth_index is not None else np.full(n, -1, np.int64)
        self.depth_scale = float(depth_scale)
        self.groundtruth = groundtruth
        self.gt_index = gt_index if gt_index is not None else np.full(n, -1, np.int64)
        self._mask_paths = mask_paths or {}
        self.max_diff = float(max_diff)
        self.timestamps_from, self.fps = timestamps_from, fps
        self.notes = list(notes)

    # -- metadata --
    def __len__(self) -> int:
        return len(self.stems)

    @property
    def n_depth(self) -> int:
        """Frames with a depth image within max_diff."""
        return int(np.count_nonzero(self.depth_index >= 0))

    @property
    def n_gt(self) -> int:
        """Frames with a GT pose within max_diff."""
        return int(np.count_nonzero(self.gt_index >= 0))

    @property
    def n_gt_masks(self) -> int:
        return sum(s in self._mask_paths for s in self.stems)

    @property
    def has_depth(self) -> bool:
        return self.n_depth > 0

    @property
    def has_gt(self) -> bool:
        return self.n_gt > 0

    @property
    def has_gt_masks(self) -> bool:
        return self.n_gt_masks > 0

    def gt_pose(self, i: int) -> np.ndarray | None:
        """(4, 4) GT camera-to-world of frame i, or None."""
        k = int(self.gt_index[i])
        return None if k < 0 else self.groundtruth.c2w[k].copy()

    def gt_trajectory(self) -> Trajectory | None:
        """GT poses of the frames that have one, at the FRAMES' timestamps (N_gt poses)."""
        if self.groundtruth is None:
            return None
        ok = self.gt_index >= 0
        return Trajectory(self.timestamps[ok], self.groundtruth.c2w[self.gt_index[ok]])

    def summary(self) -> dict:
        """JSON-ready metadata."""
        c = self.calibration
        return {
            "path": str(self.path), "name": self.name, "format": self.format,
            "n_frames": len(self), "size": list(self.size), "native_size": list(self.native_size),
            "calibration": None if c is None else c.to_dict(),
            "distortion": None if self.distortion is None else list(self.distortion),
            "undistorted": self._undistort, "timestamps_from": self.timestamps_from,
            "fps": self.fps, "max_diff_s": self.max_diff, "n_depth": self.n_depth,
            "n_gt": self.n_gt, "n_gt_masks": self.n_gt_masks, "notes": self.notes,
        }

    def __repr__(self) -> str:
        return (f"Sequence({self.name!r}, format={self.format!r}, n={len(self)}, size={self.size}, "
                f"calibrated={self.calibration is not None}, depth={self.n_depth}, gt={self.n_gt}, "
                f"masks={self.n_gt_masks})")

    # -- frames --
    def _geometry(self, image: np.ndarray, nearest: bool, what: str) -> np.ndarray:
        w, h = self.native_size
        if image.shape[1] != w or image.shape[0] != h:
            raise InputError(f"{what}: expected a {w}x{h} image like the rest of the sequence, "
                             f"got {image.shape[1]}x{image.shape[0]}")
        if self._undistort:
            if self._maps is None:
                self._maps = undistort_maps(self.native_calibration)
            image = remap(image, self._maps, nearest)
        return resize(image, self.size, nearest)

    def _index(self, i: int) -> int:
        n = len(self)
        i = int(i)
        if i < -n or i >= n:
            raise IndexError(f"frame {i} out of range for a sequence of {n} frames")
        return i % n

    def load_rgb(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of frame i (undistorted, resized)."""
        i = self._index(i)
        return self._geometry(self._source.read(i), False, self._source.name(i))

    def load_depth(self, i: int) -> np.ndarray | None:
        """(H, W) float32 metres of frame i's associated depth image, or None."""
        k = int(self.depth_index[self._index(i)])
        if k < 0:
            return None
        p = self._depth_paths[k]
        return self._geometry(read_depth(p, self.depth_scale), True, str(p))

    def load_mask(self, i: int) -> np.ndarray | None:
        """(H, W) bool GT dynamic mask of frame i, or None."""
        p = self._mask_paths.get(self.stems[self._index(i)])
        return None if p is None else self._geometry(read_mask(p), True, str(p))

    def __getitem__(self, i: int) -> Frame:
        if isinstance(i, slice):
            raise TypeError("index a Sequence with an int (iterate over range(...)[slice])")
        i = self._index(i)
        return Frame(index=i, timestamp=float(self.timestamps[i]), stem=self.stems[i],
                     rgb=self.load_rgb(i), depth=self.load_depth(i), gt_c2w=self.gt_pose(i),
                     gt_mask=self.load_mask(i))

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]


# --- opening ---------------------------------------------------------------------------------


def detect_format(path: str | os.PathLike) -> str:
    """The format ``open_sequence`` would read SEQ as (see the module docstring)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or folder (expected a sequence folder or a video)")
    if path.is_file():
        if path.suffix.lower() in VIDEO_EXTENSIONS:
            return "video"
        raise InputError(f"{path}: expected a sequence folder or a video file "
                         f"({' '.join(sorted(VIDEO_EXTENSIONS))})")
    if (path / "rgb.txt").is_file():
        header = _list_header(path / "rgb.txt")
        if datasets.is_bonn_name(path.name) or datasets.is_bonn_name(header):
            return "bonn"
        if datasets.wild_slam_mocap_calibration(path.name) is not None:
            return "wild_slam_mocap"
        return "tum"
    if _list_images(path) or ((path / "rgb").is_dir() and _list_images(path / "rgb")):
        return "images"
    if len(_list_videos(path)) == 1:
        return "video"
    raise InputError(f"{path}: found no rgb.txt, no images and no single video (expected a "
                     f"TUM-layout folder with rgb.txt, a folder of images or a video file)")


def _known_calibration(fmt: str, path: Path, header: str) -> tuple[Calibration | None, str]:
    if fmt == "bonn":
        return datasets.BONN_CALIBRATION, "Bonn RGB-D Dynamic published calibration"
    if fmt == "wild_slam_mocap":
        return (datasets.wild_slam_mocap_calibration(path.name),
                f"Wild-SLAM MoCap '{path.name}' published calibration")
    if fmt == "tum":
        group = datasets.tum_group(path.name) or datasets.tum_group(header)
        if group:
            return datasets.TUM_CALIBRATIONS[group], f"TUM RGB-D {group} published calibration"
    return None, ""


def _check_size(size) -> tuple[int, int] | None:
    if size is None:
        return None
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise InputError(f"size: expected (width, height), got {size!r}") from None
    if w <= 0 or h <= 0 or (w, h) != tuple(size):
        raise InputError(f"size: expected two positive integers (width, height), got {size!r}")
    return w, h


def open_sequence(path: str | os.PathLike, *, fps: float | None = None,
                  size: tuple[int, int] | None = None, max_diff: float = DEFAULT_MAX_DIFF,
                  format: str = "auto", calibration: "str | os.PathLike | Calibration | None" = "auto",
                  undistort: bool = True, index_timestamps: bool | None = None,
                  depth_scale: float | None = None) -> Sequence:
    """Open the sequence at ``path`` (folder or video file); see the module docstring.

    fps: frame rate for index timestamps, image folders and videos (default: container rate or
    30 Hz). size: working (width, height), default native. max_diff: max |dt| in seconds
    between a frame and its depth image / GT pose (inclusive). format: 'auto' or one of
    FORMATS. calibration: 'auto', None, a file path or a Calibration. undistort: remove lens
    distortion when the calibration has some. index_timestamps: force (True) or forbid (False)
    reading the timestamp column as frame indices (None: auto). depth_scale: depth PNG value
    per metre (default: calibration file's depth_png_scale, else 5000).
    """
    path = Path(path)
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise InputError(f"fps: expected a positive number, got {fps!r}")
    if not (math.isfinite(max_diff) and max_diff >= 0):
        raise InputError(f"max_diff: expected a non-negative number of seconds, got {max_diff!r}")
    work_size = _check_size(size)
    fmt = detect_format(path) if format == "auto" else format
    if fmt not in FORMATS:
        raise InputError(f"format: expected 'auto' or one of {', '.join(FORMATS)}, got {format!r}")
    folder = path.parent if path.is_file() else path
    notes: list[str] = []

    # calibration
    calib: Calibration | None = None
    file_scale: float | None = None
    header = ""
    if fmt in ("tum", "bonn", "wild_slam_mocap") and (path / "rgb.txt").is_file():
        header = _list_header(path / "rgb.txt")
    if isinstance(calibration, Calibration):
        calib = calibration
    elif calibration is None:
        calib = None
    elif isinstance(calibration, str) and calibration in ("auto", "published"):
        cfile = _find_calibration_file(path) if path.is_dir() else None
        if cfile is not None:
            calib, file_scale = read_calibration_with_depth_scale(cfile)
            notes.append(f"calibration from {cfile.name}")
        elif calibration == "published":
            calib, what = _known_calibration(fmt, path, header)
            if calib is not None:
                notes.append(f"calibration: {what}")
    else:
        calib, file_scale = read_calibration_with_depth_scale(calibration)
        notes.append(f"calibration from {calibration}")
    dscale = float(depth_scale if depth_scale is not None else file_scale or TUM_DEPTH_SCALE)

    if fmt == "video":
        vpath = path if path.is_file() else _list_videos(path)[0] if _list_videos(path) else None
        if vpath is None:
            raise InputError(f"{path}: expected a video file in this folder, found none")
        n, container_fps, native = _video_info(vpath)
        rate = fps or (container_fps if container_fps > 0 else DEFAULT_FPS)
        seq_kw = dict(source=_VideoFrames(vpath, n), timestamps=np.arange(n) / rate,
                      stems=[f"{i:06d}" for i in range(n)], native_size=native,
                      timestamps_from="fps", fps=rate, name=vpath.stem)
        mask_dir = folder / MASKS_DIR
    elif fmt == "images":
        img_dir = path if _list_images(path) else path / "rgb"
        files = _list_images(img_dir) if img_dir.is_dir() else []
        if not files:
            raise InputError(f"{path}: expected image files ({' '.join(sorted(IMAGE_EXTENSIONS))}), "
                             f"found none")
        rate = fps or DEFAULT_FPS
        native = calib.size if calib is not None else read_rgb(files[0]).shape[1::-1]
        seq_kw = dict(source=_ImageFiles(files), timestamps=np.arange(len(files)) / rate,
                      stems=[p.stem for p in files], native_size=native, timestamps_from="fps",
                      fps=rate, name=path.name)
        mask_dir = path / MASKS_DIR
    else:
        seq_kw, extra, more_notes = _open_tum_layout(path, fmt, fps, max_diff, index_timestamps,
                                                     calib)
        notes += more_notes
        seq_kw.update(extra)
        mask_dir = path / MASKS_DIR

    native = tuple(int(v) for v in seq_kw["native_size"])
    if calib is not None and calib.size != native:
        raise InputError(f"calibration is for {calib.width}x{calib.height} images but the "
                         f"sequence's images are {native[0]}x{native[1]} (expected equal sizes)")
    seq_kw["native_size"] = native
    return Sequence(path=path, format=fmt, size=work_size or native, native_calibration=calib,
                    undistort=undistort, depth_scale=dscale, mask_paths=_mask_index(mask_dir),
                    max_diff=max_diff, notes=notes, **seq_kw)


def _open_tum_layout(path: Path, fmt: str, fps: float | None, max_diff: float,
                     index_timestamps: bool | None, calib: Calibration | None):
    notes: list[str] = []
    rgb_txt = path / "rgb.txt"
    times, names = _read_list(rgb_txt)
    _check_increasing(rgb_txt, times)
    as_index = looks_like_indices(times) if index_timestamps is None else index_timestamps
    rate = None
    if as_index:
        rate = fps or DEFAULT_FPS
        notes.append(f"rgb.txt holds frame indices: timestamp = index / {rate:g} Hz")
    to_seconds = (lambda t: t / rate) if as_index else (lambda t: t)
    times = to_seconds(times)
    rgb_paths = [path / n for n in names]

    depth_paths, depth_index = None, None
    if (path / "depth.txt").is_file():
        dt, dnames = _read_list(path / "depth.txt")
        depth_paths = [path / n for n in dnames]
        depth_index = associate_nearest(times, to_seconds(dt), max_diff)

    gt, gt_index = None, None
    if (path / "groundtruth.txt").is_file():
        raw = read_tum_trajectory(path / "groundtruth.txt")
        poses = raw.c2w
        if fmt == "bonn":
            poses, scale = datasets.rigidify(datasets.bonn_correct_pose(poses))
            s = float(np.mean(scale))
            msg = (f"Bonn GT corrected as T_ROS^-1 T T_ROS T_M; its rotation blocks were "
                   f"{s:.4f} x a rotation (T_M as published) and were replaced by the nearest "
                   f"rotation; camera positions are unchanged")
            notes.append(msg)
            warnings.warn(msg, stacklevel=3)
        gt = Trajectory(to_seconds(raw.timestamps), poses)
        gt_index = associate_nearest(times, gt.timestamps, max_diff)

    # the calibration states the size; without one, decode the first frame to learn it
    native = calib.size if calib is not None else read_rgb(rgb_paths[0]).shape[1::-1]
    kw = dict(source=_ImageFiles(rgb_paths), timestamps=times,
              stems=[Path(n).stem for n in names], native_size=native, name=path.name)
    extra = dict(depth_paths=depth_paths, depth_index=depth_index, groundtruth=gt,
                 gt_index=gt_index, timestamps_from="index/fps" if as_index else "file", fps=rate)
    return kw, extra, notes
