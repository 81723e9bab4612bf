"""Dataset readers, calibration files, and TUM trajectories (numpy / OpenCV only).

- :func:`open_sequence` reads TUM RGB-D, Bonn RGB-D Dynamic, Wild-SLAM MoCap, image folders
  and videos into a lazily decoded :class:`Sequence` of :class:`Frame` (reader behaviour:
  :mod:`rosejax.io.sequence`).
- :func:`read_calibration` reads ``calibration.txt`` (``key value``) and ``intrinsics.json``
  (format: :mod:`rosejax.io.calibration`).
- :func:`read_tum_trajectory` / :func:`write_tum_trajectory` read and atomically write
  ``timestamp tx ty tz qx qy qz qw`` camera-to-world files; quaternion and pose helpers use
  (w, x, y, z) order (:mod:`rosejax.io.trajectory`).
- Dataset facts (published calibrations, the Bonn GT correction and where its T_m comes from):
  :mod:`rosejax.io.datasets`.
"""

from rosejax.io.calibration import (Calibration, read_calibration,
                                    read_calibration_with_depth_scale, write_calibration_json)
from rosejax.io.datasets import (BONN_CALIBRATION, BONN_T_M, BONN_T_ROS, bonn_correct_pose,
                                 rigidify)
from rosejax.io.images import read_depth, read_mask, read_rgb
from rosejax.io.sequence import (DEFAULT_FPS, DEFAULT_MAX_DIFF, FORMATS, Frame, Sequence,
                                 associate_nearest, detect_format, looks_like_indices,
                                 open_sequence)
from rosejax.io.trajectory import (Trajectory, invert_rigid, nearest_rotation, pose_from_tq,
                                   quat_normalize, quat_to_rotmat, quat_wxyz_to_xyzw,
                                   quat_xyzw_to_wxyz, read_tum_trajectory, rotmat_to_quat,
                                   tq_from_pose, write_tum_trajectory)

__all__ = [
    "BONN_CALIBRATION", "BONN_T_M", "BONN_T_ROS", "Calibration", "DEFAULT_FPS",
    "DEFAULT_MAX_DIFF", "FORMATS", "Frame", "Sequence", "Trajectory", "associate_nearest",
    "bonn_correct_pose", "detect_format", "invert_rigid", "looks_like_indices",
    "nearest_rotation", "open_sequence", "pose_from_tq", "quat_normalize", "quat_to_rotmat",
    "quat_wxyz_to_xyzw", "quat_xyzw_to_wxyz", "read_calibration",
    "read_calibration_with_depth_scale", "read_depth", "read_mask", "read_rgb",
    "read_tum_trajectory", "rigidify", "rotmat_to_quat", "tq_from_pose", "write_calibration_json",
    "write_tum_trajectory",
]
