"""Evaluation (rosejax.eval): ATE against frozen evo 1.38.1 results, TUM mode, reconstruction,
mask and render metrics, plots, and the CLI's bad-input behaviour."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from rosejax.errors import InputError
from rosejax.eval import (associate_evo, associate_tum, compute_ate, evaluate_reconstruction,
                          load_points, mask_metrics, psnr, recon_metrics, sequence_mask_metrics,
                          ssim, umeyama, visible_mask)
from rosejax.io import Calibration, Trajectory, pose_from_tq, read_tum_trajectory, write_tum_trajectory

ROOT = Path(__file__).resolve().parents[2]
FIX = ROOT / "tests" / "fixtures" / "ate"
EVO = json.loads((FIX / "expected_evo.json").read_text())
SHARED = ROOT.parent / "shared" / "data"


def _evo_runs():
    for case, c in EVO["cases"].items():
        for r in c["runs"]:
            yield pytest.param(case, r, id=f"{case}-{r['align']}-{r['max_diff']}")


def _resolve(arg: str) -> Path:
    return (ROOT / arg).resolve()


def _traj(t, xyz) -> Trajectory:
    t = np.asarray(t, float)
    return Trajectory(t, pose_from_tq(np.asarray(xyz, float), np.tile([1.0, 0, 0, 0], (t.size, 1))))


def _cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rosejax.eval", *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT)


def _one_line_error(capsys, argv) -> str:
    """The eval CLI in-process: returns 2 and prints exactly one line, no traceback."""
    from rosejax.eval.__main__ import main

    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err
    return err


# --- ATE vs evo ------------------------------------------------------------------------------


@pytest.mark.parametrize("case, run", list(_evo_runs()))
def test_ate_matches_frozen_evo(case, run):
    _, _, gt_arg, est_arg, *_ = run["command"].split()
    gt_path = _resolve(gt_arg)
    assert gt_path.is_file(), f"{gt_path} missing: the suite needs ../shared/data beside the clone (README)"
    gt, est = read_tum_trajectory(gt_path), read_tum_trajectory(_resolve(est_arg))
    md = run["max_diff"] if run["max_diff"] is not None else 0.01  # evo's default
    res = compute_ate(gt, est, align=run["align"], max_diff=md)
    # same association: the same estimate poses, in the same order, and the same errors
    assert res.n_pairs == len(run["errors"])
    assert np.array_equal(est.timestamps[res.est_index], np.array(run["est_timestamps"]))
    assert np.allclose(res.errors_m, run["errors"], rtol=0, atol=1e-12)
    st, evo = res.stats(), run["stats"]
    for ours, theirs in [("rmse_m", "rmse"), ("mean_m", "mean"), ("median_m", "median"),
                         ("std_m", "std"), ("min_m", "min"), ("max_m", "max"), ("sse_m2", "sse")]:
        assert st[ours] == pytest.approx(evo[theirs], rel=1e-10, abs=1e-13), ours
    assert res.scale == pytest.approx(run["scale"], rel=1e-10)


def test_evo_association_rules_known_answer():
    k = 1 / 32
    # equal counts -> evo searches from the estimate; ties -> the earlier GT stamp;
    # |dt| == max_diff is inside; a GT pose may serve several estimates
    gt = np.array([0, 2, 4, 10]) * k
    est = np.array([1, 3, 8, 12]) * k
    gi, ei = associate_evo(gt, est, 2 * k)
    assert gi.tolist() == [0, 1, 3, 3] and ei.tolist() == [0, 1, 2, 3]
    # more estimates than GT -> search from GT (each GT pose at most once)
    gi, ei = associate_evo(gt[:2], est, 2 * k)
    assert gi.tolist() == [0, 1] and ei.tolist() == [0, 0]


# --- TUM evaluate_ate.py mode ----------------------------------------------------------------


def _tum_reference(first: dict, second: dict, max_difference: float):
    """A literal transcription of evaluate_ate.py's associate() (lists, O(N M))."""
    first_keys, second_keys = list(first), list(second)
    potential = sorted((abs(a - b), a, b) for a in first_keys for b in second_keys
                       if abs(a - b) < max_difference)
    matches = []
    for _, a, b in potential:
        if a in first_keys and b in second_keys:
            first_keys.remove(a)
            second_keys.remove(b)
            matches.append((a, b))
    return sorted(matches)


def test_tum_association_known_answer_and_strict_limit():
    gt = np.array([1.000, 1.030, 1.100])
    est = np.array([1.012, 1.019, 1.045, 1.105])
    # pairs < 0.02 sorted by |dt|: (1.030, 1.019) .011, (1.000, 1.012) .012, (1.030, 1.045) used
    gi, ei = associate_tum(gt, est, 0.02)
    assert list(zip(gi.tolist(), ei.tolist())) == [(0, 0), (1, 1), (2, 3)]
    k = 1 / 64  # exactly |dt| == max_diff: excluded (strict), evo includes it
    gi, _ = associate_tum(np.array([0.0]), np.array([k]), k)
    assert gi.size == 0
    assert associate_evo(np.array([0.0]), np.array([k]), k)[0].tolist() == [0]


def test_tum_association_matches_literal_script_random():
    rng = np.random.default_rng(5)
    for _ in range(20):
        gt = np.round(np.sort(rng.uniform(0, 2, 60)), 3)  # rounded: many equal |dt| ties
        est = np.round(np.sort(rng.uniform(0, 2, 45)), 3)
        gt[5] = gt[6]  # a duplicated timestamp: the last line wins (dict)
        gi, ei = associate_tum(gt, est, 0.02)
        ref = _tum_reference({t: i for i, t in enumerate(gt)}, {t: i for i, t in enumerate(est)},
                             0.02)
        assert list(zip(gt[gi].tolist(), est[ei].tolist())) == ref
        assert np.all(gi != 5)


def test_ate_tum_mode_needs_three_pairs():
    gt = _traj([0.0, 1.0], np.eye(3)[:2])
    with pytest.raises(InputError, match="found 2 timestamp pairs.*at least 3"):
        compute_ate(gt, gt, assoc="tum")


# --- Umeyama ---------------------------------------------------------------------------------


def test_umeyama_recovers_known_sim3():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(40, 3))
    q = rng.normal(size=4)
    r_true = pose_from_tq(np.zeros(3), q / np.linalg.norm(q))[:3, :3]
    y = 0.37 * x @ r_true.T + np.array([1.0, -2.0, 0.5])
    r, t, s = umeyama(x, y, with_scale=True)
    assert np.allclose(r, r_true, atol=1e-12) and np.isclose(s, 0.37, rtol=1e-12)
    assert np.allclose(t, [1.0, -2.0, 0.5], atol=1e-12)
    # a mirrored point set gives the best ROTATION (det +1), not a reflection
    r, _, _ = umeyama(x, x * np.array([1, 1, -1]), with_scale=False)
    assert np.isclose(np.linalg.det(r), 1.0)
    with pytest.raises(InputError, match="degenerate"):
        umeyama(x[:2], y[:2], with_scale=True)


# --- ATE CLI ---------------------------------------------------------------------------------


def test_ate_cli_json_matches_evo_and_plots(tmp_path):
    run = next(r for r in EVO["cases"]["smooth"]["runs"] if r["align"] == "sim3"
               and r["max_diff"] is None)
    png = tmp_path / "traj.png"
    r = _cli("ate", FIX / "smooth_gt.txt", FIX / "smooth_est.txt", "--align", "sim3", "--json",
             "--plot", png)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert {"rmse_m", "n_pairs", "scale", "mean_m", "median_m", "max_m"} <= set(out)
    assert out["n_pairs"] == len(run["errors"])
    assert out["rmse_m"] == pytest.approx(run["stats"]["rmse"], rel=1e-10)
    assert out["scale"] == pytest.approx(run["scale"], rel=1e-10)
    img = cv2.imread(str(png))
    assert img.shape == (720, 1440, 3)
    orange = np.all(np.abs(img.astype(int) - [20, 110, 240]) < 40, axis=2)
    assert orange.sum() > 500  # the estimate is drawn


def test_ate_cli_text_and_tum_mode(capsys):
    from rosejax.eval.__main__ import main

    assert main(["ate", str(FIX / "smooth_gt.txt"), str(FIX / "smooth_est.txt"), "--align", "se3",
                 "--assoc", "tum"]) == 0
    out = capsys.readouterr().out
    assert "SE(3) Umeyama" in out and "tum association" in out and "rmse" in out
    gt = read_tum_trajectory(FIX / "smooth_gt.txt")
    est = read_tum_trajectory(FIX / "smooth_est.txt")
    res = compute_ate(gt, est, align="se3", assoc="tum")
    assert f"{res.rmse_m:.6f}" in out and res.max_diff == 0.02


def test_ate_cli_bad_input_subprocess(tmp_path):
    r = _cli("ate", tmp_path / "missing_gt.txt", FIX / "smooth_est.txt")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.count("\n") == 1 and "missing_gt.txt: file not found" in r.stderr


def test_ate_cli_bad_input(tmp_path, capsys):
    bad = tmp_path / "gt.txt"
    bad.write_text("# gt\n1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n")
    assert "gt.txt:3: expected 8 columns" in _one_line_error(capsys, ["ate", bad, FIX / "smooth_est.txt"])
    bad.write_text("1.0 0 0 0 0 0 0 1\n2.0 nan 0 0 0 0 0 1\n")
    assert "gt.txt:2: expected finite numbers" in _one_line_error(capsys, ["ate", bad, bad])
    far = tmp_path / "far.txt"
    write_tum_trajectory(far, _traj([5000.0, 5001.0, 5002.0], np.eye(3)))
    err = _one_line_error(capsys, ["ate", FIX / "smooth_gt.txt", far])
    assert "found 0 timestamp pairs with |dt| <= 0.01 s" in err
    line = _traj([0.0, 1.0, 2.0], [[0, 0, 0], [1, 0, 0], [2, 0, 0]])
    write_tum_trajectory(far, line)
    assert "degenerate" in _one_line_error(capsys, ["ate", far, far])


# --- reconstruction --------------------------------------------------------------------------


def _grid(n=30, spacing=0.1):
    u, v = np.meshgrid(np.arange(n) * spacing, np.arange(n) * spacing)
    return np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], 1)


def test_recon_metrics_known_answers():
    gt = _grid()
    res = recon_metrics(gt, gt + [0, 0, 0.03])
    assert res.accuracy_cm == pytest.approx(3.0) and res.completion_cm == pytest.approx(3.0)
    assert res.completion_ratio_pct == 100.0
    res = recon_metrics(gt, gt + [0, 0, 0.06])
    assert res.completion_ratio_pct == 0.0
    # a reconstruction covering half the GT: accuracy 0, completion = mean distance of the rest
    half = gt[gt[:, 0] < 1.45]
    res = recon_metrics(gt, half)
    missing = gt[gt[:, 0] >= 1.45]
    assert res.accuracy_cm == 0.0
    assert res.completion_cm == pytest.approx(np.sum(missing[:, 0] - 1.4) / len(gt) * 100)
    assert res.completion_ratio_pct == pytest.approx(50.0)
    # the ratio's threshold is strict: exactly 0.05 m away does not count
    k = 0.0625  # dyadic, exact
    res = recon_metrics(np.zeros((1, 3)), np.array([[k, 0, 0]]), threshold=k)
    assert res.completion_ratio_pct == 0.0


def test_visible_mask_front_and_strictly_inside():
    calib = Calibration(10.0, 10.0, 4.5, 2.5, 10, 6)  # u in (-0.5, 9.5), v in (-0.5, 5.5)
    cam = np.eye(4)[None]  # at the origin, looking along +z
    pts = np.array([[0.0, 0.0, 1.0],  # centre: kept
                    [0.0, 0.0, -1.0],  # behind: culled
                    [-0.5, 0.0, 1.0],  # u = -0.5: on the edge, culled (strict)
                    [-0.49, 0.0, 1.0],  # u = -0.4: kept
                    [0.5, 0.0, 1.0],  # u = 9.5: culled
                    [0.0, 0.3, 1.0],  # v = 5.5: culled
                    [0.0, 0.0, 0.0]])  # at the camera centre: culled
    assert visible_mask(pts, cam, calib).tolist() == [True, False, False, True, False, False, False]
    # a second camera turned around sees the point behind the first
    back = np.diag([-1.0, 1.0, -1.0, 1.0])[None]
    assert visible_mask(pts, np.concatenate([cam, back]), calib)[1]


def test_mesh_sampling_is_seeded_and_area_weighted(tmp_path):
    import trimesh

    mesh = trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [3, 0, 0],
                                     [3, 0.1, 0], [3.1, 0, 0]],
                           faces=[[0, 1, 2], [0, 2, 3], [4, 6, 5]], process=False)
    path = tmp_path / "m.ply"
    mesh.export(path)
    a = load_points(path, samples=20000, seed=3)
    assert a.shape == (20000, 3) and np.array_equal(a, load_points(path, samples=20000, seed=3))
    small = np.mean(a[:, 0] > 2)  # the tiny triangle has 0.005 / 1.005 of the area
    assert small == pytest.approx(0.005 / 1.005, abs=0.003)
    assert load_points(path, samples=0).shape == (7, 3)  # vertices whole
    cloud = tmp_path / "c.ply"
    trimesh.PointCloud(_grid(5)).export(cloud)
    assert load_points(cloud, samples=1000).shape == (25, 3)  # point clouds are used whole


def test_evaluate_reconstruction_with_monocular_alignment(tmp_path, capsys):
    import trimesh

    gt = _grid(20, 0.05) + [0, 0, 2.0]
    trimesh.PointCloud(gt).export(tmp_path / "gt.ply")
    # the reconstruction and its trajectory live in a Sim(3) frame: p_est = (p - t) / s
    s, t = 0.5, np.array([0.3, -0.2, 0.1])
    trimesh.PointCloud((gt - t) / s).export(tmp_path / "rec.ply")
    ts = np.arange(12) / 10
    cams = np.stack([np.cos(ts), np.sin(2 * ts), 0.2 * ts], 1)
    write_tum_trajectory(tmp_path / "gt_traj.txt", _traj(ts, cams))
    write_tum_trajectory(tmp_path / "est_traj.txt", _traj(ts, (cams - t) / s))
    (tmp_path / "intr.json").write_text(json.dumps(
        {"fx": 100, "fy": 100, "cx": 49.5, "cy": 49.5, "width": 100, "height": 100}))
    from rosejax.eval.__main__ import main

    assert main(["recon", str(tmp_path / "gt.ply"), str(tmp_path / "rec.ply"), "--samples", "0",
                 "--align-trajectory", str(tmp_path / "est_traj.txt"),
                 str(tmp_path / "gt_traj.txt"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {"accuracy_cm", "completion_cm", "completion_ratio_pct"} <= set(out)
    assert out["accuracy_cm"] < 1e-4 and out["completion_ratio_pct"] == 100.0  # float32 PLY
    assert out["sim3_scale"] == pytest.approx(s)
    # culling: a camera at the origin looking up +z sees only part of the GT plane at z = 2
    write_tum_trajectory(tmp_path / "cull.txt", _traj([0.0], [[0, 0, 0]]))
    cal = Calibration(200, 200, 49.5, 49.5, 100, 100)  # sees x, y < 0.5 m of the plane
    seen = visible_mask(gt, np.eye(4)[None], cal)
    res = evaluate_reconstruction(tmp_path / "gt.ply", tmp_path / "gt.ply", samples=0,
                                  cull_trajectory=read_tum_trajectory(tmp_path / "cull.txt"),
                                  intrinsics=cal)
    assert res.n_gt == seen.sum() < len(gt) and res.completion_cm == 0.0
    err = _one_line_error(capsys, ["recon", tmp_path / "gt.ply", tmp_path / "nope.ply"])
    assert "nope.ply: file not found" in err
    err = _one_line_error(capsys, ["recon", tmp_path / "gt.ply", tmp_path / "rec.ply",
                                   "--cull-trajectory", tmp_path / "cull.txt"])
    assert "--intrinsics" in err


def _room(spacing=0.05):
    """(N, 3) points on three walls and a floor around a camera near the origin looking along +z."""
    a = np.arange(-1.5, 1.5 + 1e-9, spacing)
    u, v = (m.ravel() for m in np.meshgrid(a, a))
    return np.concatenate([np.c_[u, v, np.full(u.size, 3.0)],  # back wall
                           np.c_[np.full(u.size, -1.5), v, u + 1.5],  # left wall
                           np.c_[np.full(u.size, 1.5), v, u + 1.5],  # right wall
                           np.c_[u, np.full(u.size, 1.2), v + 1.5]])  # floor (y down)


def _slide(n=12, noise_m=0.0, noise_deg=0.0, seed=0):
    """(n, 4, 4) c2w: a camera sliding 15 cm sideways along x (a near-linear path, as a 12-frame
    clip), looking along +z with a slight pan, plus optional position / orientation noise."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    c2w = np.tile(np.eye(4), (n, 1, 1))
    yaw = np.radians(np.linspace(0, 4, n))
    rot = Rotation.from_euler("y", yaw[:, None]) * Rotation.from_rotvec(
        np.radians(noise_deg) * rng.normal(size=(n, 3)) / np.sqrt(3))
    c2w[:, :3, :3] = rot.as_matrix()
    bob = 0.004 * np.sin(np.arange(n))  # a hand-held camera's few mm up and down
    c2w[:, :3, 3] = np.c_[np.linspace(0, 0.15, n), bob, np.zeros(n)] + noise_m * rng.normal(size=(n, 3))
    return c2w


def _sim3_inverse(c2w, pts, r, t, s):
    """The estimate's frame for GT (c2w, pts) under p_gt = s R p_est + t."""
    est = np.tile(np.eye(4), (len(c2w), 1, 1))
    est[:, :3, :3] = r.T @ c2w[:, :3, :3]
    est[:, :3, 3] = (c2w[:, :3, 3] - t) @ r / s
    return est, (pts - t) @ r / s


def test_map_alignment_fixes_the_rotation_a_near_linear_path_leaves_open():
    """The Bonn stand-in bug: a map that is a known Sim(3) of the GT cloud, its cameras the same
    Sim(3) of a 15 cm sideways slide with 3 mm / 0.3 deg of tracking noise. The ATE's alignment
    (positions only) turns the map about the path; the poses' alignment puts it back."""
    from scipy.spatial.transform import Rotation

    from rosejax.eval.recon import map_alignment, scene_depth

    ts = np.arange(12) / 30.0
    gt_c2w, room = _slide(), _room()
    r = Rotation.from_euler("zyx", [40, -25, 70], degrees=True).as_matrix()
    t, s = np.array([0.4, -1.3, 1.4]), 2.5
    gt = Trajectory(ts, gt_c2w)
    est_c2w, est_pts = _sim3_inverse(gt_c2w, room, r, t, s)
    # exact poses: the transform comes back exactly, with or without noise-free scale
    r2, t2, s2 = map_alignment(gt, Trajectory(ts, est_c2w), scene_depth(room, gt))
    assert np.allclose(r2, r, atol=1e-9) and np.allclose(t2, t, atol=1e-9) and s2 == pytest.approx(s)
    assert map_alignment(gt, Trajectory(ts, est_c2w), 3.0, with_scale=False)[2] == 1.0
    # noisy tracking (ATE a few mm)
    noisy_c2w, _ = _sim3_inverse(_slide(noise_m=0.003, noise_deg=0.3, seed=2), room, r, t, s)
    est = Trajectory(ts, noisy_c2w)
    ate = compute_ate(gt, est, align="sim3")
    assert ate.rmse_m < 0.006

    def turned_deg(rot):
        return np.degrees(Rotation.from_matrix(rot @ r.T).magnitude())

    positions_only = recon_metrics(room, ate.scale * est_pts @ ate.rotation.T + ate.translation)
    assert turned_deg(ate.rotation) > 20.0 and positions_only.accuracy_cm > 20.0  # the Bonn table's bug
    r3, t3, s3 = map_alignment(gt, est, scene_depth(room, gt))
    poses = recon_metrics(room, s3 * est_pts @ r3.T + t3)
    assert turned_deg(r3) < 0.5 and s3 == ate.scale
    assert poses.accuracy_cm < 5.0 and poses.completion_ratio_pct > 95.0


def test_recon_cli_aligns_by_the_poses_and_metric_runs_keep_scale_1(tmp_path, capsys):
    import trimesh
    from scipy.spatial.transform import Rotation

    from rosejax.eval.__main__ import main

    ts, room = np.arange(12) / 30.0, _room(0.1)
    r, t = Rotation.from_euler("xyz", [10, 100, -30], degrees=True).as_matrix(), np.array([1.0, 2.0, 0.5])
    write_tum_trajectory(tmp_path / "gt.txt", Trajectory(ts, _slide()))
    trimesh.PointCloud(room).export(tmp_path / "gt.ply")
    for name, s in (("mono", 1.7), ("metric", 1.0)):
        est_c2w, est_pts = _sim3_inverse(_slide(noise_m=0.002, noise_deg=0.2, seed=2), room, r, t, s)
        write_tum_trajectory(tmp_path / f"{name}.txt", Trajectory(ts, est_c2w))
        trimesh.PointCloud(est_pts).export(tmp_path / f"{name}.ply")
        argv = ["recon", str(tmp_path / "gt.ply"), str(tmp_path / f"{name}.ply"), "--samples", "0",
                "--align-trajectory", str(tmp_path / f"{name}.txt"), str(tmp_path / "gt.txt"), "--json"]
        assert main(argv + (["--metric"] if name == "metric" else [])) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["accuracy_cm"] < 5.0 and out["completion_ratio_pct"] > 95.0, (name, out)
        assert out["sim3_scale"] == (1.0 if name == "metric" else pytest.approx(s, rel=0.05))


# --- masks -----------------------------------------------------------------------------------


def test_mask_metrics_known_and_empty_cases():
    gt = np.zeros((4, 4), bool)
    gt[:2, :2] = True  # 4 px
    pred = np.zeros((4, 4), bool)
    pred[:2, :3] = True  # 6 px, 4 overlap
    m = mask_metrics(pred, gt)
    assert m == pytest.approx({"iou": 4 / 6, "precision": 4 / 6, "recall": 1.0})
    empty = np.zeros((4, 4), bool)
    assert mask_metrics(empty, empty) == {"iou": 1.0, "precision": 1.0, "recall": 1.0}
    assert mask_metrics(empty, gt) == {"iou": 0.0, "precision": 0.0, "recall": 0.0}
    assert mask_metrics(pred, empty) == {"iou": 0.0, "precision": 0.0, "recall": 0.0}
    seq = sequence_mask_metrics([pred, empty], [gt, empty])
    assert seq["mean_iou"] == pytest.approx((4 / 6 + 1) / 2)
    assert seq["pooled_iou"] == pytest.approx(4 / 6) and seq["n_frames"] == 2
    with pytest.raises(InputError, match="shapes differ"):
        mask_metrics(pred, gt[:3])


def test_masks_cli(tmp_path, capsys):
    from rosejax.eval.__main__ import main

    g, p = tmp_path / "gt", tmp_path / "pred"
    g.mkdir()
    p.mkdir()
    gm = np.zeros((8, 8), np.uint8)
    gm[:4] = 255
    cv2.imwrite(str(g / "a.png"), gm)
    cv2.imwrite(str(p / "a.png"), cv2.resize(gm, (4, 4), interpolation=cv2.INTER_NEAREST) // 255)
    assert main(["masks", str(g), str(p), "--json"]) == 0  # 0/1 mask at half size
    out = json.loads(capsys.readouterr().out)
    assert out["mean_iou"] == 1.0 and out["per_frame"][0]["stem"] == "a"
    (p / "a.png").rename(p / "b.png")
    assert "no mask has the stem" in _one_line_error(capsys, ["masks", g, p])


# --- render metrics --------------------------------------------------------------------------


def test_psnr_ssim_known_values_and_masks():
    from skimage.metrics import structural_similarity

    gt = np.zeros((32, 32, 3), np.uint8)
    pred = gt + np.uint8(10)
    assert psnr(pred, gt) == pytest.approx(10 * np.log10(255 ** 2 / 100))
    mask = np.zeros((32, 32), bool)
    mask[:8] = True
    half = gt.copy()
    half[8:] = 50  # errors only outside the mask
    assert psnr(half, gt, mask=mask) == float("inf")
    assert psnr(half.astype(np.float32) / 255, gt.astype(np.float32) / 255) == pytest.approx(
        psnr(half, gt))
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (40, 48, 3), dtype=np.uint8)
    b = np.clip(a + rng.normal(0, 12, a.shape), 0, 255).astype(np.uint8)
    ref = structural_similarity(a, b, data_range=255, channel_axis=-1, gaussian_weights=True,
                                sigma=1.5, use_sample_covariance=False)
    assert ssim(b, a) == pytest.approx(ref) and ssim(a, a) == pytest.approx(1.0)
    assert ssim(b, a, mask=np.ones((40, 48), bool)) == pytest.approx(ref)
    with pytest.raises(InputError, match="selects no pixel"):
        psnr(a, b, mask=np.zeros((40, 48), bool))


# --- plot CLI --------------------------------------------------------------------------------


def test_plot_cli(tmp_path, capsys):
    from rosejax.eval.__main__ import main

    out = tmp_path / "p.png"
    assert main(["plot", str(FIX / "ties_gt.txt"), str(FIX / "ties_est.txt"), "--out", str(out),
                 "--max-diff", "0.0625", "--plane", "xz"]) == 0
    img = cv2.imread(str(out))
    assert img.shape == (720, 1440, 3) and (img < 250).any()
    assert "expected a .png" in _one_line_error(capsys, ["plot", FIX / "ties_gt.txt",
                                                         FIX / "ties_est.txt", "--out",
                                                         tmp_path / "p.jpg", "--max-diff", "0.0625"])
