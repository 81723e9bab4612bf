"""Geometric front end: dense flow, epipolar geometry, depth warping, two-view initialisation.

- :mod:`rosejax.geometry.flow` (host, OpenCV): DIS optical flow with a forward-backward check.
- :mod:`rosejax.geometry.epipolar`: RANSAC fundamental matrices from flow (host, OpenCV USAC) and
  the Sampson distance of correspondences / flow fields to F (pure JAX, paper Eq. 6).
- :mod:`rosejax.geometry.warp` (pure JAX): depth-based warping between views (paper Eq. 5), the
  view overlap ratio of Eq. 4 and bilinear sampling at warped coordinates.
- :mod:`rosejax.geometry.twoview`: focal self-calibration from many frame pairs (Mendonca-Cipolla
  start, multi-view bundle adjustment), relative pose, dense triangulation into a pseudo-depth D~
  with confidence W (replaces CUT3R / PromptDA, which are not available offline).
"""

from rosejax.geometry.epipolar import (FundamentalResult, estimate_fundamental, fit_fundamental,
                                       sample_correspondences, sampson_distance,
                                       sampson_distance_reference, sampson_map)
from rosejax.geometry.flow import FlowResult, dense_flow, fb_error, flow_with_check, make_dis
from rosejax.geometry.twoview import (BundleResult, FocalEstimate, PairGeometry, Star,
                                      TwoViewResult, auto_pairs, build_stars,
                                      bundle_adjust_stars, depth_confidence, essential_cost,
                                      estimate_focal, focal_from_fundamentals, focal_from_stars,
                                      fundamental_from_pose, initialize_from_video,
                                      initialize_two_view, intrinsics, pair_geometry,
                                      pair_observations, principal_point, refine_pose,
                                      relative_pose, select_second_frame, triangulate_flow,
                                      triangulate_inverse_flow, triangulate_inverse_flow_reference)
from rosejax.geometry.warp import (WarpResult, backproject, overlap_ratio, project,
                                   sample_bilinear, sample_bilinear_reference, transfer_pixels,
                                   warp_depth, warp_depth_reference)

__all__ = [
    "BundleResult", "FlowResult", "FocalEstimate", "FundamentalResult", "PairGeometry", "Star",
    "TwoViewResult", "WarpResult", "auto_pairs", "backproject", "build_stars",
    "bundle_adjust_stars", "dense_flow", "depth_confidence", "essential_cost", "estimate_focal",
    "estimate_fundamental", "fb_error", "fit_fundamental", "flow_with_check",
    "focal_from_fundamentals", "focal_from_stars", "fundamental_from_pose",
    "initialize_from_video", "initialize_two_view", "intrinsics", "make_dis", "overlap_ratio",
    "pair_geometry", "pair_observations", "principal_point", "project", "refine_pose",
    "relative_pose", "sample_bilinear", "sample_bilinear_reference", "sample_correspondences",
    "sampson_distance", "sampson_distance_reference",
    "sampson_map", "select_second_frame", "transfer_pixels", "triangulate_flow",
    "triangulate_inverse_flow", "triangulate_inverse_flow_reference", "warp_depth",
    "warp_depth_reference",
]
