"""Image decoding (OpenCV), undistortion and resizing of RGB, depth and mask images.

Every reader here raises :class:`rosejax.errors.InputError` naming the file when the file is
missing or cannot be decoded; the caller (the SLAM loop) decides whether to skip the frame.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from rosejax.errors import InputError
from rosejax.io.calibration import Calibration

#: file extensions treated as images (lower case)
IMAGE_EXTENSIONS: frozenset[str] = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff",
                                              ".webp", ".ppm", ".pgm"})
#: TUM / Bonn 16-bit depth PNGs store metres * 5000
TUM_DEPTH_SCALE: float = 5000.0
#: a GT mask pixel is dynamic when its 8-bit value is above this (masks are 0 / 255)
MASK_THRESHOLD: int = 127


def _missing_or_undecodable(path: Path, what: str) -> InputError:
    if not path.exists():
        return InputError(f"{path}: {what} file not found")
    return InputError(f"{path}: cannot decode {what} image (expected a readable image file)")


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """Read an image file -> (H, W, 3) uint8 RGB (grey images are expanded, alpha dropped;
    16-bit images are reduced to 8 bits by OpenCV's IMREAD_COLOR)."""
    path = Path(path)
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise _missing_or_undecodable(path, "RGB")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_image_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) of an image file (decodes it; OpenCV has no header-only reader)."""
    rgb = read_rgb(path)
    return rgb.shape[1], rgb.shape[0]


def read_depth(path: str | os.PathLike, scale: float = TUM_DEPTH_SCALE) -> np.ndarray:
    """Read a depth image -> (H, W) float32 metres, 0 where there is no measurement.

    Integer images (16-bit PNG) are divided by ``scale`` (value per metre); float images
    (TIFF / EXR) are taken to be in metres already. Non-finite and negative values become 0.
    """
    path = Path(path)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise _missing_or_undecodable(path, "depth")
    if raw.ndim != 2:
        raise InputError(f"{path}: expected a single-channel depth image, got {raw.shape[2]} "
                         f"channels")
    if np.issubdtype(raw.dtype, np.integer):
        depth = raw.astype(np.float32) / np.float32(scale)
    else:
        depth = raw.astype(np.float32)
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


def read_mask(path: str | os.PathLike) -> np.ndarray:
    """Read a mask image -> (H, W) bool, True where the 8-bit grey value > MASK_THRESHOLD
    (masks saved as 0 / 255); a mask whose values are all 0 or 1 (saved as 0 / 1) is True
    where it is 1."""
    path = Path(path)
    grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if grey is None:
        raise _missing_or_undecodable(path, "mask")
    return grey > (0 if grey.max() <= 1 else MASK_THRESHOLD)


def undistort_maps(calib: Calibration) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV remap tables (two (H, W) float32 arrays) that undistort images of ``calib``
    onto the same pinhole K (so the undistorted images have ``calib.without_distortion()``)."""
    k = calib.K
    return cv2.initUndistortRectifyMap(k, np.asarray(calib.dist, np.float64), None, k,
                                       calib.size, cv2.CV_32FC1)


def remap(image: np.ndarray, maps: tuple[np.ndarray, np.ndarray], nearest: bool) -> np.ndarray:
    """Apply undistortion maps; bilinear for colour, nearest for depth and masks (never blend
    depths across an edge or invent mask values). Pixels that map outside become 0."""
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    src = image.view(np.uint8) if image.dtype == bool else image
    out = cv2.remap(src, maps[0], maps[1], interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.astype(bool) if image.dtype == bool else out


def resize(image: np.ndarray, size: tuple[int, int], nearest: bool) -> np.ndarray:
    """Resize to ``size`` = (width, height). Colour: area averaging when shrinking (no
    aliasing), bilinear when enlarging; depth and masks: nearest neighbour."""
    w, h = size
    if image.shape[1] == w and image.shape[0] == h:
        return image
    if nearest:
        interp = cv2.INTER_NEAREST
    else:
        shrink = w < image.shape[1] or h < image.shape[0]
        interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    src = image.view(np.uint8) if image.dtype == bool else image
    out = cv2.resize(src, (w, h), interpolation=interp)
    return out.astype(bool) if image.dtype == bool else out
