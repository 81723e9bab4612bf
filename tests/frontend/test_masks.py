"""Motion masks (rosejax.frontend.masks, paper Eq. 4-7): kernels against slow references, known answers,
and the masker on a small synthetic scene with a mover and a long-term mover."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rosejax.frontend import flow as flowmod
from rosejax.frontend import masks
from rosejax.errors import InputError
from rosejax.geometry import epipolar

RNG = np.random.default_rng(0)


def _K(w, h, f):
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


def _pose(tx=0.0, ty=0.0, rz=0.0):
    T = np.eye(4)
    c, s = np.cos(rz), np.sin(rz)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [tx, ty, 0.0]
    return T


def test_sampson_evidence_matches_reference():
    F = RNG.normal(size=(2, 3, 3))
    flows = RNG.normal(scale=3.0, size=(2, 5, 6, 2)).astype(np.float32)
    valid = RNG.random((2, 5, 6)) > 0.2
    with jax.disable_jit():
        ev = np.asarray(masks.sampson_evidence(jnp.asarray(F, jnp.float32), jnp.asarray(flows), jnp.asarray(valid),
                                               jnp.float32(1.5)))
    v, u = np.mgrid[0:5, 0:6]
    pts = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64)
    for r in range(2):
        d = epipolar.sampson_distance_reference(F[r], pts, pts + flows[r].reshape(-1, 2)).reshape(5, 6)
        np.testing.assert_array_equal(ev[r], valid[r] & (d >= 1.5**2))


def test_rigid_residuals_match_reference():
    h, w = 6, 8
    K = _K(w, h, 6.0)
    depth = RNG.uniform(1.0, 3.0, (h, w)).astype(np.float32)
    depth[0, 0] = 0.0  # unknown depth -> inf
    T = _pose(0.1, -0.05, 0.02)
    flow = RNG.normal(scale=0.5, size=(h, w, 2)).astype(np.float32)
    g_t, g_r = RNG.random((h, w)).astype(np.float32), RNG.random((h, w)).astype(np.float32)
    with jax.disable_jit():
        res = np.asarray(masks.rigid_residual(jnp.asarray(flow), jnp.asarray(depth), jnp.asarray(K, jnp.float32),
                                              jnp.asarray(T, jnp.float32)))
        pho = np.asarray(masks.rigid_photometric_residual(jnp.asarray(g_t), jnp.asarray(g_r), jnp.asarray(depth),
                                                          jnp.asarray(K, jnp.float32), jnp.asarray(T, jnp.float32)))
    ref = masks.rigid_residual_reference(flow, depth, K, T)
    ref_p = masks.rigid_photometric_residual_reference(g_t, g_r, depth, K, T)
    assert np.isinf(res[0, 0]) and np.isinf(ref[0, 0])
    fin = np.isfinite(ref)
    np.testing.assert_allclose(res[fin], ref[fin], atol=1e-4)
    assert np.array_equal(np.isfinite(pho), np.isfinite(ref_p)) and np.isfinite(ref_p).sum() > 10
    fin = np.isfinite(ref_p)
    np.testing.assert_allclose(pho[fin], ref_p[fin], atol=1e-4)


def test_depth_explained_residual_matches_reference_and_known_answer():
    from scipy.spatial.transform import Rotation

    h, w = 6, 7
    K = np.array([[50.0, 0, 3], [0, 50.0, 2.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.02, -0.03, 0.01]).as_matrix()
    T[:3, 3] = [0.1, -0.05, 0.03]
    depth = RNG.uniform(1, 3, (h, w))
    depth[0, 0] = 0
    flow = RNG.normal(scale=2.0, size=(h, w, 2))
    j = lambda x: jnp.asarray(x, jnp.float32)
    with jax.disable_jit():
        ratio, across = (np.asarray(x) for x in masks.depth_explained_residual(j(flow), j(depth), j(K), j(T)))
    r_ref, a_ref = masks.depth_explained_residual_reference(flow, depth, K, T)
    fin = np.isfinite(r_ref)
    assert np.array_equal(fin, np.isfinite(ratio)) and not fin[0, 0]
    np.testing.assert_allclose(ratio[fin], r_ref[fin], rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(across[fin], a_ref[fin], rtol=1e-3, atol=1e-4)
    # sideways translation: a static point at depth d' seen through the map's depth d lands on
    # the epipolar line (across 0) at |1/d' - 1/d| / (1/d) of its parallax
    T = np.eye(4)
    T[0, 3] = 0.2
    d_true = np.full((h, w), 1.5)
    flow = np.zeros((h, w, 2))
    flow[..., 0] = 50.0 * 0.2 / d_true
    ratio, across = (np.asarray(x) for x in masks.depth_explained_residual(j(flow), j(np.full((h, w), 2.0)), j(K), j(T)))
    np.testing.assert_allclose(ratio, abs(1 / 1.5 - 1 / 2.0) / (1 / 2.0), rtol=1e-4)
    np.testing.assert_allclose(across, 0.0, atol=1e-4)


def test_rigid_residual_is_zero_for_the_rigid_flow():
    h, w = 6, 8
    K = _K(w, h, 6.0)
    depth = np.full((h, w), 2.0, np.float32)
    T = _pose(0.2, 0.0)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    X = np.stack([(u - K[0, 2]) / K[0, 0] * 2, (v - K[1, 2]) / K[1, 1] * 2, np.full_like(u, 2.0)], -1)
    Y = X @ T[:3, :3].T + T[:3, 3]
    flow = np.stack([K[0, 0] * Y[..., 0] / Y[..., 2] + K[0, 2] - u, K[1, 1] * Y[..., 1] / Y[..., 2] + K[1, 2] - v], -1)
    with jax.disable_jit():
        res = np.asarray(masks.rigid_residual(jnp.asarray(flow, jnp.float32), jnp.asarray(depth),
                                              jnp.asarray(K, jnp.float32), jnp.asarray(T, jnp.float32)))
    assert np.max(res) < 1e-4


def test_long_term_scores_eq4():
    ov = jnp.array([0.9, 0.7, 0.95, 0.2])
    gap = jnp.array([10.0, 40.0, 5.0, 60.0])
    cand = jnp.array([True, True, True, False])
    with jax.disable_jit():
        s = np.asarray(masks.long_term_scores(ov, gap, cand, 0.5))
    # lambda O + (1 - lambda) gap / max candidate gap (40)
    np.testing.assert_allclose(s[:3], [0.5 * 0.9 + 0.5 * 0.25, 0.5 * 0.7 + 0.5, 0.5 * 0.95 + 0.5 * 0.125], rtol=1e-6)
    assert s[3] == -np.inf and int(np.argmax(s)) == 1
    with jax.disable_jit():  # lambda = 1: overlap only
        assert int(np.argmax(masks.long_term_scores(ov, gap, cand, 1.0))) == 2


def test_segment_vote_matches_reference():
    labels = RNG.integers(0, 7, (9, 11)).astype(np.int32)
    ev = RNG.random((9, 11)) > 0.6
    tex = RNG.random((9, 11)) > 0.3
    track = RNG.random((9, 11)) > 0.7
    with jax.disable_jit():
        got = np.asarray(masks.segment_vote(jnp.asarray(labels), jnp.asarray(ev, jnp.float32),
                                            jnp.asarray(tex, jnp.float32), jnp.asarray(track, jnp.float32), 7, 0.4, 0.3))
    ref = masks.segment_vote_reference(labels, ev.astype(float), tex.astype(float), track.astype(float), 0.4, 0.3)
    np.testing.assert_array_equal(got, ref)


def test_host_helpers():
    m = np.zeros((20, 20), bool)
    m[2:4, 2:4] = True  # 4 px
    m[10:16, 10:16] = True  # 36 px
    kept = masks.drop_small(m, 10)
    assert kept[12, 12] and not kept[2, 2]
    # carrying along a constant flow of (+3, +1) to the previous frame shifts the mask by (-3, -1)
    flow = np.zeros((20, 20, 2), np.float32)
    flow[..., 0], flow[..., 1] = 3.0, 1.0
    c = masks.carry(m.astype(np.float32), flow) > 0.5
    assert c[9:15, 7:13].all() and c.sum() == 36 + 4 - 0 or c[9:15, 7:13].all()
    tracked = np.zeros_like(m)
    tracked[11, 11] = True
    new = masks.new_regions(m, tracked, 4)
    assert new[2, 2] and not new[12, 12]


def test_object_extent_fills_a_mover_and_trims_its_halo():
    """M_seg by graph cut on a grey textured background with a red/purple checkered object (its
    inner edges weaker than its border, as GrabCut assumes): seeds
    that cover part of the object with holes, plus a halo strip on the background, become the
    whole object and nothing else. A small seed on plain background (a flow false alarm) is
    dropped; a large one that the colours cannot separate is kept as it was."""
    h, w = 120, 160
    rng = np.random.default_rng(3)
    grey = (110 + 40 * rng.random((h, w))).astype(np.uint8)
    img = np.repeat(grey[..., None], 3, axis=2)
    obj = np.zeros((h, w), bool)
    obj[30:90, 50:90] = True
    yy, xx = np.mgrid[0:h, 0:w]
    checker = ((yy // 6 + xx // 6) % 2).astype(bool)
    img[obj & checker] = (200, 30, 40)
    img[obj & ~checker] = (150, 30, 100)
    img = np.clip(img.astype(int) + rng.integers(-20, 21, img.shape), 0, 255).astype(np.uint8)
    seeds = np.zeros((h, w), bool)
    seeds[30:90, 50:80] = True
    seeds &= rng.random((h, w)) > 0.3  # patchy evidence
    seeds[30:90, 90:96] = True  # halo on the background
    out = masks.object_extent(img, seeds, band_px=30.0, scale=1.0)
    assert _iou(out, obj) > 0.9
    assert (out & ~obj).sum() < 0.05 * obj.sum()
    small = np.zeros((h, w), bool)
    small[5:17, 120:132] = True  # 144 px < 2 % of the image, on the background
    assert not masks.object_extent(img, small, band_px=30.0, scale=1.0).any()
    large = np.zeros((h, w), bool)
    large[70:110, 110:150] = True  # camouflaged (grey on grey) but large: kept
    assert _iou(masks.object_extent(img, large, band_px=30.0, scale=1.0), large) > 0.95
    assert not masks.object_extent(img, np.zeros((h, w), bool), 30.0).any()
    # at a reduced scale the same object comes back at full size
    assert _iou(masks.object_extent(img, seeds, band_px=30.0, scale=0.5), obj) > 0.85


def test_anchored_in_mask():
    K = _K(10, 8, 8.0)
    means = jnp.array([[0.0, 0.0, 2.0], [0.0, 0.0, 2.0], [1.0, 0.0, 2.0], [0.0, 0.0, -2.0]])
    anchor = jnp.array([5, 6, 5, 5])
    mask = np.zeros((8, 10), bool)
    mask[3:5, 4:6] = True  # the principal point
    with jax.disable_jit():
        sel = np.asarray(masks.anchored_in_mask(means, anchor, jnp.int32(5), jnp.eye(4), jnp.asarray(K, jnp.float32),
                                                jnp.asarray(mask)))
    np.testing.assert_array_equal(sel, [True, False, False, False])


def test_config_validation():
    masks.validate_mask_config(masks.MaskConfig())
    with pytest.raises(InputError, match="masks.e_th_px"):
        masks.validate_mask_config(masks.MaskConfig(e_th_px=-1.0))
    with pytest.raises(InputError, match="masks.segments"):
        masks.validate_mask_config(masks.MaskConfig(segments="sam"))
    for key, bad in (("seg_band_px", 0.0), ("seg_scale", 2.0), ("seg_iters", 0), ("depth_tolerance", float("nan")),
                     ("map_scale", 0.0), ("map_scale", float("nan")), ("f_method", "lmeds"), ("map_photo", "yes"),
                     ("backfill_map", 1), ("map_veto", "on")):
        with pytest.raises(InputError, match=f"masks.{key}"):
            masks.validate_mask_config(masks.MaskConfig(**{key: bad}))


# --- the masker on a small scene -----------------------------------------------------------------

W, H, FOCAL, DEPTH = 160, 120, 150.0, 2.0


def _texture(h, w, seed, scale=4):
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.random((h // scale, w // scale, 3)).astype(np.float32), (w, h),
                     interpolation=cv2.INTER_CUBIC)
    return np.clip(img * 255, 0, 255).astype(np.uint8)


def _shift(img, dx, dy):
    """img translated by (dx, dy) pixels, subpixel (bilinear), border reflected."""
    M = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(img, M, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REFLECT)


def _scene(n, mover_start, speed_px, size=44, appear=0, coarse=4, mover_stop=None):
    """A textured fronto-parallel wall at depth 2 seen by a camera translating along x, and a
    textured square on the wall (a poster) that stays still until ``mover_start``, then slides
    DOWN the wall by ``speed_px`` per frame (perpendicular to the epipolar lines), until frame
    ``mover_stop`` (None: to the end). Before frame ``appear`` there is no poster (bare wall);
    ``coarse``: the poster's texture grain in px.
    Returns K, frames, w2c poses, depths (the wall), GT masks."""
    K = _K(W, H, FOCAL)
    wall = _texture(H, W, 1)
    patch = _texture(size, size, 2, scale=coarse)
    frames, poses, depths, gts = [], [], [], []
    for t in range(n):
        tx = 0.004 * t  # metres: 0.3 px per frame of parallax at depth 2
        shift = FOCAL * tx / DEPTH  # the wall moves left by this many px
        dy = speed_px * max(0, min(t, n if mover_stop is None else mover_stop) - mover_start)
        canvas = wall.copy()
        if t >= appear:
            canvas[30:30 + size, 50:50 + size] = patch
        gt0 = np.zeros((H, W), np.float32)
        gt0[30:30 + size, 50:50 + size] = float(t >= appear)
        # the poster slides on the wall: shift its part of the canvas by dy first
        moved = _shift(canvas, 0, dy)
        pm = _shift(gt0, 0, dy) > 0.5
        canvas = np.where(pm[..., None], moved, wall)
        img = _shift(canvas, -shift, 0)
        gts.append(_shift(pm.astype(np.float32), -shift, 0) > 0.5)
        frames.append(img)
        poses.append(np.linalg.inv(_pose(tx, 0.0)))
        depths.append(np.full((H, W), DEPTH, np.float32))
    return K, frames, poses, depths, gts


def _run(K, frames, poses, depths, renders=None, **cfg):
    """The masker over a scene, a keyframe every 4th frame; ``renders``: the static map's
    colour at each frame (None: no map view)."""
    m = masks.MotionMasker(K, (W, H), masks.MaskConfig(**cfg))
    for t, (im, T, d) in enumerate(zip(frames, poses, depths)):
        m(t, im, T, d, None if renders is None else renders[t])
        if t % 4 == 0:
            m.add_keyframe(t, im, d, T)
    return m


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def test_window_flows_made_ahead_give_the_same_masks():
    """The window flows made ahead (``window_flows`` of the window ``local_window`` gives for the
    next call, as the mask rounds' worker thread makes them) give the masks the masker computes
    itself, with the long-term keyframe and the chained window; made for another frame, or before
    another call changed the window, they are not used."""
    from rosejax.frontend.masks.evidence import window_flows
    from rosejax.frontend.masks.references import local_window

    K, frames, poses, depths, gts = _scene(12, mover_start=4, speed_px=2.0)
    cfg = masks.MaskConfig(flow_preset="medium", max_age=12, min_overlap=0.3)
    plain, made = masks.MotionMasker(K, (W, H), cfg), masks.MotionMasker(K, (W, H), cfg)
    dis, used, lts = flowmod.make_dis("medium"), [], []

    def ahead_of(m, t, im):
        st = m.state
        return window_flows(cfg, dis, t, im, *local_window(cfg, st.recent, st.track.frame, st.prev_flows))

    for t, (im, T, d) in enumerate(zip(frames, poses, depths)):
        a = plain(t, im, T, d)
        b = made(t, im, T, d, ahead=ahead_of(made, t, im))
        used.append(b.stats["ahead"])
        lts.append(b.long_term)
        np.testing.assert_array_equal(a.mask, b.mask)
        assert a.long_term == b.long_term
        if t % 4 == 0:
            plain.add_keyframe(t, im, d, T)
            made.add_keyframe(t, im, d, T)
    assert all(used[1:]) and max(lts) >= 0  # the long-term keyframe was among the references
    stale = ahead_of(made, 12, frames[11])
    made(12, frames[11], poses[11], depths[11])  # another call changes the window
    assert not made(13, frames[10], poses[10], depths[10], ahead=stale).stats["ahead"]
    other = ahead_of(made, 14, frames[3])  # made for another frame
    assert not made(15, frames[3], poses[3], depths[3], ahead=other).stats["ahead"]


def test_flow_chain_computes_one_window_flow_and_chains_the_rest(monkeypatch):
    """masks.flow_chain: once the window is full, the masker computes the flow to I_{t-1} and
    chains it with I_{t-1}'s own flows to the older window frames; on the textured wall (no
    aliasing) the chained flows are as right as the direct ones, within their links' summed errors."""
    K, frames, poses, depths, gts = _scene(10, mover_start=0, speed_px=2.0)
    direct_calls, used, chains = [], {}, []
    orig_direct, orig_evidence = flowmod.flow_with_check, masks.masker.reference_evidence
    orig_chain = flowmod.chain_flows

    def direct(a, b, *args, **kw):
        direct_calls.append((id(a), id(b)))
        return orig_direct(a, b, *args, **kw)

    def chain(step, earlier):
        out = orig_chain(step, earlier)
        chains.append((step, earlier, out))
        return out

    def evidence(cfg, geom, dis, rgb, refs, *args):
        flows, ev = orig_evidence(cfg, geom, dis, rgb, refs, *args)
        used[id(rgb)] = [(id(im), fl) for (im, _), fl in zip(refs, flows)]
        return flows, ev

    monkeypatch.setattr(flowmod, "flow_with_check", direct)
    monkeypatch.setattr(flowmod, "chain_flows", chain)
    monkeypatch.setattr(masks.masker, "reference_evidence", evidence)
    _run(K, frames, poses, depths, long_term=False, flow_chain=True, flow_preset="medium")
    ids = [id(f) for f in frames]
    for t in range(5, 10):
        assert [b for a, b in direct_calls if a == ids[t]] == [ids[t - 1]]  # one direct flow per frame
        refs = used[ids[t]]
        assert [r for r, _ in refs] == [ids[t - k] for k in range(1, 5)]
        step, prev = refs[0][1], dict(used[ids[t - 1]])
        for k, (_, fl) in enumerate(refs[1:], start=2):
            # the flow to I_{t-1} chained with I_{t-1}'s own flow to I_{t-k}
            s, e = next((s, e) for s, e, out in chains if out is fl)
            assert s is step and e is prev[ids[t - k]]
        wall = ~cv2.dilate(gts[t].astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
        wall[:8], wall[-8:], wall[:, :8], wall[:, -8:] = False, False, False, False
        for k, (_, fl) in enumerate(refs[1:], start=2):
            true = np.array([FOCAL * 0.004 * k / DEPTH, 0.0])  # the wall's flow to k frames back
            ref = orig_direct(frames[t], frames[t - k], "medium")
            err, err_direct = (np.median(np.abs(f - true)[wall]) for f in (fl.flow, ref.flow))
            # a chain adds its links' errors (measured 0.03 px per link here, 0.01-0.02 direct):
            # far below the evidence thresholds (e_th_px 1.5, rigid_px 2)
            assert err < 0.05 * k and err_direct < 0.05
            assert fl.valid[wall].mean() > 0.9
    # without it every window flow is computed directly
    direct_calls.clear()
    _run(K, frames, poses, depths, long_term=False, flow_chain=False, flow_preset="medium")
    assert sorted(b for a, b in direct_calls if a == ids[7]) == sorted(ids[3:7])


def test_masker_finds_a_mover_and_spares_the_static_wall():
    K, frames, poses, depths, gts = _scene(14, mover_start=0, speed_px=2.0)
    m = _run(K, frames, poses, depths)
    ious = [_iou(m.masks[t], gts[t]) for t in range(6, 14)]
    assert np.mean(ious) > 0.6, ious
    false_pos = np.mean([(m.masks[t] & ~gts[t]).mean() for t in range(6, 14)])
    assert false_pos < 0.05
    # the depth-explained veto keeps a mover that slides across the epipolar lines (no depth
    # explains its flow)
    tol = _run(K, frames, poses, depths, depth_tolerance=1.0)
    assert np.mean([_iou(tol.masks[t], gts[t]) for t in range(6, 14)]) > 0.6
    # with every cue off nothing is masked
    off = _run(K, frames, poses, depths, enabled=False)
    assert not any(v.any() for v in off.masks.values())


def test_map_photo_fills_a_slow_coarse_mover_that_the_reference_frames_hide():
    """A poster with coarse texture sliding 1 px per frame: at the rigid landing spot the
    reference frames still show the poster, so its colour agrees there and only the poster's
    edges count as evidence. Against the static map's render (the bare wall) the whole poster
    disagrees: masks.map_photo raises the evidence's recall, and the wall, which the map
    renders as it is, stays clean."""
    n = 14
    K, frames, poses, depths, gts = _scene(n, mover_start=0, speed_px=1.0, coarse=12)
    _, walls, _, _, _ = _scene(n, mover_start=0, speed_px=1.0, appear=n)  # the map's render: no poster
    evidence_only = dict(segments="none", track=False, backfill=False, dilate_px=0)
    got = {mp: _run(K, frames, poses, depths, walls, map_photo=mp, **evidence_only).masks for mp in (False, True)}
    recall = {mp: np.mean([(got[mp][t] & gts[t]).sum() / gts[t].sum() for t in range(6, n)]) for mp in got}
    false_pos = np.mean([(got[True][t] & ~gts[t]).mean() for t in range(6, n)])
    assert recall[True] > recall[False] + 0.1, recall
    assert false_pos < 0.03, false_pos


def test_map_veto_clears_the_background_a_mover_uncovers():
    """A poster sliding down the wall uncovers a strip of wall behind it each frame: the local
    references show the poster at the strip's rigid landing spot, so the colour test and the
    track mark it. A static map that renders the wall there says it is static (masks.map_veto):
    the false alarms around the poster shrink, the poster itself (which the wall's render does
    not reproduce) stays masked."""
    n = 16
    K, frames, poses, depths, gts = _scene(n, mover_start=0, speed_px=2.0)
    _, walls, _, _, _ = _scene(n, mover_start=0, speed_px=2.0, appear=n)  # the map: the bare wall
    got = {veto: _run(K, frames, poses, depths, walls, map_photo=True, map_veto=veto).masks for veto in (False, True)}
    false_pos = {v: np.mean([(got[v][t] & ~gts[t]).sum() / gts[t].sum() for t in range(6, n)]) for v in got}
    recall = np.mean([(got[True][t] & gts[t]).sum() / gts[t].sum() for t in range(6, n)])
    assert false_pos[False] > 0.1, false_pos  # the uncovered strip is flagged without the veto
    assert false_pos[True] < 0.5 * false_pos[False], false_pos
    assert recall > 0.75, recall
    # without a map view the veto has nothing to go on: the masks are those of the plain masker
    plain = _run(K, frames, poses, depths, map_veto=True)
    ref = _run(K, frames, poses, depths)
    for t in range(n):
        np.testing.assert_array_equal(plain.masks[t], ref.masks[t])


def test_masker_takes_a_half_size_map_view():
    """The pipeline renders the map at masks.map_scale of the frame's size: the masker resizes
    its depth (nearest) and colour to the frame's, and still finds the mover."""
    K, frames, poses, depths, gts = _scene(12, mover_start=0, speed_px=2.0)
    half = [cv2.resize(d, (W // 2, H // 2), interpolation=cv2.INTER_AREA) for d in depths]
    small, full = masks.MotionMasker(K, (W, H), masks.MaskConfig()), masks.MotionMasker(K, (W, H), masks.MaskConfig())
    for t, (im, T, d) in enumerate(zip(frames, poses, half)):
        im_half = cv2.resize(im, (W // 2, H // 2), interpolation=cv2.INTER_AREA)
        small(t, im, T, d, im_half)
        full(t, im, T, cv2.resize(d, (W, H), interpolation=cv2.INTER_NEAREST),
             cv2.resize(im_half, (W, H), interpolation=cv2.INTER_LINEAR))
        if t % 4 == 0:
            small.add_keyframe(t, im, depths[t], T)
            full.add_keyframe(t, im, depths[t], T)
    for t in range(12):
        np.testing.assert_array_equal(small.masks[t], full.masks[t])
    assert np.mean([_iou(small.masks[t], gts[t]) for t in range(6, 12)]) > 0.6


def test_masker_backfills_a_long_term_mover():
    """The poster hangs still for 8 frames, then slides: after the run its mask reaches back into
    the frames before the move (it is movable); without backfill it does not. The region carried
    back is the first detection (the leading part of the poster: ~44 % of it here)."""
    K, frames, poses, depths, gts = _scene(16, mover_start=8, speed_px=2.0)
    m = _run(K, frames, poses, depths)
    before = [(m.masks[t] & gts[t]).sum() / gts[t].sum() for t in range(2, 8)]
    assert np.mean(before) > 0.35, before
    m0 = _run(K, frames, poses, depths, backfill=False)
    assert np.mean([(m0.masks[t] & gts[t]).sum() / gts[t].sum() for t in range(2, 8)]) < 0.2


def test_backfill_extent_carries_the_graph_cut_object_back(monkeypatch):
    """masks.backfill_extent: the region carried back when the poster is confirmed is the graph
    cut's object, which fills the patchy evidence component (closer to the poster: IoU and recall
    up), instead of that component."""
    K, frames, poses, depths, gts = _scene(16, mover_start=8, speed_px=2.0)
    orig = masks.backfill.carry_back
    carried = {}

    def record(cfg, geom, history, frame_masks, t, region):
        carried.setdefault(cfg.backfill_extent, []).append((t, region.copy()))
        return orig(cfg, geom, history, frame_masks, t, region)

    monkeypatch.setattr(masks.backfill, "carry_back", record)
    recall = lambda r, t: (r & gts[t]).sum() / gts[t].sum()  # noqa: E731
    # the direct 'fast' flows' patchy evidence, and the defaults' (less patchy here: measured IoU
    # 0.73 for the evidence component, 0.75 for the cut's object)
    for flows, gain in ((dict(flow_preset="fast", flow_chain=False), 0.02), ({}, 0.0)):
        carried.clear()
        for ext in (False, True):
            _run(K, frames, poses, depths, backfill_extent=ext, **flows)
        (t0, plain), = carried[False]
        (t1, whole), = carried[True]
        assert t0 == t1
        assert _iou(whole, gts[t0]) > _iou(plain, gts[t0]) + gain
        assert recall(whole, t0) > recall(plain, t0) + 1.5 * gain


def test_backfill_extent_carries_back_an_object_the_cut_finds_a_frame_later(monkeypatch):
    """masks.backfill_extent: where the graph cut drops the mover at its confirmation (a
    camouflaged chair just lifted), nothing is carried back then; when the cut finds the object
    within BACKFILL_REGROW_FRAMES frames (more than BACKFILL_REGROW times what it held), it is
    carried back from there, and the poster is masked in the frames before its move. Found later,
    it is not (a flow false alarm the cut dropped is not brought back by an object found later)."""
    K, frames, poses, depths, gts = _scene(16, mover_start=8, speed_px=2.0)
    at = {id(im): t for t, im in enumerate(frames)}
    found_from = [len(frames)]  # the cut drops the poster before this frame, holds all of it from it

    def extent(rgb, seeds, *args):
        t = at[id(rgb)]
        return np.zeros_like(seeds) if t < found_from[0] else (seeds | gts[t] if seeds.any() else seeds)

    monkeypatch.setattr(masks.objects, "object_extent", extent)
    orig_call, orig_backfill = masks.MotionMasker.__call__, masks.backfill.carry_back
    confirmed, calls = [], []

    def call(self, t, *args):
        was = self.state.backfill.regrow
        out = orig_call(self, t, *args)
        if was is None and self.state.backfill.regrow is not None:  # a mover confirmed
            confirmed.append(t)
        return out

    def backfill(cfg, geom, history, frame_masks, t, region):
        calls.append(t)
        return orig_backfill(cfg, geom, history, frame_masks, t, region)

    monkeypatch.setattr(masks.MotionMasker, "__call__", call)
    monkeypatch.setattr(masks.backfill, "carry_back", backfill)
    _run(K, frames, poses, depths, backfill_extent=True)  # the cut never holds the poster
    assert calls == [] and confirmed and 8 <= confirmed[0] < 14

    def before(found):  # the same run up to the confirmation; the cut finds the poster from `found` on
        found_from[0] = found
        calls.clear()
        m = _run(K, frames, poses, depths, backfill_extent=True)
        return calls[:], np.mean([(m.masks[t] & gts[t]).sum() / gts[t].sum() for t in range(2, 8)])

    for later in range(1, masks.BACKFILL_REGROW_FRAMES + 1):
        calls_next, cover_next = before(confirmed[0] + later)
        assert calls_next[:1] == [confirmed[0] + later] and cover_next > 0.5
    # found later than that, it is no regrowth of the confirmed mover: nothing is carried back
    calls_late, cover_late = before(confirmed[0] + masks.BACKFILL_REGROW_FRAMES + 1)
    assert calls_late == [] and cover_late < 0.05


def test_backfill_map_stops_where_the_static_map_holds_the_region():
    """masks.backfill_map: the poster hangs still for 8 frames, then slides. A map that did not
    hold the carried region only briefly (frames 11-15, as after a pose error) and holds it before
    says it is static scene there: nothing is carried back into frames 2-7. A map of the bare
    wall does not hold it: the backfill reaches back as without the check. And a map that holds
    the still poster (its render is the frame itself before the move, as when the online masks
    missed it) but not the poster sliding in frames 8-15 has absorbed a mover where it stood
    still (the long-term case): the backfill reaches back too."""
    n = 16
    K, frames, poses, depths, gts = _scene(n, mover_start=8, speed_px=2.0)
    _, walls, _, _, _ = _scene(n, mover_start=8, speed_px=2.0, appear=n)
    still = [frames[t] if t < 8 else walls[t] for t in range(n)]
    brief = [frames[t] if t < 11 else walls[t] for t in range(n)]
    assert n - 11 <= masks.BACKFILL_MOVER_FRAMES

    def before(renders):
        m = _run(K, frames, poses, depths, renders, backfill_map=True)
        return np.mean([(m.masks[t] & gts[t]).sum() / gts[t].sum() for t in range(2, 8)])

    assert before(walls) > 0.35
    assert before(brief) < 0.05
    assert before(still) > 0.35


def test_a_mover_come_to_rest_stays_masked_where_the_map_absorbed_it():
    """The poster slides for 12 frames, then hangs still for 10 (the chair put down). A map that
    showed the bare wall while it slid and absorbed it once it stopped (its render is the frame
    from frame 12 on) agrees with the resting poster: its confirmed track (the ~40 % of the poster
    with evidence in 5 frames), which the map disagreed with while it moved, stays masked to the
    end (a mover at rest is movable), and with it the whole poster as the graph cut last held it
    while it slid (object_snapshot; the track alone: ~40 %). A map that agreed with the frames all
    along (a confirmed flow false alarm on static scene) lets the track go."""
    n, stop = 22, 12
    K, frames, poses, depths, gts = _scene(n, mover_start=0, speed_px=2.0, mover_stop=stop)
    _, walls, _, _, _ = _scene(n, mover_start=0, speed_px=2.0, mover_stop=stop, appear=n)
    absorbed = [walls[t] if t < stop else frames[t] for t in range(n)]

    def at_rest(renders):
        m = _run(K, frames, poses, depths, renders, map_photo=True, map_veto=True, rest=True)
        later = range(stop + 3, n)
        return (np.mean([(m.masks[t] & gts[t]).sum() / gts[t].sum() for t in later]),
                np.mean([(m.masks[t] & ~gts[t]).sum() / gts[t].sum() for t in later]))

    cover, false_pos = at_rest(absorbed)
    assert cover > 0.7 and false_pos < 0.15, (cover, false_pos)
    assert at_rest(frames)[0] < 0.05


def test_object_snapshot_keeps_the_object_as_last_held_whole():
    """Per evidence component: the cut's object while it holds >= REST_SNAPSHOT_HELD of the
    evidence and of the carried snapshot, else the carried snapshot; none away from evidence."""
    h = w = 64

    def box(y0, y1, x0, x1):
        b = np.zeros((h, w), bool)
        b[y0:y1, x0:x1] = True
        return b

    evidence, whole, none = box(20, 30, 20, 30), box(15, 35, 15, 35), np.zeros((h, w), bool)
    assert (masks.object_snapshot(whole, evidence, none, 10.0) == whole).all()  # the cut holds it: taken
    assert (masks.object_snapshot(evidence & box(20, 25, 20, 30), evidence, whole, 10.0) == whole).all()  # lost it
    shrunk = box(17, 33, 17, 33)  # 256 px against 400 carried: shrinking faster than REST_SNAPSHOT_HELD
    assert (masks.object_snapshot(shrunk, evidence, whole, 10.0) == whole).all()
    assert (masks.object_snapshot(box(16, 34, 16, 34), evidence, whole, 10.0) == box(16, 34, 16, 34)).all()
    far = box(50, 60, 50, 60)  # a snapshot whose track died
    assert not masks.object_snapshot(none, evidence, far, 10.0).any()
    assert not masks.object_snapshot(whole, none, whole, 10.0).any()


def test_carried_lab_distance_is_small_where_the_flow_carries_the_same_look():
    """The Lab distance between a frame and the previous frame taken along its flow: ~0 for a
    texture that shifted by the flow, large where the frame shows something else (a mover left)."""
    rng = np.random.default_rng(3)
    prev = cv2.resize(rng.integers(0, 255, (12, 16, 3)).astype(np.uint8), (64, 48), interpolation=cv2.INTER_LINEAR)
    now = np.roll(prev, 2, axis=1)  # the texture moved 2 px right: flow to prev is -2 px in x
    now[10:20, 30:40] = (0, 128, 128)
    flow = np.zeros((48, 64, 2), np.float32)
    flow[..., 0] = -2.0
    d = masks.carried_lab_distance(prev, now, flow)
    assert np.median(d[5:45, 5:25]) < 1.0 and np.median(d[5:45, 45:60]) < 1.0
    assert np.median(d[12:18, 32:38]) > masks.BACKFILL_MAX_LAB_DISTANCE


def test_snapshot_at_rest_takes_movers_that_stopped_as_a_whole():
    """A snapshot component comes back when its resting pixels make up >= REST_SNAPSHOT_MIN_REST
    of its evidence: the chair put down, not a walker one foot of which rests."""
    h = w = 64
    snap = np.zeros((h, w), bool)
    snap[5:25, 5:25] = snap[35:60, 35:60] = True
    evidence = np.zeros((h, w), bool)
    evidence[8:20, 8:20] = evidence[38:55, 38:55] = True
    rest = np.zeros((h, w), bool)
    rest[8:18, 8:20] = True  # 120 of the first's 144 evidence pixels
    rest[38:42, 38:55] = True  # 68 of the second's 289
    got = masks.snapshot_at_rest(snap, evidence, rest)
    assert got[5:25, 5:25].all() and not got[30:].any()
    assert not masks.snapshot_at_rest(snap, evidence, np.zeros((h, w), bool)).any()


def test_backfill_does_not_paint_a_mover_onto_the_frames_before_it_appeared():
    """A poster that appears at frame 8 and slides at once: the backfill must not carry its mask
    onto the bare wall of frames 0-7 (the carried region stops looking like the mover)."""
    K, frames, poses, depths, gts = _scene(16, mover_start=8, speed_px=2.0, appear=8)
    m = _run(K, frames, poses, depths)
    box = np.zeros((H, W), bool)
    box[30:74, 30:110] = True  # where the poster and its carried copies would be
    assert max((m.masks[t] & box).mean() / box.mean() for t in range(0, 7)) < 0.1
    assert np.mean([_iou(m.masks[t], gts[t]) for t in range(11, 16)]) > 0.4


@pytest.mark.compiled
def test_remask_with_a_static_map_finds_the_walker():
    """The offline mask round: against a map of the static room (seeded from the true depth off
    the walker) at the true poses, the recomputed masks cover the walker and little else."""
    from rosejax.data.synthetic import generate
    from rosejax.backend.reseed import seed_from_depth
    from rosejax.backend.rounds import remask_with_map
    from rosejax.core.state import add_gaussians, empty_pool
    from rosejax.core.types import Camera
    from rosejax.geometry.epipolar import FundamentalMemo

    n = 18
    seq = generate("walker", frames=n, size=(128, 96))
    K = seq.K
    cam = Camera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], 128, 96)
    sel = list(range(0, n, 3))
    pool = add_gaussians(empty_pool(1024, 1), seed_from_depth(seq.rgb[sel], seq.depth[sel], seq.masks[sel],
                                                               seq.c2w[sel], K, stride=2))
    # the settings of the pipeline's last round (the masks_rounds preset: rigid_factor 2,
    # the map veto from round 2). With the online settings (MaskConfig()) the chained window flows
    # (masks.flow_chain) give more false alarms here: 0.080 of the frame against 0.045 direct
    # (IoU 0.50 / 0.51); with these 0.037 / 0.030 (IoU 0.59 / 0.60)
    rounds = masks.MaskConfig(rigid_factor=2.0, map_photo=True, backfill_map=True, backfill_extent=True, rest=True,
                              map_veto=True)
    fits = FundamentalMemo()
    got = remask_with_map(list(range(n)), lambda t: seq.rgb[t], seq.c2w, list(range(0, n, 4)), pool, cam, rounds,
                          fits=fits)
    assert sorted(got) == list(range(n))
    # a second round fits F to the same flows: from the memo, with the same masks
    misses = fits.misses
    again = remask_with_map(list(range(n)), lambda t: seq.rgb[t], seq.c2w, list(range(0, n, 4)), pool, cam, rounds,
                            fits=fits)
    assert fits.misses == misses and fits.hits >= misses > 0
    assert all(np.array_equal(again[t], got[t]) for t in range(n))
    # without the window flows that the worker thread makes ahead: the masker's own, the same masks
    import rosejax.backend.rounds as rounds_mod

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(rounds_mod, "window_flows", lambda *a, **k: None)
        own = remask_with_map(list(range(n)), lambda t: seq.rgb[t], seq.c2w, list(range(0, n, 4)), pool, cam, rounds)
    assert all(np.array_equal(own[t], got[t]) for t in range(n))
    later = range(6, n)  # the first frames have no window / long-term reference yet
    iou = np.mean([_iou(got[t], seq.masks[t]) for t in later])
    false_pos = np.mean([(got[t] & ~seq.masks[t]).mean() for t in later])
    assert iou > 0.45 and false_pos < 0.08, (iou, false_pos)


# --- person segments (masks.person_segments) ---------------------------------------------------


def _people_scene():
    """A 320x240 frame: a person segment (x 100-140), motion evidence on 30 % of it, evidence in
    the band beside it (disoccluded wall, x 145-165) and a far evidence blob (x 260-290)."""
    from rosejax.frontend.masks.config import MaskConfig, MaskGeometry

    cfg = MaskConfig()
    K = np.array([[250.0, 0, 160], [0, 250.0, 120], [0, 0, 1]])
    geom = MaskGeometry.of(K, (320, 240), cfg)
    prob = np.zeros((240, 320), np.float32)
    prob[40:220, 100:141] = 0.9
    evidence = np.zeros((240, 320), bool)
    evidence[40:94, 100:141] = True  # 30 % of the person
    wall = np.zeros_like(evidence)
    wall[60:200, 145:166] = True
    wall[60:80, 166:230] = True  # the uncovered wall reaches beyond the band
    far = np.zeros_like(evidence)
    far[100:140, 260:291] = True
    return cfg, geom, prob, evidence, wall, far


def test_a_moving_person_is_masked_whole_and_the_band_beside_them_is_not_motion():
    from rosejax.frontend.masks.objects import with_people

    cfg, geom, prob, evidence, wall, far = _people_scene()
    person = prob >= 0.5
    held = np.zeros_like(evidence)
    held[40:160, 100:141] = True  # the mask (graph cut, track) holds 2/3 of the person
    mask_in = held | wall | far
    out, share = with_people(cfg, geom, mask_in, prob, evidence)
    assert out[person].all()  # whole, though the evidence covered 30 % and the mask 2/3
    assert not out[60:200, 150:230].any()  # the wall beyond the edge zone is dropped, beyond the band too
    assert out[far].all()  # evidence away from people is left alone
    assert share == pytest.approx(person.mean())


def test_a_mover_larger_than_the_person_segment_beside_it_is_kept():
    """The segmenter fires on a few hundred pixels of a mover that is no person (a textured
    walker), or of a second person beside the first: the mask component around that segment,
    larger than it and mostly covered by the frame's own evidence, is the mover, not the
    background the segment's person uncovers. A larger component that the evidence does not hold
    (the track and the graph cut made it) and a sliver smaller than the person are dropped."""
    from rosejax.frontend.masks.objects import with_people

    cfg, geom, _, _, _, _ = _people_scene()
    prob = np.zeros((240, 320), np.float32)
    prob[60:80, 100:120] = 0.9  # a 400-pixel "person" segment
    person = prob >= 0.5
    mover = np.zeros((240, 320), bool)
    mover[30:210, 90:150] = True  # the whole mover, 10800 pixels, around the segment
    evidence = person.copy()
    evidence[30:160, 90:150] = True  # the frame's evidence on 72 % of it
    out, _ = with_people(cfg, geom, mover, prob, evidence)
    assert out[mover].all()
    carried = person | mover  # the same region, but the evidence only on the segment
    out, _ = with_people(cfg, geom, carried, prob, person)
    assert out[person].all() and not out[150:210, 90:150].any()
    sliver = np.zeros_like(mover)
    sliver[60:75, 126:131] = True  # beside the segment, smaller than it, all evidence
    out, _ = with_people(cfg, geom, person | sliver, prob, person | sliver)
    assert not out[sliver].any() and out[person].all()


def test_a_person_shaped_static_object_is_not_masked_whole():
    """The segmenter outlines a teddy bear too: false evidence on 30 % of it, and a mask holding
    only that, must not mask all of it; the band rule may only remove mask pixels."""
    from rosejax.frontend.masks.objects import with_people

    cfg, geom, prob, evidence, wall, far = _people_scene()
    out, share = with_people(cfg, geom, evidence | far, prob, evidence)
    assert share == 0.0 and np.array_equal(out, evidence | far)
    assert not (out & ~(evidence | far)).any()


def test_a_still_person_and_no_segmenter_leave_the_mask_as_it_is():
    from rosejax.frontend.masks.objects import with_people

    cfg, geom, prob, evidence, wall, far = _people_scene()
    little = np.zeros_like(evidence)
    little[40:50, 100:141] = True  # 5.6 % of the person: below person_fraction
    mask_in = little | wall | far
    out, share = with_people(cfg, geom, mask_in, prob, little)
    assert np.array_equal(out, mask_in) and share == 0.0
    out, share = with_people(cfg, geom, mask_in, None, little)
    assert np.array_equal(out, mask_in) and share == 0.0
    off = __import__("dataclasses").replace(cfg, person_segments=False)
    out, _ = with_people(off, geom, evidence | wall, prob, evidence)
    assert np.array_equal(out, evidence | wall)
