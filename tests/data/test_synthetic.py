"""Tests of the synthetic dynamic scene generator (rosejax.data.synthetic)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from rosejax.data import _scene
from rosejax.data import synthetic as syn
from rosejax.errors import InputError

SMALL = (64, 48)


@pytest.fixture(scope="module")
def walker():
    return syn.generate("walker", frames=6, size=SMALL, seed=3)


@pytest.fixture(scope="module")
def walker_scene():
    return syn.build_scene("walker", frames=6, size=SMALL, seed=3)


@pytest.fixture(scope="module")
def moved():
    return syn.generate("moved", frames=12, size=SMALL, seed=1)


# --- helpers ----------------------------------------------------------------------------------

def pixel_rays(seq, i, u=None, v=None):
    """World origins and directions (camera z component 1) of the rays through pixel centres."""
    H, W = seq.height, seq.width
    if u is None:
        v, u = np.mgrid[0:H, 0:W]
    K, c2w = seq.K, seq.c2w[i]
    d_cam = np.stack([(u.ravel() - K[0, 2]) / K[0, 0], (v.ravel() - K[1, 2]) / K[1, 1],
                      np.ones(u.size)], axis=1)
    return np.broadcast_to(c2w[:3, 3], d_cam.shape), d_cam @ c2w[:3, :3].T


def backproject(seq, i, sel):
    """World points of the depth pixels selected by the (H, W) bool mask sel of frame i."""
    v, u = np.nonzero(sel)
    z = seq.depth[i][v, u].astype(np.float64)
    K = seq.K
    pc = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
    return pc @ seq.c2w[i][:3, :3].T + seq.c2w[i][:3, 3]


def sphere_trace(scene, i, origins, dirs, steps=600):
    """Slow, obvious reference: march unit rays by the scene's signed distance."""
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    t = np.zeros(len(dirs))
    for _ in range(steps):
        dist, owner = scene.sdf(i, origins + t[:, None] * dirs)
        t += np.where(dist > 1e-6, dist, 0.0)
    dist, owner = scene.sdf(i, origins + t[:, None] * dirs)
    return t, owner, dist


# --- determinism ------------------------------------------------------------------------------

def test_deterministic_for_a_seed(walker):
    again = syn.generate("walker", frames=6, size=SMALL, seed=3, workers=1)
    for name in ("rgb", "depth", "masks", "instance", "c2w", "K", "timestamps", "static_points",
                 "static_colors"):
        np.testing.assert_array_equal(getattr(again, name), getattr(walker, name), err_msg=name)
    assert json.dumps(again.meta) == json.dumps(walker.meta)
    other = syn.generate("walker", frames=6, size=SMALL, seed=4)
    assert not np.array_equal(other.rgb, walker.rgb)


def test_shapes_and_conventions(walker):
    T, (W, H) = 6, SMALL
    assert walker.rgb.shape == (T, H, W, 3) and walker.rgb.dtype == np.uint8
    assert walker.depth.shape == (T, H, W) and walker.depth.dtype == np.float32
    assert walker.masks.shape == (T, H, W) and walker.masks.dtype == bool
    assert walker.c2w.shape == (T, 4, 4)
    np.testing.assert_allclose(walker.K, [[0.9 * W, 0, (W - 1) / 2], [0, 0.9 * W, (H - 1) / 2], [0, 0, 1]])
    np.testing.assert_allclose(np.diff(walker.timestamps), 1 / 30, atol=2e-6)
    assert [float(s) for s in walker.stems] == walker.timestamps.tolist()
    R = walker.c2w[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    assert np.all(walker.depth > 0.3) and np.all(walker.depth < 8)
    # the camera looks into the room: its optical axis points towards +y (the far wall)
    assert np.all(walker.c2w[:, 1, 2] > 0.7)
    assert walker.masks.any(axis=(1, 2)).all()  # the walker is in view
    assert walker.camera().width == W and float(walker.camera().fx) == pytest.approx(0.9 * W)


def test_camera_path_lengths():
    for seed in range(4):
        for T in (48, 60):
            c2w = _scene.camera_path(seed, T)
            length = np.linalg.norm(np.diff(c2w[:, :3, 3], axis=0), axis=1).sum()
            assert 0.5 <= length <= 1.5, (seed, T, length)
            # rotation between consecutive frames stays hand-held small (< 2 deg)
            rel = np.einsum("tji,tjk->tik", c2w[:-1, :3, :3], c2w[1:, :3, :3])
            ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
            assert ang.max() < 2.0


# --- geometry ---------------------------------------------------------------------------------

def test_depth_consistent_between_frames():
    seq = syn.generate("walker", frames=20, size=(96, 72), seed=0)
    i, j = 0, 19
    sel = ~seq.masks[i]
    pw = backproject(seq, i, sel)
    w2c = np.linalg.inv(seq.c2w[j])
    pc = pw @ w2c[:3, :3].T + w2c[:3, 3]
    K = seq.K
    u = K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]
    v = K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]
    H, W = seq.height, seq.width
    inb = (u >= 0) & (u <= W - 1.001) & (v >= 0) & (v <= H - 1.001)
    u, v, z = u[inb], v[inb], pc[inb, 2]
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - u0, v - v0
    D, M = seq.depth[j].astype(np.float64), seq.masks[j]
    taps = [D[v0, u0], D[v0, u0 + 1], D[v0 + 1, u0], D[v0 + 1, u0 + 1]]
    dyn = M[v0, u0] | M[v0, u0 + 1] | M[v0 + 1, u0] | M[v0 + 1, u0 + 1]
    smooth = (np.max(taps, 0) / np.min(taps, 0) < 1.01) & ~dyn  # no depth edge between the taps
    d = (taps[0] * (1 - fu) + taps[1] * fu) * (1 - fv) + (taps[2] * (1 - fu) + taps[3] * fu) * fv
    rel = (d - z) / z
    rel = rel[smooth]
    assert rel.size > 0.25 * sel.sum()  # low resolution: many pixels straddle depth edges
    occluded = rel < -0.01  # seen in i, hidden behind something nearer in j
    assert occluded.mean() < 0.05
    assert np.all(rel < 0.01), "a surface seen in frame i was seen through in frame j"
    assert np.abs(rel[~occluded]).max() < 0.01
    assert np.median(np.abs(rel[~occluded])) < 1e-3


def test_static_cloud_on_surfaces_and_covers_depth(walker, walker_scene):
    pts = walker.static_points.astype(np.float64)
    assert len(pts) > 10000
    # every cloud point lies on an analytic static surface (reference signed distance)
    dist, owner = walker_scene.sdf(0, pts, dynamic=False)
    assert np.abs(dist).max() < 1e-4
    # every static depth pixel's 3D point has a cloud point within 2 cm
    tree = cKDTree(pts)
    for i in range(walker.frames):
        d, _ = tree.query(backproject(walker, i, ~walker.masks[i]))
        assert d.max() < 0.02, (i, d.max())


@pytest.fixture(scope="module")
def static_qvga():
    return syn.generate("static", frames=4, size=(320, 240), seed=5)


def test_static_cloud_dense_at_default_resolution(static_qvga):
    """At 320x240 the pixel-centre hits alone give a cloud without holes: each point of one
    frame's static surface has a sample within spacing / sqrt(2)."""
    seq = static_qvga
    d, _ = cKDTree(seq.static_points).query(backproject(seq, 1, ~seq.masks[1]))
    assert d.max() <= _scene.CLOUD_SPACING / np.sqrt(2) + 1e-4


def test_textures_support_optical_flow_and_features(static_qvga):
    """Dense flow (OpenCV DIS) between frames 0 and 3 matches the geometric ground-truth flow,
    and ORB finds plenty of keypoints."""
    seq = static_qvga
    g0, g3 = (cv2.cvtColor(seq.rgb[k], cv2.COLOR_RGB2GRAY) for k in (0, 3))
    flow = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM).calc(g0, g3, None)
    v, u = np.mgrid[0:seq.height, 0:seq.width]
    pw = backproject(seq, 0, np.ones_like(seq.masks[0]))
    w2c = np.linalg.inv(seq.c2w[3])
    pc = pw @ w2c[:3, :3].T + w2c[:3, 3]
    K = seq.K
    gt = np.stack([K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2] - u.ravel(),
                   K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2] - v.ravel()], axis=1)
    err = np.linalg.norm(flow.reshape(-1, 2) - gt, axis=1)
    assert np.median(np.linalg.norm(gt, axis=1)) > 3.0  # the camera really moves
    assert np.median(err) < 0.5 and (err < 1.0).mean() > 0.8
    assert len(cv2.ORB_create(1000).detect(g0, None)) > 400


def test_masks_are_exactly_the_nearest_dynamic_hits(walker, walker_scene):
    for i in range(walker.frames):
        o, d = pixel_rays(walker, i)
        t, owner = walker_scene.cast_rays(i, o, d)
        np.testing.assert_array_equal(walker.masks[i].ravel(), owner >= 0)
        np.testing.assert_array_equal(walker.instance[i].ravel(), owner + 1)
        np.testing.assert_allclose(walker.depth[i].ravel(), t, rtol=1e-4)  # float32 vs float64
        # and the mask is where the walker is in front of the static scene
        t_dyn, _ = walker_scene.cast_rays(i, o, d, static=False)
        t_sta, _ = walker_scene.cast_rays(i, o, d, dynamic=False)
        np.testing.assert_array_equal(walker.masks[i].ravel(), t_dyn < t_sta)
    assert walker.masks.sum() > 100


def test_ray_caster_matches_sphere_tracing_reference(walker, walker_scene):
    rng = np.random.default_rng(0)
    i = 2
    u = rng.uniform(0, walker.width - 1, 600)
    v = rng.uniform(0, walker.height - 1, 600)
    # half of the rays aimed at the walker's silhouette region
    ys, xs = np.nonzero(walker.masks[i])
    pick = rng.integers(0, xs.size, 300)
    u[:300] = xs[pick] + rng.uniform(-2, 2, 300)
    v[:300] = ys[pick] + rng.uniform(-2, 2, 300)
    o, d = pixel_rays(walker, i, u, v)
    t_fast, own_fast = walker_scene.cast_rays(i, o, d)
    t_ref, own_ref, dist = sphere_trace(walker_scene, i, o, d)
    conv = np.abs(dist) < 1e-4
    assert conv.mean() > 0.97
    t_fast_unit = t_fast * np.linalg.norm(d, axis=1)
    agree = (own_fast == own_ref) & (np.abs(t_fast_unit - t_ref) < 1e-3 * t_ref)
    assert agree[conv].mean() > 0.995
    assert (own_fast[conv] >= 0).sum() > 100


# --- the moved object -------------------------------------------------------------------------

def test_moved_object_masked_always_and_moves_only_in_recorded_frames(moved):
    (obj,) = moved.meta["dynamic_objects"]
    assert obj["kind"] == "movable"
    move = obj["move"]
    s, e = move["still_until_frame"], move["still_from_frame"]
    assert move["moving_frames"] == list(range(s + 1, e + 1))
    assert 0 < s < e < moved.frames - 1
    assert 0.5 <= move["displacement_m"] <= 1.0
    poses = np.array(obj["poses_object_to_world"])
    for k in range(1, moved.frames):
        same = np.array_equal(poses[k], poses[k - 1])
        assert same == (k not in move["moving_frames"]), k
    # masked before, during and after the move
    counts = moved.masks.sum(axis=(1, 2))
    assert np.all(counts > 0)
    assert obj["visible_frames"] == list(range(moved.frames))
    # the masked pixels lie on the chair at its recorded pose (not at its initial pose after)
    half = np.array([0.25, 0.25, 0.0])
    for k in range(moved.frames):
        pw = backproject(moved, k, moved.masks[k])
        for ref, expect_inside in ((k, True), (0, k <= s)):
            inv = np.linalg.inv(poses[ref])
            pl = pw @ inv[:3, :3].T + inv[:3, 3]
            inside = (np.abs(pl[:, 0]) <= half[0]) & (np.abs(pl[:, 1]) <= half[1]) \
                & (pl[:, 2] >= -0.01) & (pl[:, 2] <= 0.96)
            if expect_inside:
                assert inside.all(), (k, ref)
            elif k >= e:
                assert inside.mean() < 0.5, (k, ref)


def test_moved_schedule_for_short_and_long_sequences():
    assert _scene.move_schedule(2) == (0, 1)
    s, e = _scene.move_schedule(90)
    assert (s, e) == (36, 63)  # ~0.9 s of motion after 1.2 s, still for the last 0.9 s


def test_static_preset_has_no_masks_and_is_the_clean_background(walker):
    seq = syn.generate("static", frames=6, size=SMALL, seed=3)
    assert not seq.masks.any()
    assert not seq.instance.any()
    assert seq.meta["dynamic_objects"] == []
    # same seed, frames and size: the walker sequence minus the walker
    np.testing.assert_array_equal(seq.c2w, walker.c2w)
    np.testing.assert_array_equal(seq.depth[~walker.masks], walker.depth[~walker.masks])
    # colour too, except near the walker (anti-aliased edge pixels may see a sliver of it)
    near = np.stack([cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0 for m in walker.masks])
    same = np.all(seq.rgb == walker.rgb, axis=-1)
    assert same[~near].mean() > 0.999


def test_static_moved_is_moved_without_the_chair(moved):
    seq = syn.generate("static_moved", frames=12, size=SMALL, seed=1)
    assert not seq.masks.any() and seq.meta["dynamic_objects"] == []
    # moved's camera path (not static's wider pan) and its room, minus the chair
    np.testing.assert_array_equal(seq.c2w, moved.c2w)
    assert not np.array_equal(seq.c2w, syn.generate("static", frames=12, size=SMALL, seed=1).c2w)
    np.testing.assert_array_equal(seq.depth[~moved.masks], moved.depth[~moved.masks])
    near = np.stack([cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0 for m in moved.masks])
    assert np.all(seq.rgb == moved.rgb, axis=-1)[~near].mean() > 0.999
    assert syn.PRESETS["static_moved"].frames == syn.PRESETS["moved"].frames


def test_crowd_has_three_movers():
    seq = syn.generate("crowd", frames=3, size=SMALL, seed=0)
    objs = seq.meta["dynamic_objects"]
    assert len(objs) == 3
    assert sorted(np.unique(seq.instance).tolist()) == [0, 1, 2, 3]
    for o in objs:
        assert len(o["poses_object_to_world"]) == 3


def test_walker_speed(walker):
    (obj,) = walker.meta["dynamic_objects"]
    assert obj["kind"] == "walker"
    assert obj["size_m"] == [0.45, 0.3, 1.8]
    assert obj["mean_speed_mps"] == pytest.approx(0.8, abs=0.08)


# --- files and the command line ---------------------------------------------------------------

def _run_cli(*args):
    return subprocess.Popen([sys.executable, "-m", "rosejax.data.synthetic", *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _tum_lines(path):
    return [ln.split() for ln in Path(path).read_text().splitlines() if ln and not ln.startswith("#")]


def test_cli_writes_a_tum_sequence(tmp_path):
    out = tmp_path / "seq"
    procs = {"ok": _run_cli(out, "--preset", "demo", "--frames", 3, "--size", "64x48", "--seed", 2),
             "bad": _run_cli(tmp_path / "a", "--preset", "nope")}
    res = {k: (p.wait(timeout=120), *p.communicate()) for k, p in procs.items()}
    rc, so, se = res["ok"]
    assert rc == 0, se
    rc, so, se = res["bad"]
    assert rc == 2, se
    assert "Traceback" not in se and len(se.strip().splitlines()) == 1, se
    assert se.startswith("error: unknown preset")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq"]  # no temp dirs left

    seq = syn.generate("demo", frames=3, size=SMALL, seed=2)
    stems = seq.stems
    for name in ("rgb.txt", "depth.txt", "associations.txt", "groundtruth.txt", "calibration.txt",
                 "static_cloud.ply", "meta.json"):
        assert (out / name).is_file(), name
    rgb_lines = _tum_lines(out / "rgb.txt")
    assert rgb_lines == [[s, f"rgb/{s}.png"] for s in stems]
    assert _tum_lines(out / "depth.txt") == [[s, f"depth/{s}.png"] for s in stems]
    np.testing.assert_allclose([float(s) for s in stems], seq.timestamps, atol=1e-6)
    gt = np.array(_tum_lines(out / "groundtruth.txt"), float)
    assert gt.shape == (3, 8)
    np.testing.assert_allclose(gt[:, 0], seq.timestamps, atol=1e-6)
    np.testing.assert_allclose(gt[:, 1:4], seq.c2w[:, :3, 3], atol=1e-8)
    from scipy.spatial.transform import Rotation
    np.testing.assert_allclose(Rotation.from_quat(gt[:, 4:]).as_matrix(), seq.c2w[:, :3, :3], atol=1e-8)
    calib = {}
    for ln in (out / "calibration.txt").read_text().splitlines():
        toks = ln.split("#")[0].split()
        calib.update(zip(toks[::2], map(float, toks[1::2])))
    assert calib["width"] == 64 and calib["height"] == 48
    assert [calib[k] for k in ("fx", "fy", "cx", "cy")] == pytest.approx(
        [seq.K[0, 0], seq.K[1, 1], seq.K[0, 2], seq.K[1, 2]])
    for i, s in enumerate(stems):
        rgb = cv2.imread(str(out / "rgb" / f"{s}.png"), cv2.IMREAD_COLOR)[..., ::-1]
        np.testing.assert_array_equal(rgb, seq.rgb[i])
        dep = cv2.imread(str(out / "depth" / f"{s}.png"), cv2.IMREAD_UNCHANGED)
        assert dep.dtype == np.uint16
        np.testing.assert_allclose(dep / 5000.0, seq.depth[i], atol=1.01e-4)
        mask = cv2.imread(str(out / "masks" / f"{s}.png"), cv2.IMREAD_UNCHANGED)
        assert set(np.unique(mask)) <= {0, 255}
        np.testing.assert_array_equal(mask == 255, seq.masks[i])
    import trimesh
    cloud = trimesh.load(out / "static_cloud.ply")
    np.testing.assert_allclose(np.asarray(cloud.vertices), seq.static_points, atol=1e-6)
    meta = json.loads((out / "meta.json").read_text())
    assert meta == json.loads(json.dumps(seq.meta))
    for key in ("preset", "seed", "frames", "width", "height", "fps", "intrinsics", "stems",
                "camera_path", "room", "static_objects", "dynamic_objects", "static_cloud"):
        assert key in meta, key
    assert meta["static_cloud"]["points"] == len(seq.static_points)


@pytest.mark.parametrize("argv, needle", [
    (["--preset", "nope"], "unknown preset"),
    (["--preset", "demo", "--frames", "1"], "frames"),
    (["--preset", "demo", "--frames", "x"], "--frames"),
    (["--preset", "demo", "--size", "64"], "--size"),
    (["--preset", "demo", "--size", "8x8"], "--size"),
    (["--preset", "demo", "--size", "100000x48"], "--size"),
    (["--preset", "demo", "--size", "32x400"], "--size"),
    (["--preset", "demo", "--seed", "-1"], "seed"),
    (["--preset", "demo", "--bogus"], "unrecognized"),
    ([], "required"),
])
def test_cli_bad_arguments(tmp_path, capsys, argv, needle):
    rc = syn.main([str(tmp_path / "out"), *argv] if argv else [])
    err = capsys.readouterr().err
    assert rc == 2
    assert needle in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_cli_refuses_a_non_empty_directory(tmp_path, capsys):
    full = tmp_path / "full"
    full.mkdir()
    (full / "x.txt").write_text("x")
    assert syn.main([str(full), "--preset", "demo", "--frames", "2", "--size", "32x24"]) == 2
    err = capsys.readouterr().err
    assert "not empty" in err and "--overwrite" in err and len(err.strip().splitlines()) == 1
    assert syn.main([str(full), "--preset", "demo", "--frames", "2", "--size", "32x24",
                     "--overwrite"]) == 2  # --overwrite never deletes foreign folders
    assert "refusing" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["full"]
    assert sorted(p.name for p in full.iterdir()) == ["x.txt"]


def test_write_is_atomic_and_respects_existing_dirs(tmp_path, monkeypatch):
    seq = syn.generate("demo", frames=2, size=(32, 24), seed=0)
    out = tmp_path / "seq"
    syn.write(seq, out)
    with pytest.raises(InputError, match="not empty"):
        syn.write(seq, out)
    syn.write(seq, out, overwrite=True)  # replaces a sequence of ours
    assert (out / "meta.json").is_file()
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(InputError, match="refusing"):
        syn.write(seq, other, overwrite=True)
    assert (other / "keep.txt").read_text() == "mine"
    empty = tmp_path / "empty"
    empty.mkdir()
    syn.write(seq, empty)
    assert (empty / "rgb.txt").is_file()

    # an interrupted write leaves neither the target nor temporary folders
    calls = {"n": 0}
    real = syn._write_pngs

    def failing(*a):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*a)

    monkeypatch.setattr(syn, "_write_pngs", failing)
    with pytest.raises(KeyboardInterrupt):
        syn.generate_to_dir(tmp_path / "broken", "demo", frames=3, size=(32, 24))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "other", "seq"]


def test_library_argument_errors():
    with pytest.raises(InputError, match="unknown preset"):
        syn.generate("nope")
    with pytest.raises(InputError, match="frames"):
        syn.generate("demo", frames=1)
    with pytest.raises(InputError, match="size"):
        syn.generate("demo", size=(10, 10))
    assert syn.parse_size("64x48") == (64, 48)
