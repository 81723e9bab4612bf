"""Shared multi-view geometry (no state, no I/O).

- :mod:`rosejax.geometry.epipolar`: RANSAC fundamental matrices from flow (host, OpenCV USAC) and
  the Sampson distance of correspondences / flow fields to F (pure JAX, paper Eq. 6).
- :mod:`rosejax.geometry.warp` (pure JAX): depth-based warping between views (paper Eq. 5), the
  view overlap ratio of Eq. 4 and bilinear sampling at warped coordinates.

Optical flow lives in :mod:`rosejax.frontend.flow`, self-calibration and the two-view start in
:mod:`rosejax.init`.
"""

from rosejax.geometry.epipolar import (FundamentalResult, estimate_fundamental, fit_fundamental,
                                       sample_correspondences, sampson_distance,
                                       sampson_distance_reference, sampson_map)
from rosejax.geometry.warp import (WarpResult, backproject, overlap_ratio, project,
                                   sample_bilinear, sample_bilinear_reference, transfer_pixels,
                                   warp_depth, warp_depth_reference)

__all__ = [
    "FundamentalResult", "WarpResult", "backproject", "estimate_fundamental", "fit_fundamental",
    "overlap_ratio", "project", "sample_bilinear", "sample_bilinear_reference",
    "sample_correspondences", "sampson_distance", "sampson_distance_reference", "sampson_map",
    "transfer_pixels", "warp_depth", "warp_depth_reference",
]
