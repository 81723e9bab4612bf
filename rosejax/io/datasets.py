"""Facts about the public datasets the paper evaluates: calibrations and the Bonn GT correction.

Calibrations are those of ``shared/reference/calibrations.md`` (gathered from the Wild-SLAM
dataset's per-sequence reference configs, Apache-2.0; TUM's values are TUM's published fr1 /
fr2 / fr3 calibrations). A reader uses them only when a sequence has no calibration file.

Bonn RGB-D Dynamic ground truth
-------------------------------
Bonn's ``groundtruth.txt`` holds the pose of the motion-capture markers in the mocap (ROS)
frame, not the camera's. The dataset's correction is::

    T_camera = T_ROS^-1 @ T_gt @ T_ROS @ T_M

``T_ROS`` swaps the ROS axes into the camera convention; ``T_M`` is the marker-to-sensor
calibration published with the dataset (its web page,
http://www.ipb.uni-bonn.de/data/rgbd-dynamic-dataset/, which the public loaders cite; that page
itself could not be read offline). The numbers below were checked against WildGS-SLAM's loader,
``src/utils/datasets.py`` ``TUM_RGBD.correct_gt_pose_bonn`` (copy in github.com/B-enguin/WildGS-SLAM,
commit 46a531386399312ae8218813d5726e2467857857), which computes ``T_ROS.T @ T @ T_ROS @ Tm``
(T_ROS is orthogonal, so ``T_ROS.T = T_ROS^-1``); the same four-decimal matrix appears in the
other public Bonn loaders and converters we found.

Caveat: the 3x3 block of T_M is not a rotation but about 1.0593 x a rotation (its singular
values are 1.05935, 1.05929, 1.05924; det = 1.18863 = 1.05929^3). The correction therefore moves
the camera centre exactly as published (the scale of the 3x3 block never touches a translation:
``t_cam = R_ROS^T (R_gt t_M' + t_gt)`` with ``t_M'`` the translation column of T_ROS @ T_M),
but it leaves a scaled rotation block. :func:`bonn_correct_pose` returns the matrix exactly as
the dataset's formula gives it; :func:`rigidify` replaces the 3x3 block by its nearest rotation
(polar decomposition) and reports the removed scale. The readers use the rigid form (a pose
must be rigid to render with) and record the scale in ``Sequence.notes`` and a warning, so that
nothing is rescaled silently: camera positions are never changed.
"""

from __future__ import annotations

import re

import numpy as np

from rosejax.io.calibration import Calibration
from rosejax.io.trajectory import nearest_rotation

# --- Bonn RGB-D Dynamic ---------------------------------------------------------------------

#: ROS-to-camera axis permutation of the Bonn correction (a reflection-free orthogonal matrix)
BONN_T_ROS = np.array([[-1.0, 0.0, 0.0, 0.0],
                       [0.0, 0.0, 1.0, 0.0],
                       [0.0, 1.0, 0.0, 0.0],
                       [0.0, 0.0, 0.0, 1.0]])
#: marker-to-sensor calibration T_m published with the Bonn dataset (see the module docstring
#: for where it comes from; its 3x3 block is ~1.0593 x a rotation, kept as published)
BONN_T_M = np.array([[1.0157, 0.1828, -0.2389, 0.0113],
                     [0.0009, -0.8431, -0.6413, -0.0098],
                     [-0.3009, 0.6147, -0.8085, 0.0111],
                     [0.0, 0.0, 0.0, 1.0]])

BONN_CALIBRATION = Calibration(542.822841, 542.57687, 315.59352, 237.756098, 640, 480,
                               (0.039903, -0.099343, -0.00073, -0.000144, 0.0))


def bonn_correct_pose(t_gt: np.ndarray) -> np.ndarray:
    """(..., 4, 4) Bonn GT marker poses -> (..., 4, 4) camera poses exactly as the dataset's
    formula T_ROS^-1 T T_ROS T_M gives them (3x3 block ~1.0593 x a rotation; see rigidify)."""
    t_ros_inv = BONN_T_ROS.T  # orthogonal: transpose == inverse, exactly
    return t_ros_inv @ np.asarray(t_gt, np.float64) @ BONN_T_ROS @ BONN_T_M


def rigidify(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 4, 4) affine poses -> (rigid poses with the nearest rotation block and the same
    translation, (...) mean singular value of the removed 3x3 scale)."""
    poses = np.array(poses, np.float64)
    rot, s = nearest_rotation(poses[..., :3, :3])
    poses[..., :3, :3] = rot
    return poses, s.mean(axis=-1)


# --- TUM RGB-D (TUM's published calibrations; fr3 images are already undistorted) -------------

TUM_CALIBRATIONS: dict[str, Calibration] = {
    "freiburg1": Calibration(517.3, 516.5, 318.6, 255.3, 640, 480,
                             (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "freiburg2": Calibration(520.9, 521.0, 325.1, 249.7, 640, 480,
                             (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "freiburg3": Calibration(535.4, 539.2, 320.1, 247.6, 640, 480),
}

# --- Wild-SLAM MoCap (1280x720, per-sequence focal lengths, one distortion) ------------------

_WILD_DIST = (-0.0550149604678154, 0.06560786068439484, -0.0005061274860054255,
              0.0004771310486830771, -0.021717390045523643)
_WILD_CX, _WILD_CY = 643.1209716796875, 365.55963134765625
_WILD_FOCALS = {
    "anymal1": (647.7445068359375, 646.9425659179688),
    "anymal2": (647.7445068359375, 646.9425659179688),
    "basketball": (647.2167358398438, 646.4154663085938),
    "crowd": (647.2167358398438, 646.4154663085938),
    "crowd_demo": (647.2167358398438, 646.4154663085938),
    "person_tracking": (647.5684814453125, 646.766845703125),
    "racket": (647.3926391601562, 646.5911254882812),
    "stones": (647.7445068359375, 646.9425659179688),
    "table_tracking1": (647.9204711914062, 647.1183471679688),
    "table_tracking2": (647.5684814453125, 646.766845703125),
    "umbrella": (647.7445068359375, 646.9425659179688),
}
WILD_SLAM_MOCAP_SIZE: tuple[int, int] = (1280, 720)
WILD_SLAM_MOCAP_CALIBRATIONS: dict[str, Calibration] = {
    name: Calibration(fx, fy, _WILD_CX, _WILD_CY, *WILD_SLAM_MOCAP_SIZE, _WILD_DIST)
    for name, (fx, fy) in _WILD_FOCALS.items()
}

_FREIBURG = re.compile(r"freiburg([123])")


def tum_group(text: str) -> str | None:
    """'freiburg1' / 'freiburg2' / 'freiburg3' if ``text`` (a folder name or a list-file header)
    names a TUM RGB-D recording, else None."""
    m = _FREIBURG.search(text.lower())
    return f"freiburg{m.group(1)}" if m else None


def is_bonn_name(text: str) -> bool:
    """Bonn sequences are distributed as ``rgbd_bonn_<name>`` (folder and bag name)."""
    return "rgbd_bonn" in text.lower()


def wild_slam_mocap_calibration(name: str) -> Calibration | None:
    """The calibration of the Wild-SLAM MoCap sequence called ``name`` (folder name), or None."""
    return WILD_SLAM_MOCAP_CALIBRATIONS.get(name.lower())
