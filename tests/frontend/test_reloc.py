"""rosejax.frontend.reloc: the texture test, the photometric check, the global descriptor, the ORB
and flow pose hypotheses and their judgement against a render (no SLAM run: exact synthetic data)."""

import cv2
import numpy as np
import pytest

from rosejax.data.synthetic import generate
from rosejax.frontend import reloc


@pytest.fixture(scope="module")
def room():
    return generate("static", frames=40, size=(160, 120))


def _pose_error(w2c, truth):
    dR = w2c[:3, :3] @ truth[:3, :3].T
    angle = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(np.linalg.inv(w2c)[:3, 3] - np.linalg.inv(truth)[:3, 3])), angle


def test_black_and_heavily_blurred_frames_have_no_texture(room):
    history = tuple(reloc.texture(room.rgb[i]).sharpness for i in range(10))
    for i in (10, 20, 30):
        assert reloc.textureless(reloc.texture(room.rgb[i]), history, 2.0, 0.2) is None
    black = np.zeros_like(room.rgb[0])
    assert "black" in reloc.textureless(reloc.texture(black), history, 2.0, 0.2)
    blurred = cv2.GaussianBlur(room.rgb[20], (0, 0), 6)
    assert "blur" in reloc.textureless(reloc.texture(blurred), history, 2.0, 0.2)
    # without a history of tracked frames only the contrast decides
    assert reloc.textureless(reloc.texture(blurred), (), 2.0, 0.2) is None


def test_zncc_separates_the_right_view_from_another(room):
    seen = np.ones(room.rgb[0].shape[:2], bool)
    same = reloc.photometric_check(room.rgb[10], room.depth[10], room.rgb[10])
    assert same[0] == 1.0 and same[1] > 0.99
    # exposure does not matter, the view does
    brighter = np.clip(room.rgb[10].astype(np.float32) * 1.3 + 10, 0, 255).astype(np.uint8)
    assert reloc.zncc(reloc.grey(brighter), reloc.grey(room.rgb[10]), seen) > 0.95
    assert reloc.zncc(reloc.grey(room.rgb[39]), reloc.grey(room.rgb[0]), seen) < 0.5
    # a render covering too little of the frame is flat there: 0
    assert reloc.zncc(reloc.grey(room.rgb[0]), reloc.grey(room.rgb[0]), np.zeros_like(seen)) == 0.0


def test_the_global_descriptor_ranks_the_nearest_keyframes_first(room):
    keyframes = [(k, reloc.global_descriptor(room.rgb[k])) for k in range(0, 40, 8)]
    for t, expect in ((1, {0, 8}), (17, {16, 8, 24}), (38, {32, 24})):
        assert reloc.rank_keyframes(reloc.global_descriptor(room.rgb[t]), keyframes, 1)[0] in expect
    assert len(reloc.rank_keyframes(reloc.global_descriptor(room.rgb[0]), keyframes, 3)) == 3


def test_orb_and_flow_hypotheses_recover_the_pose_against_a_keyframe(room):
    K, k, t = room.K, 8, 20
    depth, weight = room.depth[k], np.ones_like(room.depth[k])
    hyp = reloc.orb_hypothesis(reloc.OrbFrame(room.rgb[t], 2000), reloc.OrbFrame(room.rgb[k], 2000), depth, weight,
                               room.c2w[k], K, keyframe=k, threshold_px=1.5, min_inliers=12)
    assert hyp is not None and hyp.via == "orb" and hyp.inliers >= 30
    # whole-pixel ORB keypoints at 160x120, a 3 m deep room: a rough pose (measured 7 cm, 1.3 deg),
    # for the map to refine (the next test)
    dt, angle = _pose_error(hyp.w2c, room.w2c[t])
    assert dt < 0.15 and angle < 3.0
    hyp = reloc.flow_hypothesis(room.rgb[k], room.rgb[k + 3], depth, weight, room.c2w[k], K, keyframe=k,
                                preset="medium")
    assert hyp is not None and hyp.via == "flow"
    dt, angle = _pose_error(hyp.w2c, room.w2c[k + 3])
    assert dt < 0.02 and angle < 0.5
    # no depth: no hypothesis, never a made-up pose
    assert reloc.orb_hypothesis(reloc.OrbFrame(room.rgb[t], 2000), reloc.OrbFrame(room.rgb[k], 2000), depth * 0,
                                weight, room.c2w[k], K, keyframe=k, threshold_px=1.5, min_inliers=12) is None


def test_a_hypothesis_is_refined_and_accepted_or_refused_by_the_map(room):
    K, t = room.K, 20
    # the "map" renders the true scene: the frame nearest to the asked pose (exact for a pose on the path)
    centres = np.linalg.inv(room.w2c)[:, :3, 3]

    def render(w2c):
        c = np.linalg.inv(w2c)[:3, 3]
        i = int(np.argmin(np.linalg.norm(centres - c, axis=1)))
        return room.depth[i], room.rgb[i]

    off = room.w2c[t].copy()
    off[:3, 3] += np.array([0.01, -0.005, 0.0])  # a small error: the flow to the render corrects it
    v = reloc.refine_against_map(render, room.rgb[t], off, K, preset="medium", min_cover=0.3, min_inliers=60,
                                 min_zncc=0.5)
    assert v.accepted and v.zncc > 0.9 and v.inliers >= 60 and v.depth is not None
    assert _pose_error(v.w2c, room.w2c[t])[0] < _pose_error(off, room.w2c[t])[0]
    # a frame from elsewhere (a cut) against the render at the old pose: refused
    far = reloc.refine_against_map(render, room.rgb[39], room.w2c[0], K, preset="medium", min_cover=0.3,
                                   min_inliers=60, min_zncc=0.5)
    assert not far.accepted
    # a map that covers nothing: refused at once
    empty = reloc.refine_against_map(lambda T: (np.zeros_like(room.depth[0]), room.rgb[0] * 0), room.rgb[t],
                                     room.w2c[t], K, preset="medium", min_cover=0.3, min_inliers=60, min_zncc=0.5)
    assert not empty.accepted and empty.cover == 0.0


def test_absurd_settings_are_refused():
    from rosejax.config.schema import RelocSettings
    from rosejax.errors import InputError
    import dataclasses

    good = dataclasses.asdict(RelocSettings())
    reloc.check_settings(good)
    with pytest.raises(InputError, match="reloc.min_zncc"):
        reloc.check_settings({**good, "min_zncc": 2.0})


def test_a_mildly_blurred_frame_is_blurred_but_not_textureless(room):
    history = tuple(reloc.texture(room.rgb[i]).sharpness for i in range(10))
    soft = cv2.GaussianBlur(room.rgb[20], (0, 0), 1.0)
    assert reloc.textureless(reloc.texture(soft), history, 2.0, 0.2) is None
    assert reloc.blurred(reloc.texture(soft), history, 0.8)
    assert not reloc.blurred(reloc.texture(room.rgb[20]), history, 0.8)
    assert not reloc.blurred(reloc.texture(soft), history, 0.0)  # off
    assert not reloc.blurred(reloc.texture(soft), history[:3], 0.8)  # too little history
