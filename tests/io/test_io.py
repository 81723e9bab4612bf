"""Readers, calibration files and TUM trajectories (rosejax.io)."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from rosejax.errors import InputError
from rosejax.io import (BONN_CALIBRATION, BONN_T_M, BONN_T_ROS, Calibration, Trajectory,
                        associate_nearest, bonn_correct_pose, detect_format, looks_like_indices,
                        open_sequence, pose_from_tq, quat_normalize, quat_to_rotmat, quat_wxyz_to_xyzw,
                        quat_xyzw_to_wxyz, read_calibration, read_calibration_with_depth_scale,
                        read_tum_trajectory, rigidify, rotmat_to_quat, tq_from_pose,
                        write_calibration_json, write_tum_trajectory)
from rosejax.io.datasets import TUM_CALIBRATIONS, WILD_SLAM_MOCAP_CALIBRATIONS

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT.parent / "shared" / "data"
TEDDY = DATA / "tum_fr3_teddy"
WALKER = DATA / "teddy_walker_dev"
M3DGR = DATA / "m3dgr_dynamic_person"
needs_data = pytest.mark.skipif(not TEDDY.is_dir(), reason="shared/data not available")


def _rng_rotations(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _write_png(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), image)


def _run_cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rosejax.io", *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT)


# --- quaternions and poses -------------------------------------------------------------------


def test_quaternion_order_and_known_rotation():
    theta = 0.7
    q_xyzw = np.array([0.0, 0.0, np.sin(theta / 2), np.cos(theta / 2)])  # about +z, TUM order
    q = quat_xyzw_to_wxyz(q_xyzw)
    assert np.allclose(q, [np.cos(theta / 2), 0, 0, np.sin(theta / 2)])
    assert np.allclose(quat_wxyz_to_xyzw(q), q_xyzw)
    c, s = np.cos(theta), np.sin(theta)
    assert np.allclose(quat_to_rotmat(q), [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-15)


def test_rotmat_quat_round_trip_all_branches():
    rng = np.random.default_rng(0)
    q = _rng_rotations(rng, 500)
    # include rotations by ~pi about each axis (Shepperd pivots x, y, z) and the identity
    q = np.concatenate([q, [[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [1, 0, 0, 0],
                            [1e-9, 1, 1e-9, 0]]])
    r = quat_to_rotmat(q)
    q2 = rotmat_to_quat(r)
    assert np.all(q2[:, 0] >= 0)
    assert np.allclose(np.abs(np.sum(q2 * quat_normalize(q), 1)), 1, atol=1e-12)  # same up to sign
    assert np.allclose(quat_to_rotmat(q2), r, atol=1e-12)
    t, qq = tq_from_pose(pose_from_tq(rng.normal(size=(500, 3)), q[:500]))
    assert np.allclose(quat_to_rotmat(qq), r[:500], atol=1e-12)


# --- TUM trajectories ------------------------------------------------------------------------


def test_trajectory_write_read_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    ts = 1341841873.0 + np.cumsum(rng.uniform(0.01, 0.05, 50))
    poses = pose_from_tq(rng.normal(size=(50, 3)), _rng_rotations(rng, 50))
    out = tmp_path / "traj.txt"
    out.write_text("old content\n")
    write_tum_trajectory(out, Trajectory(ts, poses))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["traj.txt"]  # no temp file left
    text = out.read_text().splitlines()
    assert text[0] == "# timestamp tx ty tz qx qy qz qw" and len(text) == 51
    back = read_tum_trajectory(out)
    assert np.allclose(back.timestamps, ts, atol=1e-8, rtol=0)
    assert np.allclose(back.c2w, poses, atol=1e-8)
    # the file's quaternion is (x, y, z, w)
    qx, qy, qz, qw = map(float, text[1].split()[4:8])
    assert np.allclose(quat_to_rotmat([qw, qx, qy, qz]), poses[0, :3, :3], atol=1e-8)


def test_trajectory_writer_rejects_non_rigid(tmp_path):
    pose = np.eye(4)
    pose[:3, :3] *= 1.0593  # e.g. raw Bonn GT
    with pytest.raises(InputError, match="not a rotation"):
        write_tum_trajectory(tmp_path / "t.txt", Trajectory([0.0], pose[None]))
    assert not (tmp_path / "t.txt").exists()


@pytest.mark.parametrize("line, expected", [
    ("1.0 0 0 0 0 0 0", r"bad\.txt:3: expected 8 columns.*got 7"),
    ("1.0 0 0 nan 0 0 0 1", r"bad\.txt:3: expected finite numbers"),
    ("1.0 0 0 0 0 0 0 0", r"bad\.txt:3: expected a non-zero quaternion"),
    ("1.0 0 0 x 0 0 0 1", r"bad\.txt:3: expected 8 numbers"),
])
def test_trajectory_reader_errors_name_file_and_line(tmp_path, line, expected):
    p = tmp_path / "bad.txt"
    p.write_text(f"# header\n0.5 0 0 0 0 0 0 1\n{line}\n")
    with pytest.raises(InputError, match=expected):
        read_tum_trajectory(p)


def test_trajectory_reader_empty_and_missing(tmp_path):
    (tmp_path / "e.txt").write_text("# only comments\n\n")
    with pytest.raises(InputError, match="found no data lines"):
        read_tum_trajectory(tmp_path / "e.txt")
    with pytest.raises(InputError, match="file not found"):
        read_tum_trajectory(tmp_path / "missing.txt")


# --- calibration files -----------------------------------------------------------------------


@needs_data
def test_calibration_text_file():
    calib, scale = read_calibration_with_depth_scale(TEDDY / "calibration.txt")
    assert calib == Calibration(535.4, 539.2, 320.1, 247.6, 640, 480)
    assert scale == 5000.0 and not calib.has_distortion


def test_calibration_json_round_trip_and_scaling(tmp_path):
    c = Calibration(500.0, 510.0, 319.5, 239.5, 640, 480, (0.1, -0.2, 0.001, 0.002, 0.05))
    write_calibration_json(tmp_path / "intrinsics.json", c)
    assert read_calibration(tmp_path / "intrinsics.json") == c
    (tmp_path / "plain.json").write_text(json.dumps({"fx": 500, "fy": 510, "cx": 319.5,
                                                     "cy": 239.5, "width": 640, "height": 480}))
    assert read_calibration(tmp_path / "plain.json") == c.without_distortion()
    half = c.scaled(320, 240)
    # pixel centres at integer coordinates: the centre of the image stays the centre
    assert (half.fx, half.fy, half.cx, half.cy) == (250.0, 255.0, 159.5, 119.5)
    assert half.dist == c.dist


@pytest.mark.parametrize("text, expected", [
    ("width 640\nheight 480\nfx 500 fy 500\ncx 320\nfocal 3\n", r"c\.txt:5: unknown key 'focal'"),
    ("width 640 height\n", r"c\.txt:1: expected 'key value' pairs"),
    ("width 640\nheight 480\nfx abc\n", r"c\.txt:3: expected a number for 'fx'"),
    ("width 640\nheight 480\nfx 500\nfx 501\n", r"c\.txt:4: key 'fx' given twice"),
    ("width 640\nheight 480\nfx 500\n", r"c\.txt: expected keys fy cx cy"),
    ("width 640.5\nheight 480\nfx 5 fy 5 cx 1 cy 1\n", r"c\.txt:1: expected 'width' to be a positive"),
    ("width 640\nheight 480\nfx -5 fy 5 cx 1 cy 1\n", r"c\.txt:3: expected 'fx' > 0"),
])
def test_calibration_errors(tmp_path, text, expected):
    (tmp_path / "c.txt").write_text(text)
    with pytest.raises(InputError, match=expected):
        read_calibration(tmp_path / "c.txt")


# --- association -----------------------------------------------------------------------------


def test_associate_nearest_ties_boundary_unsorted():
    k = 1 / 64  # dyadic: exact ties and exact boundaries
    ref = np.array([4, 0, 2, 8]) * k  # unsorted on purpose
    q = np.array([1, 3, 6, 11, 13]) * k
    # 1: tie 0/2 -> earlier (0, row 1); 3: tie 2/4 -> 2 (row 2); 6: tie 4/8 at 2k -> 4 (row 0);
    # 11: nearest 8 at 3k (== max_diff, inclusive) -> row 3; 13: 5k away -> none
    assert associate_nearest(q, ref, 3 * k).tolist() == [1, 2, 0, 3, -1]
    assert associate_nearest(q, ref, 2 * k).tolist() == [1, 2, 0, -1, -1]
    assert associate_nearest(q, np.zeros(0), 1.0).tolist() == [-1] * 5


def test_looks_like_indices():
    assert looks_like_indices(np.arange(240.0))
    assert not looks_like_indices(np.array([1341841873.27, 1341841873.30]))
    assert not looks_like_indices(np.array([0.0, 0.5]))


# --- real data -------------------------------------------------------------------------------


@needs_data
def test_teddy_sequence_statistics_and_frames():
    seq = open_sequence(TEDDY)
    assert (seq.format, len(seq), seq.n_depth, seq.n_gt) == ("tum", 200, 193, 196)
    assert seq.size == (640, 480) and seq.calibration.fx == 535.4 and seq.distortion is None
    assert seq.timestamps_from == "file" and seq.stems[0] == "1341841873.273798"
    # depth association agrees with the dataset's own associations.txt (193 pairs within 20 ms)
    pairs = [ln.split() for ln in (TEDDY / "associations.txt").read_text().splitlines()
             if ln.strip() and not ln.startswith("#")]
    assert len(pairs) == 193
    depth_names = [ln.split()[1] for ln in (TEDDY / "depth.txt").read_text().splitlines()
                   if ln.strip() and not ln.startswith("#")]
    ours = {seq.stems[i]: Path(depth_names[k]).stem for i, k in enumerate(seq.depth_index) if k >= 0}
    assert ours == {Path(p[1]).stem: Path(p[3]).stem for p in pairs}
    # GT starts 0.14 s after frame 0: the first frames have none
    assert seq.gt_index[0] == -1 and seq[0].gt_c2w is None
    f = seq[10]
    assert f.rgb.shape == (480, 640, 3) and f.rgb.dtype == np.uint8
    raw = cv2.imread(str(TEDDY / "depth" / f"{Path(depth_names[seq.depth_index[10]]).stem}.png"),
                     cv2.IMREAD_UNCHANGED)
    assert f.depth.dtype == np.float32 and np.array_equal(f.depth, raw.astype(np.float32) / 5000)
    gt = read_tum_trajectory(TEDDY / "groundtruth.txt")
    k = int(np.argmin(np.abs(gt.timestamps - f.timestamp)))
    assert abs(gt.timestamps[k] - f.timestamp) <= 0.02 and np.array_equal(f.gt_c2w, gt.c2w[k])
    traj = seq.gt_trajectory()
    assert len(traj) == 196 and np.array_equal(traj.timestamps, seq.timestamps[seq.gt_index >= 0])


@needs_data
def test_teddy_working_resolution():
    from rosejax.core.types import Camera

    seq = open_sequence(TEDDY, size=(320, 240))
    cam = Camera(535.4, 539.2, 320.1, 247.6, 640, 480).scaled(320, 240)
    c = seq.calibration
    assert (c.width, c.height) == (320, 240)
    assert np.allclose([c.fx, c.fy, c.cx, c.cy], [float(cam.fx), float(cam.fy), float(cam.cx),
                                                  float(cam.cy)], rtol=1e-6)
    assert np.isclose(c.cx, (320.1 + 0.5) * 0.5 - 0.5)
    f = seq[10]
    assert f.rgb.shape == (240, 320, 3) and f.depth.shape == (240, 320)
    full = open_sequence(TEDDY)[10].depth
    assert set(np.unique(f.depth)) <= set(np.unique(full))  # nearest: no invented depths


@needs_data
def test_teddy_walker_gt_masks():
    seq = open_sequence(WALKER)
    assert (len(seq), seq.n_depth, seq.n_gt, seq.n_gt_masks) == (188, 188, 188, 188)
    f = seq[60]
    raw = cv2.imread(str(WALKER / "masks" / f"{f.stem}.png"), cv2.IMREAD_GRAYSCALE)
    assert f.gt_mask.dtype == bool and np.array_equal(f.gt_mask, raw > 127) and f.gt_mask.any()


@needs_data
def test_m3dgr_index_timestamps():
    seq = open_sequence(M3DGR)
    assert len(seq) == 240 and seq.timestamps_from == "index/fps" and seq.fps == 30.0
    assert np.allclose(seq.timestamps[:3], [0, 1 / 30, 2 / 30]) and seq.stems[1] == "frame0001"
    assert any("frame indices" in n for n in seq.notes)
    assert np.isclose(open_sequence(M3DGR, fps=15).timestamps[3], 0.2)
    raw = open_sequence(M3DGR, index_timestamps=False)
    assert raw.timestamps_from == "file" and raw.timestamps[3] == 3.0
    assert (seq.n_depth, seq.n_gt, seq.calibration.fx) == (0, 0, 607.79772949218)


# --- synthetic datasets ----------------------------------------------------------------------


def _pattern(w, h, seed=0):
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (h // 8, w // 8, 3), dtype=np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def _tum_folder(root: Path, name: str, w: int, h: int, n: int = 2, gt_lines=None,
                depth=True, header="") -> Path:
    seq = root / name
    (seq / "rgb").mkdir(parents=True)
    rgb_lines, depth_lines = [header or "# color images"], ["# depth"]
    for i in range(n):
        t = 100.0 + i / 30
        _write_png(seq / "rgb" / f"{t:.6f}.png", _pattern(w, h, i))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        if depth:
            d = np.full((h, w), 5000 + 100 * i, np.uint16)
            _write_png(seq / "depth" / f"{t:.6f}.png", d)
            depth_lines.append(f"{t + 0.001:.6f} depth/{t:.6f}.png")
    (seq / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    if depth:
        (seq / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    if gt_lines is not None:
        (seq / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    return seq


def test_bonn_correction_matrix_facts():
    # T_ROS is orthogonal; identity GT maps to T_M itself; T_M's block is ~1.0593 x a rotation
    assert np.array_equal(BONN_T_ROS.T @ BONN_T_ROS, np.eye(4))
    assert np.allclose(bonn_correct_pose(np.eye(4)), BONN_T_ROS.T @ BONN_T_ROS @ BONN_T_M)
    s = np.linalg.svd(BONN_T_M[:3, :3])[1]
    assert np.allclose(s, 1.0593, atol=2e-4)
    rigid, scale = rigidify(BONN_T_M)
    assert np.isclose(scale, 1.0593, atol=1e-4)
    assert np.allclose(rigid[:3, :3].T @ rigid[:3, :3], np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(rigid[:3, :3]), 1.0)
    assert np.array_equal(rigid[:3, 3], BONN_T_M[:3, 3])


def test_bonn_sequence(tmp_path):
    rng = np.random.default_rng(3)
    q = _rng_rotations(rng, 2)  # (w, x, y, z)
    t = rng.normal(size=(2, 3))
    gt_lines = ["# timestamp tx ty tz qx qy qz qw"] + [
        " ".join(f"{v:.9f}" for v in (100.0 + i / 30, *t[i], *quat_wxyz_to_xyzw(q[i])))
        for i in range(2)]
    seq_dir = _tum_folder(tmp_path, "rgbd_bonn_balloon", 640, 480, gt_lines=gt_lines)
    assert detect_format(seq_dir) == "bonn"
    with pytest.warns(UserWarning, match=r"1\.059\d x a rotation"):
        seq = open_sequence(seq_dir, calibration="published")
    assert seq.format == "bonn" and seq.distortion == BONN_CALIBRATION.dist
    assert seq.calibration == BONN_CALIBRATION.without_distortion()
    raw_pose = read_tum_trajectory(seq_dir / "groundtruth.txt").c2w[1]
    published = BONN_T_ROS.T @ raw_pose @ BONN_T_ROS @ BONN_T_M
    g = seq.gt_pose(1)
    assert np.allclose(g[:3, 3], published[:3, 3], atol=1e-12)  # positions exactly as published
    assert np.allclose(g[:3, :3].T @ g[:3, :3], np.eye(3), atol=1e-12)
    assert np.allclose(g[:3, :3] * 1.0593, published[:3, :3], atol=2e-3)
    # frames are undistorted onto the same K
    img = cv2.cvtColor(cv2.imread(str(seq_dir / "rgb" / f"{seq.stems[0]}.png")), cv2.COLOR_BGR2RGB)
    ref = cv2.undistort(img, BONN_CALIBRATION.K, np.array(BONN_CALIBRATION.dist))
    ours = seq[0].rgb
    assert not np.array_equal(ours, img)
    inner = (slice(20, -20), slice(20, -20))
    assert np.abs(ours[inner].astype(int) - ref[inner].astype(int)).max() <= 1
    # undistort=False keeps the raw frames and the distorted calibration
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        raw_seq = open_sequence(seq_dir, undistort=False, calibration="published")
    assert np.array_equal(raw_seq[0].rgb, img) and raw_seq.calibration == BONN_CALIBRATION


def test_wild_slam_mocap_detection_and_resize(tmp_path):
    seq_dir = _tum_folder(tmp_path, "ANYmal1", 1280, 720, n=1, depth=False)
    seq = open_sequence(seq_dir, size=(640, 360), calibration="published")
    known = WILD_SLAM_MOCAP_CALIBRATIONS["anymal1"]
    assert seq.format == "wild_slam_mocap" and seq.distortion == known.dist
    assert seq.native_size == (1280, 720) and seq[0].rgb.shape == (360, 640, 3)
    c = seq.calibration
    assert np.isclose(c.fx, known.fx / 2) and np.isclose(c.cx, (known.cx + 0.5) / 2 - 0.5)
    assert not c.has_distortion


def test_tum_known_calibration_from_name(tmp_path):
    seq_dir = _tum_folder(tmp_path, "rgbd_dataset_freiburg1_desk", 640, 480, n=1)
    # without a calibration file the sequence is uncalibrated unless published values are asked for
    assert open_sequence(seq_dir).calibration is None
    seq = open_sequence(seq_dir, calibration="published")
    assert seq.native_calibration == TUM_CALIBRATIONS["freiburg1"] and seq.distortion is not None
    assert open_sequence(seq_dir, calibration=None).calibration is None


def test_image_folder_natural_order_fps_and_masks(tmp_path):
    for i, name in enumerate(["frame10", "frame2", "frame1"]):
        _write_png(tmp_path / f"{name}.png", np.full((24, 32, 3), 40 * i, np.uint8))
    m = np.zeros((24, 32), np.uint8)
    m[5:10, 5:10] = 255
    _write_png(tmp_path / "masks" / "frame2.png", m)
    seq = open_sequence(tmp_path, fps=10)
    assert seq.format == "images" and seq.stems == ["frame1", "frame2", "frame10"]
    assert np.allclose(seq.timestamps, [0.0, 0.1, 0.2]) and seq.calibration is None
    frames = list(seq)
    assert frames[0].rgb[0, 0, 0] == 80 and frames[2].rgb[0, 0, 0] == 0
    assert frames[1].gt_mask.sum() == 25 and frames[0].gt_mask is None
    assert frames[1].depth is None and frames[1].gt_c2w is None
    assert seq[-1].stem == "frame10"
    with pytest.raises(IndexError):
        seq[3]


def test_video_reader(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for i in range(6):
        writer.write(np.full((48, 64, 3), (30 * i, 10, 200), np.uint8))  # BGR
    writer.release()
    seq = open_sequence(path)
    assert seq.format == "video" and len(seq) == 6 and seq.size == (64, 48)
    assert np.allclose(seq.timestamps, np.arange(6) / 10) and seq.stems[2] == "000002"
    for i in (3, 1, 2, 5):  # random access, then sequential
        rgb = seq[i].rgb
        assert abs(int(rgb[24, 32, 2]) - 30 * i) <= 6 and abs(int(rgb[24, 32, 0]) - 200) <= 6
    assert np.isclose(open_sequence(path, fps=25).timestamps[1], 0.04)
    assert open_sequence(tmp_path).format == "video"  # a folder with one video


# --- bad input -------------------------------------------------------------------------------


def test_bad_inputs(tmp_path):
    with pytest.raises(InputError, match="no such file or folder"):
        open_sequence(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="found no rgb.txt, no images"):
        open_sequence(tmp_path / "empty")
    with pytest.raises(InputError, match=r"rgb\.txt: file not found"):
        open_sequence(tmp_path / "empty", format="tum")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "rgb.txt").write_text("# c\n1.0 rgb/a.png\n2.0 rgb/b.png extra\n")
    with pytest.raises(InputError, match=r"rgb\.txt:3: expected 2 columns"):
        open_sequence(bad)
    (bad / "rgb.txt").write_text("2.0 rgb/a.png\n1.0 rgb/b.png\n")
    with pytest.raises(InputError, match="expected timestamps to increase"):
        open_sequence(bad)
    (bad / "rgb.txt").write_text("# nothing\n")
    with pytest.raises(InputError, match="found none"):
        open_sequence(bad)


def test_unreadable_image_raises_on_load_naming_file(tmp_path):
    seq_dir = _tum_folder(tmp_path, "seq", 32, 24, n=3, depth=False)
    (seq_dir / "calibration.txt").write_text("width 32 height 24 fx 30 fy 30 cx 15.5 cy 11.5\n")
    victim = sorted((seq_dir / "rgb").iterdir())[1]
    victim.write_bytes(b"not a png")
    seq = open_sequence(seq_dir)  # opening does not decode frames
    assert seq[0].rgb.shape == (24, 32, 3)
    with pytest.raises(InputError, match=rf"{victim.name}: cannot decode RGB image"):
        seq[1]
    victim.unlink()
    with pytest.raises(InputError, match=rf"{victim.name}: RGB file not found"):
        seq[1]


def test_gt_errors_and_size_mismatch(tmp_path):
    seq_dir = _tum_folder(tmp_path, "seq", 32, 24, n=2, depth=False,
                          gt_lines=["100.0 0 0 0 0 0 0 1", "100.03 0 0 0 0 0 1"])
    with pytest.raises(InputError, match=r"groundtruth\.txt:2: expected 8 columns"):
        open_sequence(seq_dir)
    (seq_dir / "groundtruth.txt").write_text("100.0 0 0 nan 0 0 0 1\n")
    with pytest.raises(InputError, match=r"groundtruth\.txt:1: expected finite numbers"):
        open_sequence(seq_dir)
    (seq_dir / "groundtruth.txt").unlink()
    (seq_dir / "calibration.txt").write_text("width 64 height 48 fx 30 fy 30 cx 15.5 cy 11.5\n")
    seq = open_sequence(seq_dir)
    with pytest.raises(InputError, match="expected a 64x48 image"):
        seq[0]


def test_info_cli_subprocess(tmp_path):
    seq_dir = _tum_folder(tmp_path, "seq", 32, 24, n=3)
    r = _run_cli("info", seq_dir, "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert (info["n_frames"], info["n_depth"], info["format"]) == (3, 3, "tum")
    (tmp_path / "empty").mkdir()
    r = _run_cli("info", tmp_path / "empty")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.count("\n") == 1 and "empty: found no rgb.txt" in r.stderr


def _one_line_error(capsys, argv) -> str:
    """Run the io CLI in-process (same code path as the subprocess, without the start-up
    cost): it must return 2 and print exactly one line on stderr."""
    from rosejax.io.__main__ import main

    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err
    return err


def test_info_cli_bad_input(tmp_path, capsys):
    seq_dir = _tum_folder(tmp_path, "seq", 32, 24, n=3)
    assert "missing_dir: no such file" in _one_line_error(capsys, ["info", str(tmp_path / "missing_dir")])
    sorted((seq_dir / "rgb").iterdir())[2].write_bytes(b"garbage")
    assert "cannot decode RGB image" in _one_line_error(capsys, ["info", str(seq_dir), "--check"])
    (seq_dir / "groundtruth.txt").write_text("# gt\n100.0 0 0 0 0 0 1\n")
    assert "groundtruth.txt:2: expected 8 columns" in _one_line_error(capsys, ["info", str(seq_dir)])
    (seq_dir / "rgb.txt").unlink()
    assert "rgb.txt: file not found" in _one_line_error(capsys, ["info", str(seq_dir), "--format", "tum"])
