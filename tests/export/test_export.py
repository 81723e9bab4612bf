"""COLMAP and nerfstudio exports of a run folder: the COLMAP model read back by pycolmap, the
transforms.json against the trajectory and intrinsics, images and masks, one-line errors."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from rosejax.export import export_run
from rosejax.export.__main__ import main as export_main
from rosejax.export.nerfstudio import CV_TO_GL
from rosejax.io import read_tum_trajectory
from rosejax.io.ply import read_gaussians_ply
from rosejax.io.trajectory import invert_rigid
from tests.report.fake_run import CALIB, KEYFRAMES, N, SIZE, UNTRACKED, frame_rgb, make_run_dir, mask, stem, visible_anchor

TRACKED = [i for i in range(N) if i != UNTRACKED]


@pytest.fixture
def run_dir(tmp_path):
    run = make_run_dir(tmp_path)
    visible_anchor(run)
    return run


def test_colmap_model_reads_back_in_pycolmap(run_dir):
    pycolmap = pytest.importorskip("pycolmap")
    out, counts = export_run(run_dir, "colmap")
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_cameras() == 1 and rec.num_images() == len(TRACKED)
    cam = rec.cameras[1]
    assert cam.model_name == "PINHOLE" and (cam.width, cam.height) == SIZE
    np.testing.assert_allclose(cam.params, [CALIB.fx, CALIB.fy, CALIB.cx + 0.5, CALIB.cy + 0.5])
    traj = read_tum_trajectory(run_dir / "trajectory.txt")
    by_name = {im.name: im for im in rec.images.values()}
    assert sorted(by_name) == sorted(f"{stem(i)}.png" for i in TRACKED)
    for i in TRACKED:
        im = by_name[f"{stem(i)}.png"]
        np.testing.assert_allclose(im.projection_center(), traj.c2w[i, :3, 3], atol=1e-9)
        np.testing.assert_allclose(im.cam_from_world().matrix(), invert_rigid(traj.c2w[i])[:3], atol=1e-9)
    g = np.asarray(read_gaussians_ply(run_dir / "gaussians.ply").means, np.float64)
    assert rec.num_points3D() == len(g) == counts["points"]
    xyz = np.array([rec.points3D[k].xyz for k in sorted(rec.points3D)])
    np.testing.assert_allclose(xyz, g, atol=1e-6)
    # every observation is the point's projection in its keyframe, by pycolmap's own camera model:
    # the pixel-centre shift is right only if rosejax's projection + 0.5 equals COLMAP's
    assert counts["observations"] > 0.9 * len(g)
    anchor = np.load(run_dir / "preview" / "anchor.npy")
    for pid, p in rec.points3D.items():
        if p.track.length() == 0:
            continue
        el = p.track.elements[0]
        im = rec.images[el.image_id]
        assert im.name == f"{stem(int(anchor[pid - 1]))}.png"
        xy = im.points2D[el.point2D_idx].xy
        np.testing.assert_allclose(cam.img_from_cam(im.cam_from_world() * p.xyz), xy, atol=1e-4)
        pc = invert_rigid(traj.c2w[int(anchor[pid - 1])]) @ np.r_[p.xyz, 1.0]
        u = CALIB.fx * pc[0] / pc[2] + CALIB.cx  # rosejax's convention: pixel centres at integers
        assert abs(xy[0] - (u + 0.5)) < 1e-4


def test_colmap_images_and_masks(run_dir):
    out, counts = export_run(run_dir, "colmap", frames="keyframes")
    assert counts["image_files"] == counts["masks"] == len(KEYFRAMES)
    for k in KEYFRAMES:
        img = cv2.imread(str(out / "images" / f"{stem(k)}.png"))[..., ::-1]
        np.testing.assert_array_equal(img, frame_rgb(k))  # the undistorted native frame, losslessly
        m = cv2.imread(str(out / "masks" / f"{stem(k)}.png.png"), cv2.IMREAD_GRAYSCALE)
        np.testing.assert_array_equal(m == 0, mask(k))  # COLMAP: 0 = ignore the moving pixels


def test_transforms_json_matches_trajectory_and_intrinsics(run_dir):
    out, counts = export_run(run_dir, "nerfstudio")
    tf = json.loads((out / "transforms.json").read_text())
    assert (tf["w"], tf["h"], tf["camera_model"]) == (*SIZE, "OPENCV")
    np.testing.assert_allclose([tf["fl_x"], tf["fl_y"], tf["cx"], tf["cy"]],
                               [CALIB.fx, CALIB.fy, CALIB.cx + 0.5, CALIB.cy + 0.5])
    traj = read_tum_trajectory(run_dir / "trajectory.txt")
    assert [f["file_path"] for f in tf["frames"]] == [f"images/{stem(i)}.png" for i in TRACKED]
    for i, f in zip(TRACKED, tf["frames"]):
        gl = np.array(f["transform_matrix"])
        np.testing.assert_allclose(gl @ CV_TO_GL, traj.c2w[i], atol=1e-12)  # OpenGL axes back to OpenCV
        assert (out / f["file_path"]).is_file()
        m = cv2.imread(str(out / f["mask_path"]), cv2.IMREAD_GRAYSCALE)
        np.testing.assert_array_equal(m == 0, mask(i))  # nerfstudio: 0 = not trained on
    # the camera looks down its -z in OpenGL axes: the map's centre is in front of frame 0
    g = np.asarray(read_gaussians_ply(run_dir / "gaussians.ply").means, np.float64)
    gl0 = np.array(tf["frames"][0]["transform_matrix"])
    assert (np.linalg.inv(gl0) @ np.r_[g.mean(0), 1.0])[2] < 0
    import trimesh

    pc = trimesh.load(out / tf["ply_file_path"])
    np.testing.assert_allclose(np.asarray(pc.vertices), g, atol=1e-6)
    assert counts["images"] == counts["image_files"] == len(TRACKED)


def test_export_without_the_source_sequence(run_dir, tmp_path, capsys):
    import shutil

    shutil.rmtree(tmp_path / "seq")  # the demo's sequence is a temporary folder, gone after the run
    assert export_main([str(run_dir), "--format", "colmap"]) == 0
    out = capsys.readouterr().out
    assert "no image files" in out and "--seq" in out
    assert (run_dir / "colmap" / "sparse" / "0" / "images.txt").is_file()
    assert not (run_dir / "colmap" / "images").exists()


def test_cli_bad_input_is_one_line(run_dir, tmp_path, capsys):
    for argv, word in [([str(tmp_path / "nope"), "--format", "colmap"], "nope"),
                       ([str(run_dir), "--format", "nerfstudio", "--seq", str(tmp_path / "gone")], "gone")]:
        assert export_main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and len(err) <= 200 and word in err
    (run_dir / "gaussians.ply").unlink()
    assert export_main([str(run_dir), "--format", "colmap"]) == 2
    err = capsys.readouterr().err.strip()
    assert "gaussians.ply" in err and "\n" not in err and len(err) <= 200
