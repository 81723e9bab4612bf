"""Host operations on (H, W) bool masks shared by the mask stages: 8-connected components
(small ones dropped, new ones found, the ones touching seeds), dilation, and carrying a mask or
image along a dense flow, with the Lab distance between what was carried and what is there."""

from __future__ import annotations

import cv2
import numpy as np

from rosejax.frontend import flow as flowmod


def drop_small(mask: np.ndarray, min_pixels: int) -> np.ndarray:
    """Remove 8-connected components of fewer than ``min_pixels`` pixels."""
    if min_pixels <= 1 or not mask.any():
        return mask
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_pixels
    return keep[lab]


def new_regions(mask: np.ndarray, tracked: np.ndarray, min_pixels: int) -> np.ndarray:
    """Connected components of ``mask`` of at least ``min_pixels`` that do not touch the
    ``tracked`` mask at all: movers seen for the first time (a component that touches the
    track is the same mover, grown)."""
    if not mask.any():
        return mask
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    touched = np.zeros(n, bool)
    touched[np.unique(lab[tracked & mask])] = True
    keep = (stats[:, cv2.CC_STAT_AREA] >= min_pixels) & ~touched
    keep[0] = False
    return keep[lab]


def components_touching(mask: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """The 8-connected components of ``mask`` that contain at least one ``seeds`` pixel."""
    if not (mask & seeds).any():
        return np.zeros_like(mask)
    n, lab = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    keep[np.unique(lab[mask & seeds])] = True
    keep[0] = False
    return keep[lab]


def dilate_disc(mask: np.ndarray, r: int) -> np.ndarray:
    """``mask`` grown by a disc of radius ``r`` pixels (itself where r <= 0 or it is empty)."""
    if r > 0 and mask.any():
        mask = cv2.dilate(mask.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2)) > 0
    return mask


def carry(mask: np.ndarray, flow_to_prev: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """A mask of the previous frame carried into the current one: pixel p takes the previous
    mask at p + flow(p) (flow from the current to the previous frame), as a float in [0, 1]
    (bilinear). Any (H, W, ...) float image carries too."""
    h, w = mask.shape[:2]
    grid = flowmod.pixel_grid(h, w) + flow_to_prev
    out = cv2.remap(mask.astype(np.float32), grid[..., 0], grid[..., 1], interpolation=cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    return out


def carried_lab_distance(lab_src: np.ndarray, lab_dst: np.ndarray, flow_dst_to_src: np.ndarray,
                         border: int = cv2.BORDER_CONSTANT) -> np.ndarray:
    """(H, W) CIE Lab distance (OpenCV 8-bit Lab, 3x3-smoothed) between each pixel p of ``lab_dst``
    and the pixel p + flow(p) of ``lab_src`` (bilinear; what :func:`carry` takes from with the
    default ``border``, 0 outside)."""
    h, w = lab_dst.shape[:2]
    grid = flowmod.pixel_grid(h, w) + flow_dst_to_src
    taken = cv2.remap(cv2.blur(lab_src.astype(np.float32), (3, 3)), grid[..., 0], grid[..., 1], cv2.INTER_LINEAR,
                      borderMode=border, borderValue=0.0)
    return np.linalg.norm(cv2.blur(lab_dst.astype(np.float32), (3, 3)) - taken, axis=-1)


def carry_mismatch(lab_prev: np.ndarray, lab_next: np.ndarray, flow_prev_to_next: np.ndarray,
                   region: np.ndarray) -> float:
    """Median CIE Lab distance (OpenCV 8-bit Lab, 3x3-smoothed) between the pixels of ``region``
    in the earlier frame and the pixels of the later frame the flow sends them to."""
    d = carried_lab_distance(lab_next, lab_prev, flow_prev_to_next, cv2.BORDER_REPLICATE)
    return float(np.median(d[region]))
