"""3D reconstruction metrics with NICE-SLAM's protocol (Accuracy, Completion, Completion ratio).

- Points: a mesh (a file with faces) is sampled area-weighted with trimesh
  (``trimesh.sample.sample_surface``, default 200,000 points, seeded: GT with ``seed``, the
  reconstruction with ``seed + 1``); a point cloud is used whole. ``samples=0`` uses a mesh's
  vertices whole too. ``.npy`` files holding an (N, 3) array are point clouds.
- Culling (optional): GT points are kept when at least one camera of a trajectory (TUM file,
  camera-to-world, in the GT frame) sees them: in front (camera z > 0) and strictly inside the
  image, ``-0.5 < u < W - 0.5`` and ``-0.5 < v < H - 0.5`` (pixel centres at integer coordinates,
  so these are the image's outer edges). Pinhole only (distortion ignored), no occlusion test.
- Monocular runs: the reconstruction is first mapped by the Sim(3) of :func:`map_alignment`,
  fitted to the estimated camera POSES (positions and orientations) against GT's: scale as
  ``ate --align sim3`` (evo association + Umeyama), rotation from the orientations as well as
  the positions. Positions alone (the ATE's alignment) leave the rotation about the direction of
  travel to the noise when the path is nearly a line (a short clip, a camera sliding sideways);
  the ATE does not see that rotation, but the map, metres away from the path, is swung by it
  (the 12-frame Bonn stand-ins' maps were turned by 75 and 157 degrees). A metric (RGB-D) run:
  the same with scale 1 (``align_scale=False``, ``recon --metric``).
- accuracy = mean distance REC -> nearest GT point, completion = mean GT -> nearest REC point
  (both reported in cm), completion ratio = % of GT points whose distance to REC is strictly
  below ``threshold`` (default 0.05 m). Nearest neighbours: scipy's cKDTree.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from rosejax.errors import InputError
from rosejax.eval.ate import align_trajectory
from rosejax.io.calibration import Calibration
from rosejax.io.trajectory import Trajectory

#: NICE-SLAM samples 200,000 points from each mesh
DEFAULT_SAMPLES: int = 200_000
#: NICE-SLAM's completion-ratio threshold (m)
DEFAULT_THRESHOLD: float = 0.05
DEFAULT_SEED: int = 0
M_TO_CM: float = 100.0
#: points projected per chunk when culling (bounds memory at ~N_chunk x 3 floats per camera)
CULL_CHUNK: int = 1 << 18


def load_points(path: str | os.PathLike, samples: int = DEFAULT_SAMPLES,
                seed: int = DEFAULT_SEED) -> np.ndarray:
    """A mesh or point-cloud file -> (N, 3) float64 points (see the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found (expected a mesh or point cloud)")
    if samples < 0:
        raise InputError(f"samples: expected >= 0, got {samples}")
    if path.suffix.lower() == ".npy":
        try:
            pts = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise InputError(f"{path}: cannot read .npy ({err})") from None
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError(f"{path}: expected an (N, 3) array, got shape {pts.shape}")
        return _finite(path, np.asarray(pts, np.float64))
    import trimesh  # heavy import, only for geometry files

    try:
        geom = trimesh.load(str(path), process=False)
    except Exception as err:  # trimesh raises many types for unreadable files
        raise InputError(f"{path}: cannot read geometry ({err.__class__.__name__}: {err})") from None
    if isinstance(geom, trimesh.Scene):
        parts = list(geom.dump())  # every geometry in world coordinates (transforms applied)
        meshes = [g for g in parts if isinstance(g, trimesh.Trimesh) and len(g.faces)]
        if meshes:
            geom = trimesh.util.concatenate(meshes)
        else:
            verts = [np.asarray(g.vertices) for g in parts if hasattr(g, "vertices")]
            geom = trimesh.PointCloud(np.concatenate(verts) if verts else np.zeros((0, 3)))
    if isinstance(geom, trimesh.Trimesh) and len(geom.faces) and samples > 0:
        if not geom.area > 0:
            raise InputError(f"{path}: mesh has zero surface area (cannot sample it)")
        pts, _ = trimesh.sample.sample_surface(geom, samples, seed=seed)
    else:
        pts = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))))
    return _finite(path, np.asarray(pts, np.float64))


def _finite(path: Path, pts: np.ndarray) -> np.ndarray:
    if pts.shape[0] == 0:
        raise InputError(f"{path}: no points (expected a non-empty mesh or point cloud)")
    if not np.all(np.isfinite(pts)):
        raise InputError(f"{path}: has NaN or inf coordinates")
    return pts


def visible_mask(points: np.ndarray, c2w: np.ndarray, calib: Calibration) -> np.ndarray:
    """(N,) bool: points (N, 3) seen by at least one of the cameras c2w (M, 4, 4): camera
    z > 0 and strictly inside the image (-0.5 < u < W - 0.5, -0.5 < v < H - 0.5)."""
    pts = np.asarray(points, np.float64)
    seen = np.zeros(pts.shape[0], bool)
    w2c_r = np.swapaxes(c2w[:, :3, :3], 1, 2)  # (M, 3, 3) R^T
    w2c_t = -np.einsum("mij,mj->mi", w2c_r, c2w[:, :3, 3])  # (M, 3)
    u_max, v_max = calib.width - 0.5, calib.height - 0.5
    for start in range(0, pts.shape[0], CULL_CHUNK):
        chunk = pts[start:start + CULL_CHUNK]
        vis = np.zeros(chunk.shape[0], bool)
        for r, t in zip(w2c_r, w2c_t):
            todo = ~vis
            if not todo.any():
                break
            pc = chunk[todo] @ r.T + t  # (n, 3) camera coordinates
            z = pc[:, 2]
            front = z > 0
            zs = np.where(front, z, 1.0)
            u = calib.fx * pc[:, 0] / zs + calib.cx
            v = calib.fy * pc[:, 1] / zs + calib.cy
            inside = front & (u > -0.5) & (u < u_max) & (v > -0.5) & (v < v_max)
            idx = np.nonzero(todo)[0]
            vis[idx[inside]] = True
        seen[start:start + CULL_CHUNK] = vis
    return seen


def scene_depth(gt_points: np.ndarray, trajectory: Trajectory) -> float:
    """The scene's depth (m): the median distance of the GT points to the mean camera centre."""
    centre = np.asarray(trajectory.positions, np.float64).mean(axis=0)
    return float(np.median(np.linalg.norm(np.asarray(gt_points, np.float64) - centre, axis=1)))


def map_alignment(gt: Trajectory, est: Trajectory, depth_m: float, *, max_diff: float | None = None,
                  with_scale: bool = True) -> tuple[np.ndarray, np.ndarray, float]:
    """The Sim(3) (R (3, 3), t (3,), s) taking the estimate's frame (trajectory and map) onto
    GT's: p_gt = s R p_est + t, for the poses matched by evo's association.

    s is the ATE's (evo's Umeyama with scale on the positions); 1 with ``with_scale=False``
    (a metric estimate: RGB-D, whose map has the sensor's scale; a 12-frame path fits its
    scale to the tracking's lag, 1.26 on the synthetic walker). R minimises, for that s,
    ``sum_i ||y_i - s R x_i - t||^2 + depth_m^2 sum_i ||R_gt_i - R R_est_i||_F^2`` over the matched
    camera centres x_i -> y_i and orientations R_est_i -> R_gt_i (closed form: the SVD of
    ``s sum_i y~_i x~_i^T + depth_m^2 sum_i R_gt_i R_est_i^T``, y~, x~ centred): an orientation
    error of theta moves the map points at the scene's depth by about theta * depth_m, so both
    terms are in metres at the map. t = mean(y) - s R mean(x). Every camera's orientation fixes
    R, whatever the path's shape; a pose set that is exactly a Sim(3) of GT gives it exactly."""
    if not (np.isfinite(depth_m) and depth_m > 0):
        raise InputError(f"map alignment: expected a scene depth > 0 m, got {depth_m}")
    _, _, s, gi, ei = align_trajectory(gt, est, align="sim3" if with_scale else "se3", max_diff=max_diff)
    x, y = est.positions[ei], gt.positions[gi]
    xm, ym = x.mean(axis=0), y.mean(axis=0)
    m = s * (y - ym).T @ (x - xm) + depth_m ** 2 * np.einsum("nij,nkj->ik", gt.c2w[gi, :3, :3],
                                                              est.c2w[ei, :3, :3])
    u, _, vt = np.linalg.svd(m)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt)) or 1.0])  # a rotation, not a reflection
    r = u @ d @ vt
    return r, ym - s * r @ xm, float(s)


@dataclass(frozen=True)
class ReconResult:
    accuracy_cm: float
    completion_cm: float
    completion_ratio_pct: float
    threshold_m: float
    n_gt: int
    n_rec: int
    #: the Sim(3) (R, t, s) the reconstruction was mapped by, or None
    sim3: tuple | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict:
        out = {"accuracy_cm": self.accuracy_cm, "completion_cm": self.completion_cm,
               "completion_ratio_pct": self.completion_ratio_pct, "threshold_m": self.threshold_m,
               "n_gt_points": self.n_gt, "n_rec_points": self.n_rec}
        if self.sim3 is not None:
            out["sim3_scale"] = float(self.sim3[2])
        return out


def recon_metrics(gt_points: np.ndarray, rec_points: np.ndarray,
                  threshold: float = DEFAULT_THRESHOLD) -> ReconResult:
    """NICE-SLAM's accuracy / completion (cm) and completion ratio (%) of (N, 3) REC points
    against (M, 3) GT points."""
    gt = np.asarray(gt_points, np.float64)
    rec = np.asarray(rec_points, np.float64)
    if gt.shape[0] == 0 or rec.shape[0] == 0:
        raise InputError(f"reconstruction metrics need points on both sides (got {gt.shape[0]} GT, "
                         f"{rec.shape[0]} reconstructed)")
    if not threshold > 0:
        raise InputError(f"threshold: expected > 0 m, got {threshold}")
    d_rec_to_gt, _ = cKDTree(gt).query(rec, workers=-1)  # (N,)
    d_gt_to_rec, _ = cKDTree(rec).query(gt, workers=-1)  # (M,)
    return ReconResult(accuracy_cm=float(np.mean(d_rec_to_gt) * M_TO_CM),
                       completion_cm=float(np.mean(d_gt_to_rec) * M_TO_CM),
                       completion_ratio_pct=float(np.mean(d_gt_to_rec < threshold) * 100.0),
                       threshold_m=float(threshold), n_gt=int(gt.shape[0]), n_rec=int(rec.shape[0]))


def evaluate_reconstruction(gt_path, rec_path, *, samples: int = DEFAULT_SAMPLES,
                            seed: int = DEFAULT_SEED, threshold: float = DEFAULT_THRESHOLD,
                            cull_trajectory: Trajectory | None = None,
                            intrinsics: Calibration | None = None,
                            align_sim3: tuple[np.ndarray, np.ndarray, float] | None = None,
                            align_poses: tuple[Trajectory, Trajectory] | None = None,
                            align_scale: bool = True, max_diff: float | None = None) -> ReconResult:
    """Full protocol: load / sample both, cull GT by ``cull_trajectory`` + ``intrinsics``,
    map REC by ``align_sim3`` = (R, t, s), or by :func:`map_alignment` of ``align_poses`` =
    (GT trajectory, estimated trajectory) at the culled GT's :func:`scene_depth` (scale 1 with
    ``align_scale=False``: metric runs), then :func:`recon_metrics`."""
    if (cull_trajectory is None) != (intrinsics is None):
        raise InputError("culling needs both a trajectory and intrinsics")
    if align_sim3 is not None and align_poses is not None:
        raise InputError("give align_sim3 or align_poses, not both")
    gt = load_points(gt_path, samples, seed)
    rec = load_points(rec_path, samples, seed + 1)
    if cull_trajectory is not None:
        keep = visible_mask(gt, cull_trajectory.c2w, intrinsics)
        if not keep.any():
            raise InputError(f"{gt_path}: no GT point is inside any camera of the culling "
                             f"trajectory (expected the trajectory and intrinsics of this scene)")
        gt = gt[keep]
    if align_poses is not None:
        gt_traj, est_traj = align_poses
        align_sim3 = map_alignment(gt_traj, est_traj, scene_depth(gt, gt_traj), max_diff=max_diff,
                                   with_scale=align_scale)
    if align_sim3 is not None:
        r, t, s = align_sim3
        rec = s * rec @ np.asarray(r).T + np.asarray(t)
    return replace(recon_metrics(gt, rec, threshold), sim3=align_sim3)
