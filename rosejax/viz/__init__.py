"""A run in rerun's viewer (optional extra: ``pip install "rosejax[viz]"``, i.e. rerun-sdk).

``python -m rosejax.run ... --viz rerun`` records RUN_DIR/run.rrd at the end of the run;
``python -m rosejax.viz RUN_DIR [--connect URL | --spawn]`` records or streams any run folder.
Open a recording with ``rerun RUN_DIR/run.rrd``.

What is logged (timeline ``frame``: the frame index; ``time``: seconds from the first frame):

- ``world``: the run's world frame, OpenCV axes (right, down, forward: ViewCoordinates RDF);
- ``world/trajectory`` the whole estimated path (static) and ``world/ground_truth`` the ground
  truth Sim(3)-aligned into the run's frame, when the folder has groundtruth.txt;
- ``world/camera``: the camera's pose (Transform3D, camera-to-world) and its frustum (Pinhole
  at the working size) at every frame; under it ``image`` (the input, where the run kept a
  preview), ``mask`` (motion mask, class 1 = moving) and ``render`` (the final map at keyframes);
- ``world/map/kf_<frame>``: the Gaussian centres each keyframe spawned, coloured, logged at that
  keyframe, so the map grows along the timeline (preview/anchor.npy; without it the whole map
  appears at frame 0 as ``world/map/all``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rosejax.errors import InputError

RRD_FILE = "run.rrd"
APP_ID = "rosejax"
#: point radius: this fraction of each Gaussian's mean scale (centres, not splats)
RADIUS_FRACTION = 0.5
MISSING = "rerun-sdk is not installed: pip install 'rosejax[viz]' (or pip install rerun-sdk)"


def require_rerun():
    """The rerun module, or a one-line InputError saying how to install it."""
    try:
        import rerun as rr
    except ImportError:
        raise InputError(MISSING) from None
    return rr


def gt_in_run_frame(run) -> np.ndarray | None:
    """(K, 3) GT positions mapped into the run's frame (inverse of the est -> GT Sim(3))."""
    if run.groundtruth is None:
        return None
    from rosejax.eval import compute_ate

    r = compute_ate(run.groundtruth, run.trajectory, align="sim3")
    return (run.groundtruth.positions - r.translation) @ r.rotation / r.scale


def map_groups(anchor: np.ndarray | None, n: int, keyframes: list[int]) -> list[tuple[int, str, np.ndarray]]:
    """[(frame, entity name, (m,) Gaussian rows)]: each keyframe's Gaussians, appearing at that
    keyframe; rows without a known keyframe appear at the first frame."""
    if anchor is None:
        return [(0, "all", np.arange(n))]
    kfs = sorted(set(int(k) for k in keyframes) | set(int(a) for a in np.unique(anchor) if a >= 0))
    groups = [(k, f"kf_{k:06d}", np.flatnonzero(anchor == k)) for k in kfs]
    orphans = np.flatnonzero(anchor < 0)
    if len(orphans):
        groups.insert(0, (0, "seed", orphans))
    return [g for g in groups if len(g[2])]


def _read_image(path: Path | None, size: tuple[int, int], gray: bool = False) -> np.ndarray | None:
    import cv2

    if path is None:
        return None
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
    if img is None:
        return None
    img = cv2.resize(img, size, interpolation=cv2.INTER_NEAREST if gray else cv2.INTER_AREA)
    return img if gray else img[..., ::-1]


def log_run(rec, run, working_size: tuple[int, int]) -> None:
    """Log the run folder ``run`` (:class:`rosejax.report.rundir.RunDir`) into ``rec``."""
    import rerun as rr

    from rosejax.io.ply import read_gaussians_ply

    cal = run.calibration.scaled(*working_size)
    traj = run.trajectory
    rec.log("world", rr.ViewCoordinates.RDF, static=True)
    rec.log("world/trajectory", rr.LineStrips3D([traj.positions], colors=[[230, 60, 50]]), static=True)
    gt = gt_in_run_frame(run)
    if gt is not None:
        rec.log("world/ground_truth", rr.LineStrips3D([gt], colors=[[40, 110, 220]]), static=True)
    rec.log("world/camera/mask", rr.AnnotationContext([(0, "static", (0, 0, 0, 0)), (1, "moving", (255, 40, 40, 150))]),
            static=True)
    kf_set = {k.index for k in run.keyframes}
    g = read_gaussians_ply(run.file("gaussians.ply")) if run.file("gaussians.ply").is_file() else None
    groups = map_groups(run.anchor(g.count), g.count, sorted(kf_set)) if g is not None else []
    by_frame: dict[int, list] = {}
    for frame, name, rows in groups:
        by_frame.setdefault(frame, []).append((name, rows))
    t0 = traj.timestamps[0]
    for row, c2w in zip(run.frames, traj.c2w):
        rec.set_time("frame", sequence=row.index)
        rec.set_time("time", duration=float(row.timestamp - t0))
        rec.log("world/camera", rr.Transform3D(translation=c2w[:3, 3], mat3x3=c2w[:3, :3]))
        rec.log("world/camera", rr.Pinhole(image_from_camera=cal.K, resolution=[cal.width, cal.height],
                                           camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.1))
        image = _read_image(run.preview_path("input", row.stem), working_size)
        if image is not None:
            rec.log("world/camera/image", rr.Image(image))
        mask = _read_image(run.mask_path(row.stem), working_size, gray=True)
        if mask is not None:
            rec.log("world/camera/mask", rr.SegmentationImage((mask > 127).astype(np.uint8)))
        if row.index in kf_set:
            render = _read_image(run.preview_path("render", row.stem), working_size)
            if render is not None:
                rec.log("world/camera/render", rr.Image(render))
            rec.log("world/keyframes", rr.Points3D(traj.positions[sorted(k for k in kf_set if k <= row.index)],
                                                   colors=[[40, 170, 60]], radii=-3.0))
        for name, rows in by_frame.get(row.index, []):
            radii = RADIUS_FRACTION * np.exp(np.asarray(g.log_scales)[rows]).mean(1)
            colors = (np.clip(np.asarray(g.colors)[rows], 0, 1) * 255).astype(np.uint8)
            rec.log(f"world/map/{name}", rr.Points3D(np.asarray(g.means)[rows], colors=colors, radii=radii))


def working_size(run) -> tuple[int, int]:
    """The size the previews were kept at (source.json), else the input size."""
    ws = run.source.get("working_size")
    return tuple(int(v) for v in ws) if ws else run.calibration.size


def record_run(run_dir: str | Path, rrd: str | Path | None = None, connect: str | None = None,
               spawn: bool = False) -> Path | None:
    """Record ``run_dir`` to ``rrd`` (default RUN_DIR/run.rrd), or stream it to a viewer at
    ``connect`` (a rerun+http:// URL) or a freshly spawned one. -> the .rrd path, or None."""
    rr = require_rerun()
    from rosejax.report.rundir import read_run_dir

    run = read_run_dir(run_dir)
    rec = rr.RecordingStream(APP_ID, recording_id=run.name)
    path = None
    if connect:
        rec.connect_grpc(connect)
    elif spawn:
        rec.spawn()
    else:
        path = Path(rrd) if rrd is not None else run.path / RRD_FILE
        rec.save(str(path))
    log_run(rec, run, working_size(run))
    rec.flush()
    rec.disconnect()
    return path
