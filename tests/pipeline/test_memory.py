"""Bounded memory on long clips: the packed mask store, the keyframe store (compact, spilled to
disk beyond the newest keyframes, exact round trips, pickling) and the refinement views under a
memory budget."""

from __future__ import annotations

import pickle
from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np
import pytest

from rosejax.backend.refine import VIEW_DTYPES, compact_view
from rosejax.frontend.masks.store import MaskStore
from rosejax.pipeline.kfstore import HOT_KEYFRAMES, Keyframe, KeyframeStore, SpillFile
from rosejax.pipeline.offline import VIEW_BYTES_PER_PIXEL, refine_frames, refine_views, thinned, view_budget
from rosejax.pipeline.records import Poses, RunState

H, W = 12, 16


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a).view(np.uint8)


def _keyframe(frame: int, rng, *, scaled: bool = True) -> Keyframe:
    u8 = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    rgb = u8.astype(np.float32) / 255.0 if scaled else rng.random((H, W, 3), dtype=np.float32)
    depth = (rng.random((H, W), dtype=np.float32) * 3).astype(np.float32)
    depth[0, :3] = 0.0
    static = (rng.random((H, W)) > 0.2).astype(np.float32)
    conf = rng.random((H, W), dtype=np.float32) * static
    return Keyframe(frame, rgb, depth, conf, static)


def _same(a: Keyframe, b: Keyframe) -> None:
    assert a.frame == b.frame
    for name in ("rgb", "depth", "confidence", "static"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(_bits(x), _bits(y), err_msg=name)  # bit for bit


# --- masks --------------------------------------------------------------------------------------


def test_mask_store_round_trips_masks_packed_with_a_dicts_interface():
    rng = np.random.default_rng(0)
    masks = {t: rng.random((H, W)) > 0.7 for t in (5, 1, 9)}
    store = MaskStore(masks)
    assert list(store) == [5, 1, 9] and len(store) == 3 and 1 in store and 2 not in store
    for t, m in masks.items():
        got = store[t]
        assert got.dtype == bool and got.shape == (H, W)
        np.testing.assert_array_equal(got, m)
    assert store.get(2) is None and store.memory_bytes() == 3 * (H * W // 8)
    got = store[5]
    got[:] = True  # a read is a copy: the store keeps its mask
    np.testing.assert_array_equal(store[5], masks[5])
    copy = store.copy()
    copy[5] = np.ones((H, W), bool)
    np.testing.assert_array_equal(store[5], masks[5])
    assert {**store, 7: masks[1]}.keys() == {5, 1, 9, 7}
    back = pickle.loads(pickle.dumps(store))
    assert list(back) == list(store) and all(np.array_equal(back[t], store[t]) for t in store)
    odd = MaskStore({0: np.arange(6.0).reshape(2, 3), 1: np.zeros((3, 5), bool)})  # not boolean: as given
    np.testing.assert_array_equal(odd[0], np.arange(6.0).reshape(2, 3))
    assert odd[1].shape == (3, 5) and not odd[1].any()


def test_run_state_packs_the_masks_it_is_given():
    rng = np.random.default_rng(1)
    masks = {t: rng.random((H, W)) > 0.5 for t in range(4)}
    s = RunState(slam=None, capacity=0, camera=None, focal_source="calibration", depth_scale=1.0,
                 keyframes=KeyframeStore(), poses=Poses.empty(4), front=None, masker=None, masks=masks)
    assert isinstance(s.masks, MaskStore) and all(np.array_equal(s.masks[t], masks[t]) for t in masks)
    assert s.masks.memory_bytes() * 8 == sum(m.nbytes for m in masks.values())


# --- keyframes ----------------------------------------------------------------------------------


def test_keyframe_store_returns_exactly_what_was_put_in_hot_or_spilled():
    rng = np.random.default_rng(2)
    kfs = [_keyframe(3 * i, rng, scaled=i != 2) for i in range(7)]
    store = KeyframeStore(hot=2)
    for k in kfs:
        store = store.added(k)
    assert store.frames == [k.frame for k in kfs] and len(store) == 7
    assert [h.spilled for h in store.held] == [True] * 5 + [False] * 2
    for k in kfs:
        _same(store.get(k.frame), k)
        np.testing.assert_array_equal(store.rgb_u8(k.frame), k.rgb_u8())
        for name in ("rgb", "depth", "confidence", "static"):
            np.testing.assert_array_equal(_bits(store.array(k.frame, name)), _bits(getattr(k, name)))
    for got, k in zip(store.items, kfs):  # decoded one at a time
        _same(got, k)
    assert store.get(1) is None and store.rgb_u8(1) is None and store.array(1, "rgb") is None
    # in memory: the two newest in full (uint8 image), the others' packed static mask only
    full = H * W * (3 + 4 + 4) + H * W // 8
    unscaled = H * W * 9  # keyframe 2's image is not uint8 / 255: float32 (spilled anyway)
    assert store.memory_bytes() == 2 * full + 5 * (H * W // 8)
    assert store.disk_bytes() == 5 * H * W * (3 + 4 + 4) + unscaled


def test_keyframe_store_mask_edits_match_the_float_products():
    rng = np.random.default_rng(3)
    kfs = [_keyframe(i, rng) for i in range(4)]
    store = KeyframeStore(hot=1)
    for k in kfs:
        store = store.added(k)
    s1 = (rng.random((H, W)) > 0.3).astype(np.float32)
    s2 = (rng.random((H, W)) > 0.3).astype(np.float32)
    soft = rng.random((H, W), dtype=np.float32)  # not 0 / 1: held as given
    a = store.with_static(0, s1, mask_confidence=True).with_static(0, s2, mask_confidence=True)  # spilled
    b = store.with_static(3, s1, mask_confidence=False)  # hot
    c = store.with_static(1, s1, mask_confidence=True).with_static(1, soft, mask_confidence=True)
    np.testing.assert_array_equal(_bits(a.get(0).confidence), _bits(kfs[0].confidence * s1 * s2))
    np.testing.assert_array_equal(a.get(0).static, s2)
    np.testing.assert_array_equal(_bits(b.get(3).confidence), _bits(kfs[3].confidence))
    np.testing.assert_array_equal(b.get(3).static, s1)
    np.testing.assert_array_equal(_bits(c.get(1).confidence), _bits(kfs[1].confidence * s1 * soft))
    np.testing.assert_array_equal(_bits(c.get(1).static), _bits(soft))
    assert c.held[1].spilled and c.memory_bytes() == store.memory_bytes() - H * W // 8 + soft.nbytes
    _same(store.get(0), kfs[0])  # the original store is untouched
    _same(store.get(3), kfs[3])


def test_keyframe_store_pickles_its_spilled_arrays_and_reads_old_pickles():
    rng = np.random.default_rng(4)
    kfs = [_keyframe(i, rng) for i in range(5)]
    store = KeyframeStore(hot=2)
    for k in kfs:
        store = store.added(k)
    store = store.with_static(1, np.ones((H, W), np.float32), mask_confidence=True)
    state = SimpleNamespace(a=store, b=store.added(_keyframe(9, rng)))  # two stores share one spill file
    back = pickle.loads(pickle.dumps(state))
    assert back.a.spill is back.b.spill and back.a.spill is not store.spill
    for k in kfs:
        _same(back.a.get(k.frame), store.get(k.frame))
    assert back.b.frames == [0, 1, 2, 3, 4, 9]
    store.spill.close()  # the copy reads its own file
    _same(back.a.get(0), kfs[0])
    # a store pickled before this layout (Keyframe values in ``items``)
    legacy = KeyframeStore.__new__(KeyframeStore)
    legacy.__setstate__({"items": tuple(kfs[:2])})
    assert legacy.frames == [0, 1] and legacy.hot == HOT_KEYFRAMES
    _same(legacy.get(1), kfs[1])


def test_spill_file_round_trip():
    f = SpillFile()
    a, b = np.arange(12, dtype=np.float32).reshape(3, 4), np.array([[1, 2], [3, 4]], np.uint8)
    ha, hb = f.put(a), f.put(b)
    np.testing.assert_array_equal(hb.load(), b)
    np.testing.assert_array_equal(ha.load(), a)
    assert ha.load().dtype == np.float32 and f.size == a.nbytes + b.nbytes
    g = pickle.loads(pickle.dumps((f, ha)))
    np.testing.assert_array_equal(g[1].load(), a)
    assert g[1].file is g[0]


# --- the refinement views -------------------------------------------------------------------------


def test_view_budget_and_even_thinning():
    assert view_budget(0, 100) is None and view_budget(1, 0) is None
    assert view_budget(1, 2**20 // 10) == 10 and view_budget(1e-9, 100) == 1
    assert thinned([1, 2, 3], 5) == [1, 2, 3] and thinned([1, 2, 3], 0) == []
    t = thinned(list(range(101)), 11)
    assert t == list(range(0, 101, 10))


def test_refinement_frames_under_a_memory_budget():
    kf = [0, 7, 12, 40]
    tracked = list(range(50))
    mib = 2**20
    # no budget, or a large one: the count alone (as before)
    assert refine_frames(kf, tracked, "all", 14, 0.0, mib) == refine_frames(kf, tracked, "all", 14)
    assert refine_frames(kf, tracked, "all", 14, 100.0, mib) == refine_frames(kf, tracked, "all", 14)
    # 10 MiB of 1 MiB views: 10 frames, the keyframes among them, the others evenly spread
    some = refine_frames(kf, tracked, "all", 400, 10.0, mib)
    assert len(some) == 10 and set(kf) <= set(some) and some == sorted(some)
    gaps = np.diff([f for f in some if f not in kf])
    assert gaps.max() - gaps.min() <= 2
    assert refine_frames(kf, tracked, "all", 6, 10.0, mib) == refine_frames(kf, tracked, "all", 6)  # the tighter
    # the keyframes alone over the budget: they are thinned too (a memory bound binds)
    many = list(range(0, 50, 2))
    assert refine_frames(many, tracked, "all", 400, 5.0, mib) == [0, 12, 24, 36, 48]
    assert refine_frames(many, tracked, "keyframes", 400, 5.0, mib) == [0, 12, 24, 36, 48]
    assert refine_frames(many, tracked, "keyframes", 400, 100.0, mib) == many
    assert refine_frames(kf, tracked, "all", 3) == kf  # the count alone keeps every keyframe


def _reference_views(ctx, s, frames):
    """The views as refine_views made them before (lists of arrays, stacked)."""
    rgb, depth, conf, static, w2c, used = [], [], [], [], [], []
    for t in frames:
        k = s.keyframes.get(t)
        if k is not None:
            rgb.append(k.rgb), depth.append(k.depth), conf.append(k.confidence), static.append(k.static)
            w2c.append(np.linalg.inv(s.poses.c2w[t])), used.append(t)
            continue
        img = ctx.view_rgb(t)
        if img is None:
            continue
        used.append(t)
        rgb.append(img.astype(np.float32) / 255.0)
        depth.append(np.zeros((H, W), np.float32)), conf.append(np.zeros((H, W), np.float32))
        m = s.masks.get(t)
        static.append(np.ones((H, W), np.float32) if m is None else (~m).astype(np.float32))
        w2c.append(np.linalg.inv(s.poses.c2w[t]))
    return used, [np.stack(x) for x in (rgb, depth, conf, static)], np.stack(w2c).astype(np.float32)


@pytest.mark.parametrize("max_view_mib", [0.0, 8 * VIEW_BYTES_PER_PIXEL * H * W / 2**20])
def test_refine_views_are_the_stacked_views_of_before(max_view_mib):
    rng = np.random.default_rng(5)
    n = 20
    kf_frames = [0, 6, 13, 19]
    store = KeyframeStore(hot=2)
    for f in kf_frames:
        store = store.added(_keyframe(f, rng))
    store = store.with_static(6, (rng.random((H, W)) > 0.5).astype(np.float32), mask_confidence=True)
    images = {t: rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for t in range(n) if t != 9}  # 9: unreadable
    poses = Poses.empty(n)
    for t in range(n):
        c2w = np.eye(4)
        c2w[:3, 3] = rng.normal(size=3)
        poses = poses.with_frame(t, np.linalg.inv(c2w), t, np.eye(4))
    masks = MaskStore({t: rng.random((H, W)) > 0.8 for t in range(n) if t % 3})
    cfg = {"refine": {"views": "all", "max_views": 400, "max_view_mib": max_view_mib}}
    ctx = SimpleNamespace(size=(W, H), cfg=cfg, view_rgb=images.get)
    s = SimpleNamespace(keyframes=store, poses=poses, masks=masks)
    used, views = refine_views(ctx, s)
    frames = refine_frames(kf_frames, list(range(n)), "all", 400, max_view_mib, VIEW_BYTES_PER_PIXEL * H * W)
    ref_used, ref, ref_w2c = _reference_views(ctx, s, frames)
    assert used == ref_used and (len(frames) == 8 if max_view_mib else 9 not in used and len(used) == n - 1)
    # the views hold the reference compacted (8-bit colour, a half-precision static weight) and give
    # it back in float32 bit for bit: the front end's images are uint8 / 255, its masks 0 / 1
    for name, got, want in zip(("rgb", "depth", "confidence", "static"),
                               (views.rgb, views.depth, views.confidence, views.static), ref):
        assert got.dtype == VIEW_DTYPES[name]
        np.testing.assert_array_equal(_bits(np.asarray(got)), _bits(np.stack([compact_view(name, x) for x in want])))
    for k in range(len(used)):
        for got, want in zip(views.at(k), ref):
            assert got.dtype == jnp.float32
            np.testing.assert_array_equal(_bits(np.asarray(got)), _bits(want[k].astype(np.float32)))
    assert VIEW_BYTES_PER_PIXEL == sum(np.dtype(VIEW_DTYPES[n]).itemsize * (3 if n == "rgb" else 1) for n in VIEW_DTYPES)
    np.testing.assert_array_equal(np.asarray(views.w2c), ref_w2c)


def test_refine_views_rejects_a_negative_budget():
    from rosejax.errors import InputError

    ctx = SimpleNamespace(size=(W, H), cfg={"refine": {"views": "all", "max_views": 4, "max_view_mib": -1.0}},
                          view_rgb=lambda t: None)
    with pytest.raises(InputError, match="refine.max_view_mib"):
        refine_views(ctx, SimpleNamespace(keyframes=KeyframeStore(), poses=Poses.empty(2), masks=MaskStore()))


@pytest.mark.compiled
def test_reseed_and_insertion_compile_once_for_many_point_counts():
    """A long clip's reseed seeds a different number of Gaussians per keyframe: seeding and
    inserting them must not compile anew for each count (a compile cache that grows with the
    clip was the peak memory of a 1,500-frame run)."""
    import jax
    import jax.monitoring

    from rosejax.backend.reseed import seed_from_depth
    from rosejax.core.state import add_gaussians, empty_pool

    compiles = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda name, *_a, **_k: compiles.append(name) if name == "/jax/core/compile/backend_compile_duration" else None)
    rng = np.random.default_rng(0)
    K = np.array([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
    pool = empty_pool(4096, 1)

    def seed_and_add(pool, n_invalid):
        rgb = rng.integers(0, 256, (1, H, W, 3), dtype=np.uint8)
        depth = rng.random((1, H, W), dtype=np.float32) + 1.0
        invalid = np.zeros((1, H, W), bool)
        invalid.reshape(-1)[:n_invalid] = True
        g = seed_from_depth(rgb, depth, invalid, np.eye(4)[None], K, 1)
        assert g.count == H * W - n_invalid
        np.testing.assert_allclose(np.asarray(g.means)[:, 2], depth.reshape(-1)[n_invalid:], rtol=1e-6)
        return add_gaussians(pool, g, anchor=0)

    for n_invalid in (70, 75):  # warm: the insertion of a 128-row pad (into a fresh, then a jitted pool)
        pool = seed_and_add(pool, n_invalid)
    before = len(compiles)
    for n_invalid in (65, 66, 67, 71, 80, 90):  # 102-127 points: one pad size
        pool = seed_and_add(pool, n_invalid)
    assert len(compiles) == before, compiles[before:]
    assert int(np.asarray(pool.active).sum()) == 8 * H * W - sum((70, 75, 65, 66, 67, 71, 80, 90))
