"""The self-calibration's pair search over a whole clip and the start of the map where the
parallax is (rosejax.init.focal.search_pairs, rosejax.init.twoview.find_start_pair)."""

import cv2
import numpy as np
import pytest

from rosejax.errors import InputError
from rosejax.geometry.epipolar import intrinsics
from rosejax.init import focal, twoview


class CountingFrames:
    """A lazily read clip that counts the frames read (as the pipeline's loader does)."""

    def __init__(self, frames):
        self.frames, self.reads = list(frames), set()

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        self.reads.add(i)
        return self.frames[i]


def textured(seed=0, size=(96, 128)):
    r = np.random.default_rng(seed)
    return cv2.GaussianBlur(r.uniform(0, 255, (*size, 3)).astype(np.uint8), (0, 0), 2.0)


def test_gaps_grow_geometrically_and_references_cover_the_clip():
    assert focal.search_gaps(100) == [4, 6, 9, 14, 20, 30, 46, 68]
    assert focal.search_gaps(3) == []
    order = focal.coarse_to_fine(9)
    assert sorted(order) == list(range(9)) and order[:3] == [0, 8, 4]
    refs = focal.reference_frames(240, 60)
    assert len(refs) == 60 and len(set(refs)) == 60
    assert min(refs) == 0 and max(refs) == 240 - 1 - focal.SEARCH_MIN_GAP
    # any prefix is spread over the clip: the first 4 references span at least 3/4 of it
    assert max(refs[:4]) - min(refs[:4]) >= 0.74 * 235
    assert focal.reference_frames(4, 60) == []


def test_rotation_from_homography_is_exact():
    K = intrinsics(300.0, 320, 240)
    R = cv2.Rodrigues(np.array([0.05, -0.2, 0.03]))[0]
    H = 3.7 * K @ R @ np.linalg.inv(K)
    np.testing.assert_allclose(twoview.rotation_from_homography(H, K), R, atol=1e-9)
    np.testing.assert_allclose(twoview.rotation_from_homography(-H, K), R, atol=1e-9)


def test_a_clip_without_parallax_fails_in_one_short_line_that_says_what_to_do():
    img = textured()
    frames = CountingFrames([img] * 200)
    with pytest.raises(InputError) as err:
        focal.estimate_focal(frames)
    msg = str(err.value)
    assert "\n" not in msg and len(msg) <= 200, msg
    assert "--set data.calibration=PATH" in msg
    # one reason, not one per pair
    assert msg.count("(") == 1 and msg.count("pairs") == 1, msg
    # the search gives up after SEARCH_STILL_REFS references without a model, not the budget
    # (after the clip's first START_FRAMES frames, tried first)
    n_gaps = len(focal.search_gaps(199))
    assert frames.reads and len(frames.reads) <= focal.START_FRAMES + focal.SEARCH_STILL_REFS * (n_gaps + 1)


def test_explicit_pairs_without_parallax_fail_in_one_short_line():
    img = textured(1)
    with pytest.raises(InputError) as err:
        focal.estimate_focal([img] * 20, [(i, i + g) for i in range(0, 16, 2) for g in (2, 4)])
    assert len(str(err.value)) <= 200 and "data.calibration" in str(err.value)


@pytest.fixture(scope="module")
def slow_start():
    """A synthetic room (128x96, exact intrinsics f = 0.9 W): its first frame held for K frames
    (no camera motion at all), then the camera path."""
    from rosejax.data.synthetic import generate

    seq = generate("static", frames=30, size=(128, 96))
    K = 14
    rgb = [seq.rgb[0]] * K + list(seq.rgb)
    c2w = np.concatenate([np.repeat(seq.c2w[:1], K, 0), seq.c2w])
    return rgb, c2w, seq.K, K


def test_search_finds_the_parallax_after_a_still_start(slow_start):
    """The pairs with parallax come after the still frames, and the focal is right: the views of
    the still frames join the stars at the baseline that fits them (ba.view_scale; with the
    two-view depth ratio it came out 384 px against 115.2)."""
    rgb, _, K_true, hold = slow_start
    frames = CountingFrames(rgb)
    est = focal.estimate_focal(frames, refs=12, max_pairs=60)
    assert est.wide and est.searched <= 60
    # every pair with parallax reaches past the still frames
    assert all(j > hold for _, j in est.wide)
    assert abs(est.focal / K_true[0, 0] - 1) < 0.05, est.focal
    # a search of the clip's first frames only (the old default) finds nothing there
    with pytest.raises(InputError):
        focal.estimate_focal(rgb[:hold])


def test_start_pair_skips_a_still_start_and_bisects_the_gap(slow_start):
    rgb, _, _, hold = slow_start
    first, second, geo = twoview.find_start_pair(rgb, [0, 10], max_gap=16)
    # frame 0 reaches no moving frame within 16 frames (0..hold show one image); frame 10 does
    assert first == 10 and second > hold
    assert focal.pair_rejection(geo, 128) is None
    # bisection: the frame before the partner does not qualify
    from rosejax.backend.tracks import pair_geometry

    try:
        before = focal.pair_rejection(pair_geometry(rgb[first], rgb[second - 1]), 128)
    except InputError as err:
        before = str(err)
    assert before is not None
    with pytest.raises(InputError, match="parallax"):
        twoview.find_start_pair(rgb, [0], max_gap=hold)
