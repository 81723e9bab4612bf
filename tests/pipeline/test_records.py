"""The host-side run state (rosejax.pipeline.records): one owner per piece, immutable updates."""

import numpy as np

from rosejax.pipeline.records import Keyframe, KeyframeStore, Poses


def _pose(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    T = np.eye(4)
    T[:3, :3] = q * np.sign(np.linalg.det(q))
    T[:3, 3] = rng.normal(size=3)
    return T


def test_poses_keep_each_frame_on_its_keyframe_when_the_keyframes_move():
    rng = np.random.default_rng(0)
    p = Poses.empty(5)
    kf0, kf3 = _pose(rng), _pose(rng)
    p = p.with_frame(0, np.linalg.inv(kf0), 0, kf0)
    p = p.with_frame(1, np.linalg.inv(_pose(rng)), 0, kf0)
    p = p.with_frame(3, np.linalg.inv(kf3), 3, kf3)
    p2 = p.with_frame(4, np.linalg.inv(_pose(rng)), 3, kf3)
    assert not p.ok[4] and p2.ok[4] and p2.ref.tolist() == [0, 0, -1, 3, 3]  # updates return new values
    # move both keyframes by different rigid motions: each frame follows its own keyframe
    M0, M3 = _pose(rng), _pose(rng)
    moved = p2.reanchored([0, 3], np.stack([M0 @ kf0, M3 @ kf3]))
    np.testing.assert_allclose(moved.c2w[1], M0 @ p2.c2w[1], atol=1e-9)
    np.testing.assert_allclose(moved.c2w[4], M3 @ p2.c2w[4], atol=1e-9)
    np.testing.assert_allclose(moved.c2w[3], M3 @ kf3, atol=1e-9)
    np.testing.assert_array_equal(moved.c2w[2], np.eye(4))  # an untracked frame stays put
    assert moved.tracked() == [0, 1, 3, 4]
    # explicit poses (the bundle adjustment's) override
    q = moved.with_poses({1: np.eye(4)})
    np.testing.assert_array_equal(q.c2w[1], np.eye(4))
    np.testing.assert_array_equal(moved.c2w[4], q.c2w[4])


def test_keyframe_store_edits_a_mask_and_optionally_the_confidence():
    ones = np.ones((2, 3), np.float32)
    store = KeyframeStore().added(Keyframe(4, np.zeros((2, 3, 3), np.float32), ones, ones, ones))
    store = store.added(Keyframe(9, np.full((2, 3, 3), 0.5, np.float32), 2 * ones, ones, ones))
    assert store.frames == [4, 9] and store.slot(9) == 1 and store.slot(5) is None and store.get(5) is None
    static = np.array([[1, 0, 1], [1, 1, 0]], np.float32)
    a = store.with_static(9, static, mask_confidence=False)
    b = store.with_static(9, static, mask_confidence=True)
    np.testing.assert_array_equal(a.get(9).static, static)
    np.testing.assert_array_equal(a.get(9).confidence, ones)
    np.testing.assert_array_equal(b.get(9).confidence, static)
    np.testing.assert_array_equal(store.get(9).static, ones)  # the original is untouched
    assert store.get(9).rgb_u8().max() == 128 and store.get(4).rgb_u8().max() == 0


def test_runlog_nested_stages_are_disjoint_and_the_budget_adds_up(monkeypatch):
    from rosejax.pipeline import context as ctxmod

    clock = iter([0.0, 1.0, 4.0, 10.0, 10.0, 12.0])  # refine [0, 10] holds reseed [1, 4]; ba [10, 12]
    monkeypatch.setattr(ctxmod.time, "perf_counter", lambda: next(clock))
    log = ctxmod.RunLog(lambda m: None)
    with log.stage("refine"):
        with log.stage("reseed", "flow"):
            pass
    with log.stage("ba"):
        pass
    assert log.timings["refine"] == 7.0 and log.timings["reseed"] == 3.0 and log.timings["ba"] == 2.0
    assert log.frame_ms["flow"] == [3000.0]
    log.timings["total"] = 12.0
    table, line = log.budget(4)
    assert list(table) == ["refine", "reseed", "ba", "total"]  # largest first, the total last
    assert table["refine"] == {"s": 7.0, "s_per_frame": 1.75} and table["total"]["s_per_frame"] == 3.0
    assert sum(v["s"] for k, v in table.items() if k != "total") == table["total"]["s"]
    assert line.startswith("time budget (s/frame): refine 1.750") and "total 3.000" in line
