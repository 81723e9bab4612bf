"""The rerun recording of a run folder, read back with rerun's own RRD reader; without
rerun-sdk, a one-line message."""

from __future__ import annotations

import sys
from collections import defaultdict

import numpy as np
import pytest

from rosejax.errors import InputError
from rosejax.io import read_tum_trajectory
from rosejax.io.ply import read_gaussians_ply
from rosejax.viz import MISSING, map_groups, require_rerun
from tests.report.fake_run import KEYFRAMES, N, SIZE, make_run_dir


def read_rrd(path) -> dict[str, list[dict]]:
    """entity path -> rows {column: value, 'frame': index} of every chunk in the file."""
    import rerun.chunk as chunk

    rows = defaultdict(list)
    for ch in chunk.RrdReader(str(path)).store().stream():
        rb = ch.to_record_batch()
        batch = {n: rb.column(n).to_pylist() for n in rb.schema.names if n != "log_time"}  # ns wall clock
        for k in range(ch.num_rows):
            rows[ch.entity_path].append({name: col[k] for name, col in batch.items()})
    return rows


def test_rrd_is_written_and_reads_back(tmp_path):
    pytest.importorskip("rerun")
    from rosejax.viz.__main__ import main as viz_main

    run = make_run_dir(tmp_path)
    assert viz_main([str(run)]) == 0
    rows = read_rrd(run / "run.rrd")
    traj = read_tum_trajectory(run / "trajectory.txt")
    poses = {r["frame"]: r["Transform3D:translation"][0] for r in rows["/world/camera"] if "Transform3D:translation" in r}
    assert sorted(poses) == list(range(N))
    np.testing.assert_allclose([poses[i] for i in range(N)], traj.c2w[:, :3, 3], atol=1e-6)
    pinholes = [r for r in rows["/world/camera"] if "Pinhole:resolution" in r]
    assert len(pinholes) == N and list(pinholes[0]["Pinhole:resolution"][0]) == list(SIZE)
    images = rows["/world/camera/image"]
    assert len(images) == N and images[0]["Image:format"][0]["width"] == SIZE[0]
    assert len(rows["/world/camera/mask"]) >= N  # + the static annotation context
    assert sorted(r["frame"] for r in rows["/world/camera/render"]) == list(KEYFRAMES)
    assert len(rows["/world/trajectory"][0]["LineStrips3D:strips"][0]) == N
    assert len(rows["/world/ground_truth"][0]["LineStrips3D:strips"][0]) == N
    # the map grows: each keyframe's Gaussians appear at that keyframe, all of them once
    maps = {k: v for k, v in rows.items() if k.startswith("/world/map/")}
    assert {f"/world/map/kf_{k:06d}" for k in KEYFRAMES} <= set(maps)
    for k in KEYFRAMES:
        assert maps[f"/world/map/kf_{k:06d}"][0]["frame"] == k
    pts = np.concatenate([np.array(r[0]["Points3D:positions"]) for r in maps.values()])
    g = np.asarray(read_gaussians_ply(run / "gaussians.ply").means)
    assert len(pts) == len(g)
    np.testing.assert_allclose(np.sort(pts, axis=0), np.sort(g, axis=0), atol=1e-6)


def test_map_groups():
    anchor = np.array([3, -1, 0, 3, 7])
    groups = map_groups(anchor, 5, [0, 3])
    assert [(f, n, r.tolist()) for f, n, r in groups] == [
        (0, "seed", [1]), (0, "kf_000000", [2]), (3, "kf_000003", [0, 3]), (7, "kf_000007", [4])]
    assert [(f, n) for f, n, _ in map_groups(None, 5, [0])] == [(0, "all")]


def test_without_rerun_one_line(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun -> ImportError
    with pytest.raises(InputError, match="pip install"):
        require_rerun()
    from rosejax.viz.__main__ import main as viz_main

    assert viz_main([str(make_run_dir(tmp_path))]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: {MISSING}" and len(err) <= 200
