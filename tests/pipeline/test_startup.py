"""Start-up that waits for motion: a clip whose camera is still at first runs through with a
pose and a mask for every frame, the map starting where the parallax is (rosejax.pipeline.startup,
online.start). The intrinsics are given: self-calibration of this 128x96 clip is not accurate
(tests/init/test_search.py marks that as a known failure)."""

import cv2
import numpy as np
import pytest

#: the still start: the clip's first frame repeated HOLD times, then the synthetic camera path
HOLD, MOVING, SIZE = 20, 30, (128, 96)
SMALL = ["data.size=[128,96]", "mapping.iters=10", "mapping.init_iters=40", "refine.iters=20",
         "refine.remask_iters=10", "refine.final_iters=10", "tracking.iters=[5]",
         "init.calib_frames=20", "init.calib_pairs=80",
         # the first frame reaches no moving frame within max_gap: the map must start later
         "init.max_gap=12"]


@pytest.fixture(scope="module")
def still_start(tmp_path_factory):
    from rosejax.data.synthetic import generate

    seq = generate("static", frames=MOVING, size=SIZE)
    folder = tmp_path_factory.mktemp("still") / "clip"
    folder.mkdir()
    rgb = [seq.rgb[0]] * HOLD + list(seq.rgb)
    for i, im in enumerate(rgb):  # an image folder with the true intrinsics
        cv2.imwrite(str(folder / f"frame{i:04d}.png"), cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
    K = seq.K
    (folder / "calibration.txt").write_text(f"width {SIZE[0]} height {SIZE[1]} fx {K[0, 0]} fy {K[1, 1]} "
                                            f"cx {K[0, 2]} cy {K[1, 2]}\n")
    c2w = np.concatenate([np.repeat(seq.c2w[:1], HOLD, 0), seq.c2w])
    return folder, c2w, seq.K


@pytest.mark.compiled
def test_a_still_start_starts_the_map_later_and_poses_every_frame(still_start):
    from rosejax.config import load_config
    from rosejax.eval.ate import compute_ate
    from rosejax.io import Trajectory
    from rosejax.pipeline.context import open_configured
    from rosejax.pipeline.driver import run_slam

    folder, c2w_gt, K = still_start
    cfg = load_config(None, SMALL)
    seq = open_configured(folder, cfg)
    assert seq.calibration is not None and len(seq) == HOLD + MOVING
    lines = []
    res = run_slam(seq, cfg, log=lines.append)
    assert res.focal_source == "calibration"
    first = min(res.keyframes)
    assert first > 0, lines  # the map started after the still frames ...
    assert any("tracked back" in ln for ln in lines), lines
    # ... and every frame has a pose and a mask
    assert res.frame_ok.all(), np.flatnonzero(~res.frame_ok)
    assert sorted(res.masks) == list(range(len(seq)))
    c2w = res.trajectory.c2w
    path = np.linalg.norm(np.diff(c2w[:, :3, 3], axis=0), axis=1).sum()
    # the still frames show one image: one pose (that of frame HOLD, the first moving frame's
    # predecessor), to a fraction of the path. Measured 2026-12-24: 1.4 % of the path for
    # most, 5.8 % worst (PnP of the tracked-back frames against the first keyframe's depth)
    assert np.linalg.norm(c2w[:HOLD + 1, :3, 3] - c2w[HOLD, :3, 3], axis=1).max() < 0.08 * path
    # against the ground truth over every frame (Sim(3) alignment)
    ts = np.asarray(seq.timestamps, np.float64)
    err = compute_ate(Trajectory(ts, c2w_gt), Trajectory(ts, c2w)).rmse_m
    path_gt = np.linalg.norm(np.diff(c2w_gt[:, :3, 3], axis=0), axis=1).sum()
    assert err < 0.08 * path_gt, (err, path_gt)  # measured 2026-12-24: 5.0 % (the tracked-back frames)
