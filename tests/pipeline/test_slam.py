"""The SLAM core: front-end geometry (PnP guess, keyframe depth fusion), the bundle adjustment
of given poses, the map-update rules of the step, anchored map correction, and the whole run."""


import json

import jax.numpy as jnp
import numpy as np
import pytest

from rosejax.frontend import depth as frontend
from rosejax.data.synthetic import generate
from rosejax.frontend import flow as flowmod
from rosejax.core.state import empty_pool, in_frustum
from rosejax.core.types import Camera


def _exact_flow(depth0, K, T_10, size):
    """Exact flow 0 -> 1 of a depth map under the motion T_10 (camera 0 -> camera 1)."""
    h, w = depth0.shape
    grid = flowmod.pixel_grid(h, w)
    X = frontend.lift_dense(depth0, grid, K)
    P = X @ T_10[:3, :3].T + T_10[:3, 3]
    uv = P[..., :2] / P[..., 2:3] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    return (uv - grid).astype(np.float32)


def _flow_result(seq, a, b):
    K = seq.K
    T_ba = seq.w2c[b] @ seq.c2w[a]
    fw = _exact_flow(seq.depth[a], K, T_ba, None)
    bw = _exact_flow(seq.depth[b], K, np.linalg.inv(T_ba), None)
    err = flowmod.fb_error(fw, bw)
    valid, conf = flowmod.fb_confidence(err, 1.0)
    return flowmod.FlowResult(fw, bw, err, valid, conf), T_ba


@pytest.fixture(scope="module")
def room():
    return generate("static", frames=12, size=(64, 48))


def test_pnp_recovers_the_relative_pose_from_exact_flow(room):
    fl, T = _flow_result(room, 0, 6)
    guess = frontend.pnp_guess(room.depth[0], np.ones_like(room.depth[0]), fl, room.K, np.eye(4))
    assert guess.ok and guess.inliers > 60
    assert np.abs(guess.T_rt[:3, 3] - T[:3, 3]).max() < 1e-3
    assert np.abs(guess.T_rt[:3, :3] - T[:3, :3]).max() < 1e-3


def test_pnp_without_depth_falls_back_to_the_guess(room):
    fl, _ = _flow_result(room, 0, 6)
    init = np.eye(4)
    init[0, 3] = 0.1
    guess = frontend.pnp_guess(np.zeros_like(room.depth[0]), np.zeros_like(room.depth[0]), fl, room.K, init)
    assert not guess.ok and np.array_equal(guess.T_rt, init)


@pytest.fixture(scope="module")
def room_fine():
    # 160 x 120: at 64 x 48 the parallax of frames 0 -> 8 is ~2 px, within the fusion's flow noise
    return generate("static", frames=12, size=(160, 120))


def test_keyframe_depth_fusion_recovers_the_true_depth(room):
    # carried: the true depth of keyframe 0; the triangulation of the exact flow agrees with it
    fl, T = _flow_result(room, 0, 8)
    d0 = room.depth[0].astype(np.float32)
    depth, weight = frontend.fuse_keyframe_depth(d0, np.ones_like(d0), fl, T, room.K)
    truth = room.depth[8]
    good = weight > 0.5
    assert good.mean() > 0.6
    assert np.median(np.abs(depth[good] - truth[good]) / truth[good]) < 0.01
    # a blunder in the carried depth (half the true value) loses against a confident triangulation
    bad = d0 * np.where(np.arange(d0.shape[1]) < 20, 0.5, 1.0)[None]
    depth2, _ = frontend.fuse_keyframe_depth(bad, np.full_like(d0, 0.1), fl, T, room.K)
    region = good & (np.abs(depth2 - truth) < 0.02 * truth)
    assert region.mean() > 0.5 * good.mean()


def _flows(room, a, b, depth_of=lambda d: d, bw_noise_px=0.0, seed=0):
    """FlowResult a -> b of the room's depth (or of depth_of(depth)), optional noise on the backward flow."""
    T = room.w2c[b] @ room.c2w[a]
    fw = _exact_flow(depth_of(room.depth[a]).astype(np.float32), room.K, T, None)
    bw = _exact_flow(depth_of(room.depth[b]).astype(np.float32), room.K, np.linalg.inv(T), None)
    bw = bw + np.random.default_rng(seed).normal(0.0, bw_noise_px, bw.shape).astype(np.float32)
    err = flowmod.fb_error(fw, bw)
    valid, conf = flowmod.fb_confidence(err, 1.0)
    return flowmod.FlowResult(fw, bw, err, valid, conf), T


def test_keyframe_depth_fusion_is_unbiased_on_far_pixels_under_flow_noise(room_fine):
    # 0.6 px of noise on a ~4 px parallax: the far quarter's confident depths must stay centred on
    # the truth. A weight from the triangulated point's own angle (the filter before) kept the
    # far pixels that noise made nearer: median 0.83 x their depth here
    fl, T = _flows(room_fine, 0, 3, bw_noise_px=0.6)
    truth = room_fine.depth[3]
    far = truth > np.percentile(truth, 75)
    z = np.zeros(truth.shape, np.float32)
    depth, weight = frontend.fuse_keyframe_depth(z, z, fl, T, room_fine.K)
    sel = far & (frontend.confidence_from_weight(weight) >= 0.2) & (depth > 0)
    assert sel.sum() > 0.8 * far.sum()
    assert abs(np.median(depth[sel] / truth[sel]) - 1.0) < 0.03


def test_keyframe_depth_weight_does_not_depend_on_the_measured_depth(room_fine):
    # the far tenth of the scene seen at half its depth (a flow error that looks like parallax):
    # its depths halve, its weights move with the near pixels' (only the keyframe's reference
    # inverse depth changes), so a weight threshold does not prefer the nearer, wrong depths
    thr = np.percentile(room_fine.depth[3], 90)
    z = np.zeros(room_fine.depth[3].shape, np.float32)
    d1, w1 = frontend.fuse_keyframe_depth(z, z, *_flows(room_fine, 0, 3), room_fine.K)
    d2, w2 = frontend.fuse_keyframe_depth(z, z, *_flows(room_fine, 0, 3, lambda d: np.where(d > thr, d / 2, d)),
                                          room_fine.K)
    far = room_fine.depth[3] > thr
    ok = (w1 > 0) & (w2 > 0)
    assert (ok & far).sum() > 0.7 * far.sum()
    np.testing.assert_allclose(np.median(d2[ok & far] / d1[ok & far]), 0.5, rtol=1e-3)
    np.testing.assert_allclose(np.median(w2[ok & far] / w1[ok & far]), np.median(w2[ok & ~far] / w1[ok & ~far]),
                               rtol=1e-3)


def test_triangulation_information_does_not_depend_on_the_measured_depth(room_fine):
    # the same pixels and baseline, flows of the true scene and of one at a third of its depth:
    # the inverse depths differ 3x, their information does not (a weight from the triangulated
    # point's own angle would favour the nearer, wrong one)
    room = room_fine
    T = room.w2c[8] @ room.c2w[0]
    d = room.depth[0].astype(np.float32)
    ones = np.ones(d.shape, np.float32)
    rho1, info1 = frontend.triangulate_inverse_depth(_exact_flow(d, room.K, T, None), ones, np.linalg.inv(T), room.K)
    rho3, info3 = frontend.triangulate_inverse_depth(_exact_flow(d / 3, room.K, T, None), ones, np.linalg.inv(T), room.K)
    both = (info1 > 0) & (info3 > 0)
    assert both.mean() > 0.9
    np.testing.assert_allclose(rho1[both], 1 / d[both], rtol=1e-3)
    np.testing.assert_allclose(rho3[both], 3 / d[both], rtol=1e-3)
    np.testing.assert_allclose(info1[both], info3[both], rtol=1e-5)


def test_derotated_wide_baseline_flow_recovers_the_depth(room_fine):
    # frames 0 and 11 (15 cm, 7.7 deg apart, 10x the baseline of frames 10 -> 11): the de-rotated DIS
    # flow must match the exact flow, its triangulation the true depth, and frame 0 is the partner
    room = room_fine
    T_xn = room.w2c[11] @ room.c2w[0]  # camera 0 (x) -> camera 11 (n)
    rgb = [np.asarray(room.rgb[i]) for i in (0, 11)]
    f, c = frontend.derotated_flow(rgb[1], rgb[0], T_xn, room.K)
    exact = _exact_flow(room.depth[11].astype(np.float32), room.K, np.linalg.inv(T_xn), None)
    ok = c > 0.5
    assert ok.mean() > 0.5
    assert np.median(np.linalg.norm(f[ok] - exact[ok], axis=-1)) < 0.5
    depth, weight = frontend.wide_baseline_depth(rgb[1], rgb[0], T_xn, room.K)
    truth = room.depth[11]
    sel = depth > 0
    assert sel.mean() > 0.4 and np.all(weight[sel] >= frontend.WIDE_MIN_WEIGHT)
    assert np.median(np.abs(depth[sel] - truth[sel]) / truth[sel]) < 0.03
    # a mover: a static_x mask that marks x's left half gives no depth where the targets fall there
    half = np.ones(truth.shape, bool)
    half[:, : truth.shape[1] // 2] = False
    _, c_half = frontend.derotated_flow(rgb[1], rgb[0], T_xn, room.K, static_x=half)
    target_u = np.arange(truth.shape[1])[None] + f[..., 0]
    assert not np.any((c_half > 0) & (target_u < truth.shape[1] // 2 - 1))
    T_pn = room.w2c[11] @ room.c2w[10]
    assert frontend.wide_partner(room.w2c[11], {0: room.c2w[0], 10: room.c2w[10]},
                                 float(np.linalg.norm(T_pn[:3, 3]))) == 0


def test_plausible_depth_drops_blunders():
    d = np.full((10, 10), 2.0, np.float32)
    d[0, 0], d[0, 1] = 0.01, 100.0
    out, w = frontend.plausible_depth(d, np.ones_like(d))
    assert out[0, 0] == 0 and out[0, 1] == 0 and w[0, 0] == 0 and out[5, 5] == 2.0


def test_in_frustum_hides_far_off_axis_centres():
    cam = Camera(50.0, 50.0, 31.5, 23.5, 64, 48)
    means = jnp.array([[0.0, 0.0, 1.0], [0.64 * 1.2, 0.0, 1.0], [0.64 * 1.4, 0.0, 1.0], [0.0, 0.0, -1.0],
                       [0.0, 0.0, 0.005]])
    keep = np.asarray(in_frustum(means, jnp.eye(4), cam))
    assert keep.tolist() == [True, True, False, False, False]


def test_move_anchored_moves_only_its_keyframes_gaussians():
    from rosejax.pipeline.offline import move_anchored
    from rosejax.core.state import insert_gaussians
    from tests.helpers import random_gaussians

    pool = empty_pool(8, 1)
    pool = insert_gaussians(pool, random_gaussians(3, d=1), jnp.int32(3), 5)
    pool = insert_gaussians(pool, random_gaussians(2, seed=1, d=1), jnp.int32(2), 9)
    T = np.eye(4)
    T[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    T[:3, 3] = [1.0, 2.0, 3.0]
    moved = move_anchored(pool, [5], T[None])
    m0, m1 = np.asarray(pool.gaussians.means), np.asarray(moved.gaussians.means)
    a = np.asarray(pool.anchor)
    assert (a == 5).sum() == 3 and (a == 9).sum() == 2
    np.testing.assert_allclose(m1[a == 5], m0[a == 5] @ T[:3, :3].T + T[:3, 3], atol=1e-5)
    np.testing.assert_array_equal(m1[a != 5], m0[a != 5])
    # orientation: the rotation of each moved Gaussian is T's rotation times its own
    from rosejax.io.trajectory import quat_to_rotmat

    R0 = quat_to_rotmat(np.asarray(pool.gaussians.quats, np.float64)[a == 5])
    R1 = quat_to_rotmat(np.asarray(moved.gaussians.quats, np.float64)[a == 5])
    np.testing.assert_allclose(R1, T[:3, :3][None] @ R0, atol=1e-5)


def test_bundle_adjustment_recovers_perturbed_poses(room):
    from rosejax.backend.ba import bundle_adjust_poses
    from rosejax.backend.tracks import Star

    # stars from exact projections of the room's depth: keyframes 0, 3, 6, 9
    frames = [0, 3, 6, 9]
    rng = np.random.default_rng(0)
    stars = []
    for a_i, a in enumerate(frames[:-1]):
        views = frames[a_i + 1:a_i + 3]
        v, u = np.mgrid[4:48:4, 4:64:4]
        pts = np.stack([u.ravel(), v.ravel()], -1).astype(np.float64)
        obs, mask = [], []
        for b in views:
            fl, _ = _flow_result(room, a, b)
            ob = pts + fl.flow[v.ravel(), u.ravel()]
            obs.append(ob)
            mask.append((ob[:, 0] > 0) & (ob[:, 0] < 63) & (ob[:, 1] > 0) & (ob[:, 1] < 47))
        stars.append(Star(a, tuple(views), pts, np.stack(obs), np.stack(mask), np.zeros((len(views), 3, 3))))
    truth = np.stack([room.w2c[f] for f in frames])
    noisy = truth.copy()
    for k in range(1, len(frames)):
        noisy[k, :3, 3] += rng.normal(0, 0.01, 3)
    w2c, K, rms, n_obs = bundle_adjust_poses(stars, frames, noisy, room.K, fix_focal=True)
    assert rms < 1e-3 and n_obs > 100
    # the gauge (first pose, one scale coordinate) is held: compare after a similarity-free check
    # of the relative translations' directions and the rotations
    for k in range(1, len(frames)):
        rel_est = w2c[k] @ np.linalg.inv(w2c[0])
        rel_true = truth[k] @ np.linalg.inv(truth[0])
        np.testing.assert_allclose(rel_est[:3, :3], rel_true[:3, :3], atol=1e-4)
        t_e, t_t = rel_est[:3, 3], rel_true[:3, 3]
        assert np.dot(t_e, t_t) / (np.linalg.norm(t_e) * np.linalg.norm(t_t)) > 0.9999


# --- the whole run (compiled, small) ---------------------------------------------------------


@pytest.fixture(scope="module")
def static_dir(tmp_path_factory):
    from rosejax.data.synthetic import generate_to_dir

    out = tmp_path_factory.mktemp("seq") / "static"
    generate_to_dir(out, "static", frames=30, size=(128, 96))
    return out


SMALL = ["data.size=[128,96]", "mapping.iters=10", "mapping.init_iters=40", "refine.iters=20",
         "refine.remask_iters=10", "refine.final_iters=10",
         "tracking.iters=[5]", "init.calib_frames=30"]


@pytest.mark.compiled
def test_run_writes_every_output_and_tracks_the_static_room(static_dir, tmp_path):
    from rosejax.io import read_calibration, read_tum_trajectory
    from rosejax.io.ply import read_gaussians_ply
    from rosejax.run import main

    out, rec = tmp_path / "run", tmp_path / "rec"
    args = [str(static_dir), "--out", str(out), "--quiet", "--record", str(rec)]
    for s in SMALL:
        args += ["--set", s]
    assert main(args) == 0
    traj = read_tum_trajectory(out / "trajectory.txt")
    stems = sorted(p.stem for p in (static_dir / "rgb").iterdir())
    assert len(traj) == 30 and len(list((out / "masks").iterdir())) == 30
    assert sorted(p.stem for p in (out / "masks").iterdir()) == stems
    cal = read_calibration(out / "intrinsics.json")
    assert (cal.width, cal.height) == (128, 96)
    g = read_gaussians_ply(out / "gaussians.ply")
    assert g.count > 500
    metrics = json.loads((out / "metrics.json").read_text())
    gt = read_tum_trajectory(static_dir / "groundtruth.txt")
    path = np.sum(np.linalg.norm(np.diff(gt.positions, axis=0), axis=1))
    # loose at 128x96 with 10 mapping iterations (measured 4.9 %); a broken tracker is at tens of %
    assert metrics["ate_sim3_cm"] / 100 < 0.08 * path
    assert (out / "mesh.ply").stat().st_size > 0 and (out / "config.yaml").is_file()
    assert not list(tmp_path.glob(".run-*"))  # no temporary left behind
    # motion masks on a static room: (nearly) nothing is dynamic; per-frame statistics in the log
    assert metrics["mask_mean_dynamic"] < 0.05
    assert "wide-baseline reseed:" in (out / "log.txt").read_text()
    assert sum(line.startswith("mask ") for line in (out / "log.txt").read_text().splitlines()) == 30
    # the time budget holds the writing of the outputs, its stages add up to no more than the total
    budget = metrics["time_budget"]
    assert {"write_files", "write_mesh", "write_report", "online", "total"} <= set(budget)
    assert budget["total"]["s"] == metrics["seconds_total"]
    parts = sum(v["s"] for k, v in budget.items() if k not in ("online", "total"))
    assert budget["online"]["s"] < budget["total"]["s"]
    assert parts <= budget["total"]["s"] + 0.005 * len(budget)  # each part rounded to 0.01 s
    log_lines = [line for line in (out / "log.txt").read_text().splitlines() if not line.startswith(("mask ", "#"))]
    assert [line for line in log_lines if line][-1].split(" ", 1)[1].startswith("time budget with the outputs written")
    # semantic features: a provider ran and each keyframe has its PCA picture
    assert metrics["feature_provider"] in ("files", "dino", "plain")
    n_kf = sum(1 for line in (out / "keyframes.txt").read_text().splitlines() if not line.startswith("#"))
    assert len(list((out / "semantics").glob("*.png"))) == n_kf
    # the render command: keyframes only, input resolution, named after the input frames
    from rosejax.raster.__main__ import main as render_main

    rdir = tmp_path / "renders"
    assert render_main([str(out), "--out", str(rdir), "--frames", "keyframes"]) == 0
    kfs = [line.split()[2] for line in (out / "keyframes.txt").read_text().splitlines() if not line.startswith("#")]
    assert sorted(p.stem for p in rdir.glob("*.png")) == sorted(kfs)
    import cv2

    from rosejax.eval import psnr

    img = cv2.imread(str(rdir / f"{kfs[0]}.png"))[..., ::-1] / 255.0
    ref = cv2.imread(str(static_dir / "rgb" / f"{kfs[0]}.png"))[..., ::-1] / 255.0
    assert img.shape == ref.shape and psnr(img, ref) > 15.0
    depth = cv2.imread(str(rdir / "depth" / f"{kfs[0]}.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and (depth > 0).mean() > 0.5
    # record and replay: every back-end stage's input was saved; replaying the last mask round
    # alone reproduces the run's final map and trajectory
    assert {p.stem for p in rec.glob("*.pkl")} == {"bundle_adjust", "refine", "mask_round_1", "mask_round_2",
                                                    "mask_round_3", "result"}
    from rosejax.pipeline.replay import replay

    _, before, after = replay(rec / "mask_round_3.pkl", log=lambda _: None)
    assert int(np.asarray(after.pool.active).sum()) == g.count
    ok = after.poses.ok
    np.testing.assert_allclose(after.poses.c2w[ok][:, :3, 3], traj.positions, atol=1e-6)
    assert before.keyframes.frames == after.keyframes.frames
    from rosejax.replay import main as replay_main

    assert replay_main([str(rec / "result.pkl"), "--set", "mesh.enabled=false"]) == 0
    assert replay_main([str(tmp_path / "missing.pkl")]) == 2


def test_run_bad_input_is_one_line_and_leaves_nothing(tmp_path, capsys):
    from rosejax.run import main

    out = tmp_path / "out"
    assert main([str(tmp_path / "missing"), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing" in err[0]
    one = tmp_path / "one"
    (one / "rgb").mkdir(parents=True)
    cv2 = pytest.importorskip("cv2")
    cv2.imwrite(str(one / "rgb" / "000000.png"), np.zeros((48, 64, 3), np.uint8))
    assert main([str(one), "--out", str(out), "--quiet", "--set", "data.size=[64,48]"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "at least 2" in err[-1] and not out.exists()
    assert main([str(one), "--out", str(out), "--set", "keyframes.ring_size=0"]) == 2
    assert "keyframes.ring_size" in capsys.readouterr().err
    for bad, key in (("masks.e_th_px=-1", "masks.e_th_px"), ("masks.bogus=1", "bogus"),
                     ("features.provider=sam9", "features.provider"), ("mapping.w_sc=-0.5", "mapping.w_sc"),
                     ("refine.remask_rounds=-1", "refine.remask_rounds"),
                     ("refine.remask_iters=1.5", "refine.remask_iters"),
                     ("refine.final_iters=-3", "refine.final_iters"), ("refine.views=some", "refine.views"),
                     ("refine.opacity_reset=1.5", "refine.opacity_reset"), ("refine.max_views=0", "refine.max_views"),
                     ("refine.max_view_mib=-1", "refine.max_view_mib"), ("refine.max_view_mib=nan", "refine.max_view_mib"),
                     ("refine.reseed_depth_diff=0", "refine.reseed_depth_diff"), ("refine.wide_reseed=2", "refine.wide_reseed"),
                     ("refine.final_w_depth=-1", "refine.final_w_depth"), ("refine.final_w_depth=nan", "refine.final_w_depth"),
                     ("refine.reseed_carve=1", "refine.reseed_carve"), ("refine.reseed_carve=nan", "refine.reseed_carve"),
                     ("mapping.carve=-0.1", "mapping.carve"), ("mapping.carve=nan", "mapping.carve"),
                     ("masks.rigid_factor=0", "masks.rigid_factor"),
                     ("masks_rounds.map_photo=2", "masks_rounds.map_photo"), ("masks.map_photo=maybe", "masks.map_photo"),
                     ("masks.flow_chain=2", "masks.flow_chain"), ("masks.flow_preset=slow", "masks.flow_preset"),
                     ("refine.remask_veto_from=-1", "refine.remask_veto_from"),
                     ("refine.remask_veto_from=1.5", "refine.remask_veto_from"),
                     ("refine.remask_veto_from=true", "refine.remask_veto_from"), ("masks.map_veto=2", "masks.map_veto"),
                     ("ba.coarse_span=-1", "ba.coarse_span"), ("ba.span=0", "ba.span")):
        assert main([str(one), "--out", str(out), "--set", bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and key in err[0] and not out.exists()


def test_render_command_names_a_missing_run(tmp_path, capsys):
    from rosejax.raster.__main__ import main as render_main

    assert render_main([str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    assert "gaussians.ply" in capsys.readouterr().err


@pytest.mark.compiled
def test_slam_step_scans_and_is_deterministic():
    """Two frames through lax.scan give exactly what two separate step calls give."""
    import functools

    import jax

    from rosejax.config import defaults
    from rosejax.config.build import step_params
    from rosejax.pipeline.online import step_inputs as _inputs
    from rosejax.core.step import max_spawn, slam_step
    from rosejax.core.state import init_state

    seq = generate("static", frames=3, size=(32, 24))
    cam = seq.camera()
    cfg = defaults()
    cfg["mapping"]["iters"] = 3
    params, _ = step_params(cfg)
    params = __import__("dataclasses").replace(params, capacity=1 << 14)
    state = init_state(cam, 3, 4, 1, capacity=1 << 10, depth_scale=1.0)
    assert state.pool.capacity >= max_spawn(cam, params)
    ones = np.ones((24, 32), np.float32)
    inputs = [_inputs(seq.rgb[i], seq.depth[i], ones, ones, cam, params.tracking, seq.w2c[i], np.zeros(2),
                      track=i > 0, keyframe=True, map_iters=3, frame_id=i, timestamp=float(i), track_depth=False)
              for i in range(2)]
    s_loop = state
    outs = []
    for inp in inputs:
        s_loop, o = slam_step(s_loop, inp, params)
        outs.append(o)
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *inputs)
    s_scan, o_scan = jax.jit(lambda s, x: jax.lax.scan(functools.partial(slam_step, params=params), s, x))(state, stacked)
    assert not bool(np.any(np.asarray(o_scan.overflow)))
    np.testing.assert_allclose(np.asarray(o_scan.w2c[1]), np.asarray(outs[1].w2c), atol=1e-5)
    np.testing.assert_allclose(np.asarray(s_scan.pool.gaussians.means), np.asarray(s_loop.pool.gaussians.means), atol=1e-5)
    assert int(o_scan.n_active[1]) == int(outs[1].n_active) > 0
    assert np.isfinite(float(outs[1].track_loss)) and int(outs[1].track_iters) > 0


def test_grid_index_addresses_the_grid_observations(room):
    from rosejax.backend.tracks import grid_index, grid_observations
    from rosejax.geometry.epipolar import sample_correspondences

    fl, _ = _flow_result(room, 0, 3)
    obs, usable = grid_observations(fl)
    pts, obs_ref, _ = sample_correspondences(fl.flow, fl.confidence, max_points=64 * 48, min_confidence=-1.0)
    sub = np.array([3, 17, len(pts) - 1])
    np.testing.assert_array_equal(grid_index(pts[sub], 64), sub)
    np.testing.assert_allclose(obs[grid_index(pts[sub], 64)], obs_ref[sub], atol=1e-5)
