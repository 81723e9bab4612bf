"""How lost frames and relocalisations are recorded (frames.txt status, metrics.json) and how the
map segments of the bundle adjustment follow from them (no SLAM run)."""

import dataclasses

import numpy as np

from rosejax.pipeline.outputs import RunResult, frame_status, loss_metrics
from rosejax.pipeline.records import FrontEnd, Keyframe, KeyframeStore, Poses, RunState
from rosejax.pipeline.segments import map_segments, segmented_adjustment


def _result(ok, lost, relocalised):
    return RunResult(sequence=None, camera=None, trajectory=None, frame_ok=np.array(ok), keyframes=[], pool=None,
                     kf_depths=None, kf_c2w=None, mode="monocular", focal_source="calibration", lost=lost,
                     loss_events=[{"frame": lost[0], "reason": "no texture"}] if lost else [], relocalised=relocalised)


def test_status_and_metrics_of_lost_and_relocalised_frames():
    ok = [True, True, False, False, True, True, False, True, False]
    r = _result(ok, [2, 3, 8], [{"frame": 4, "keyframe": 1, "via": "flow", "lost_from": 2, "lost_frames": 2}])
    assert frame_status(r) == ["tracked", "tracked", "lost", "lost", "relocalised", "tracked", "unread", "tracked",
                               "lost"]
    m = loss_metrics(r)
    assert m["lost_count"] == 3 and m["lost_frames"] == [2, 3, 8] and m["lost_ranges"] == ["2-3", "8"]
    assert m["losses"][0]["frame"] == 2 and m["relocalised"][0]["frame"] == 4
    clean = loss_metrics(_result([True] * 3, [], []))
    assert clean == dict(lost_count=0, lost_ranges=[], lost_frames=[], losses=[], relocalised=[])


def _state(keyframes, relocalised):
    z = np.zeros((2, 2), np.float32)
    store = KeyframeStore(tuple(Keyframe(k, np.zeros((2, 2, 3), np.float32), z, z, z + 1) for k in keyframes))
    front = FrontEnd(kf=keyframes[-1], kf_pose=np.eye(4), kf_depth=z, kf_weight=z, prev=(), affine=np.zeros(2),
                     relocalised=tuple(relocalised))
    return RunState(slam=None, capacity=0, camera=None, focal_source="calibration", depth_scale=1.0, keyframes=store,
                    poses=Poses.empty(30), front=front, masker=None)


def test_the_map_is_split_only_at_relocalisations_that_orb_made():
    kfs = [0, 4, 8, 12, 16, 20, 24]
    assert map_segments(_state(kfs, [])) == [list(range(7))]
    flow = {"frame": 12, "keyframe": 8, "via": "flow"}
    assert map_segments(_state(kfs, [flow])) == [list(range(7))]
    orb = {"frame": 16, "keyframe": 12, "via": "orb"}
    assert map_segments(_state(kfs, [flow, orb])) == [[0, 1, 2, 3], [4, 5, 6]]


def test_each_segment_is_adjusted_alone_and_a_short_one_keeps_its_poses():
    kfs = [0, 4, 8, 12, 16]
    s = _state(kfs, [{"frame": 12, "keyframe": 8, "via": "orb"}])
    c2w = np.tile(np.eye(4), (30, 1, 1))
    c2w[:, 0, 3] = np.arange(30)
    s = dataclasses.replace(s, poses=dataclasses.replace(s.poses, c2w=c2w), camera=type("C", (), {"K": np.eye(3)})())
    calls = []

    def adjust(ctx, sub):
        calls.append(sub.keyframes.frames)
        np.testing.assert_allclose(sub.kf_c2w()[0], np.eye(4), atol=1e-12)  # in its first keyframe's frame
        w2c = np.stack([np.linalg.inv(c) for c in sub.kf_c2w()])
        w2c[:, 1, 3] = 5.0  # "adjusted"
        return w2c, np.eye(3) * 2, 0.5, 10, [("star", sub.keyframes.frames[0])], ["st"]

    log = []
    ctx = type("Ctx", (), {"log": staticmethod(log.append)})()
    w2c, K, rms, n_obs, structure, stars = segmented_adjustment(ctx, s, adjust)
    assert calls == [[0, 4, 8]]  # the second segment (12, 16) is too short: its online poses stay
    assert np.all(w2c[:3, 1, 3] == 5.0) and np.allclose(np.linalg.inv(w2c[3])[0, 3], 12)
    assert n_obs == 10 and rms == 0.5 and structure == [("star", 0)] and np.all(K == np.eye(3) * 2)
    assert any("2 map segments" in line for line in log) and any("too short" in line for line in log)


def test_a_segment_away_from_the_origin_is_adjusted_about_its_first_keyframe():
    kfs = [0, 4, 8, 12, 16, 20]
    s = _state(kfs, [{"frame": 12, "keyframe": 8, "via": "orb"}])
    rng = np.random.default_rng(1)
    c2w = np.tile(np.eye(4), (30, 1, 1))
    for i in range(30):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        c2w[i, :3, :3], c2w[i, :3, 3] = q * np.sign(np.linalg.det(q)), rng.normal(size=3) + 10.0
    s = dataclasses.replace(s, poses=dataclasses.replace(s.poses, c2w=c2w), camera=type("C", (), {"K": np.eye(3)})())
    seen = []

    def adjust(ctx, sub):  # adjusts nothing: the poses must come back as they were
        seen.append(sub.kf_c2w()[0])
        return np.stack([np.linalg.inv(c) for c in sub.kf_c2w()]), np.eye(3), 0.5, 10, [], []

    ctx = type("Ctx", (), {"log": staticmethod(lambda m: None)})()
    w2c, *_ = segmented_adjustment(ctx, s, adjust)
    assert len(seen) == 2 and all(np.allclose(c, np.eye(4), atol=1e-9) for c in seen)
    np.testing.assert_allclose(np.stack([np.linalg.inv(T) for T in w2c]), c2w[kfs], atol=1e-9)


def test_a_segment_after_a_relocalisation_is_brought_to_the_maps_scale():
    """The adjustment of the segment after an ORB relocalisation keeps the drifted online scale;
    its first keyframe holds the map's depth (where the render agreed): the segment's poses and
    depths are scaled about that keyframe to match it, the first segment is left as it is."""
    kfs = [0, 4, 8, 12, 16, 20]
    s = _state(kfs, [{"frame": 12, "keyframe": 8, "via": "orb"}])
    map_depth = np.zeros((24, 32), np.float32)
    map_depth[4:20, 4:28] = 2.0  # the map's depth at keyframe 12 (metres), 0: none
    store = KeyframeStore(tuple(Keyframe(k, np.zeros((24, 32, 3), np.float32), map_depth if k == 12 else map_depth * 0,
                                         map_depth * 0, map_depth * 0 + 1) for k in kfs))
    c2w = np.tile(np.eye(4), (30, 1, 1))
    c2w[:, 0, 3] = np.arange(30) * 0.1
    s = dataclasses.replace(s, keyframes=store, poses=dataclasses.replace(s.poses, c2w=c2w),
                            camera=type("C", (), {"K": np.eye(3)})())
    v, u = np.mgrid[2:24:4, 2:32:4]
    pts = np.stack([u.ravel(), v.ravel()], -1).astype(np.float64)

    def adjust(ctx, sub):  # the segment after the cut comes back at half the map's scale
        first = sub.keyframes.frames[0]
        w2c = np.stack([np.linalg.inv(c) for c in sub.kf_c2w()])
        half = 0.5 if first == 12 else 1.0
        w2c[:, :3, 3] *= half
        z = np.full(len(pts), 2.0 * half)
        return w2c, np.eye(3), 0.5, 10, [(first, pts, z, np.ones(len(pts), bool))], []

    log = []
    ctx = type("Ctx", (), {"log": staticmethod(log.append)})()
    w2c, K, rms, n_obs, structure, stars = segmented_adjustment(ctx, s, adjust)
    np.testing.assert_allclose(np.stack([np.linalg.inv(T) for T in w2c]), c2w[kfs], atol=1e-9)
    z12 = [z for ref, _, z, _ in structure if ref == 12][0]
    np.testing.assert_allclose(z12, 2.0)
    assert any("scaled by 2.000" in line for line in log), log


def test_scale_to_map_needs_enough_points():
    from rosejax.pipeline.segments import MIN_SCALE_POINTS, scale_to_map

    n = MIN_SCALE_POINTS - 1
    depth = np.zeros((10, 10), np.float32)
    depth[0, :n] = 3.0  # one point too few with the map's depth
    pts = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0)), -1).reshape(-1, 2)
    st = [(5, pts, np.full(100, 1.5), np.ones(100, bool))]
    assert n < 10 and scale_to_map(depth, st, 5) is None
    pts = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0)), -1).reshape(-1, 2)
    depth[:] = 3.0
    f, n = scale_to_map(depth, [(5, pts, np.full(100, 1.5), np.ones(100, bool))], 5)
    assert n == 100 and f == 2.0
    assert scale_to_map(depth, [(4, pts, np.full(100, 1.5), np.ones(100, bool))], 5) is None
