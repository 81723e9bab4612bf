"""Tracking loss and relocalisation end to end: a small synthetic room whose video has black frames
and a cut. The black frames are lost (no pose, no mask, no keyframe), the frame after them
relocalises against the map, the cut is tracked through or relocalised (never a silent jump), and
frames.txt / metrics.json / log.txt record it; the run folder stays readable (report, render)."""

import json
import shutil

import cv2
import numpy as np
import pytest

SIZE = (128, 96)
FRAMES = 40
BLACK = range(14, 18)  # replaced by black images
CUT = range(24, 32)  # removed: the camera jumps ~12 cm and ~6 degrees in a 3 m room
SMALL = ["data.size=[128,96]", "mapping.iters=10", "mapping.init_iters=40", "refine.iters=0",
         "refine.remask_rounds=0", "tracking.iters=[5]", "features.enabled=false", "mesh.enabled=false",
         "ba.enabled=false"]


@pytest.fixture(scope="module")
def cut_dir(tmp_path_factory):
    """The static preset's FRAMES frames with BLACK blacked out and CUT removed (TUM layout); -> (folder,
    the original index of each of its frames)."""
    from rosejax.data.synthetic import generate_to_dir

    root = tmp_path_factory.mktemp("reloc")
    src = root / "static"
    generate_to_dir(src, "static", frames=FRAMES, size=SIZE)
    out = root / "cut"
    shutil.copytree(src, out)
    lines = [ln for ln in (src / "rgb.txt").read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    keep = [i for i in range(len(lines)) if i not in CUT]
    for i in BLACK:
        path = out / lines[i].split()[1]
        cv2.imwrite(str(path), np.zeros_like(cv2.imread(str(path))))
    (out / "rgb.txt").write_text("# color images\n" + "\n".join(lines[i] for i in keep) + "\n")
    for name in ("associations.txt", "depth.txt"):
        (out / name).unlink(missing_ok=True)
    return out, np.array(keep)


def _run(seq, out, extra=()):
    from rosejax.run import main

    args = [str(seq), "--out", str(out), "--quiet"]
    for s in list(SMALL) + list(extra):
        args += ["--set", s]
    assert main(args) == 0
    rows = [ln.split() for ln in (out / "frames.txt").read_text().splitlines() if not ln.startswith("#")]
    return rows, json.loads((out / "metrics.json").read_text()), (out / "log.txt").read_text()


@pytest.mark.compiled
def test_black_frames_are_lost_and_the_run_relocalises_after_them(cut_dir, tmp_path):
    seq, orig = cut_dir
    out = tmp_path / "run"
    rows, m, log = _run(seq, out)
    n = len(orig)
    black = [k for k, i in enumerate(orig) if i in BLACK]
    status = [r[4] for r in rows]
    assert (out / "frames.txt").read_text().startswith("# frame_index timestamp stem tracked status\n")
    assert len(rows) == n and all(len(r) == 5 for r in rows)
    # the black frames and only those (and none after a relocalisation) are lost, with no pose
    assert [k for k, s in enumerate(status) if s == "lost"] == black
    assert all(rows[k][3] == "0" for k in black) and all(r[3] == "1" for k, r in enumerate(rows) if k not in black)
    assert m["lost_count"] == len(black) and m["lost_frames"] == black
    assert m["lost_ranges"] == [f"{black[0]}-{black[-1]}"] and m["frames_tracked"] == n - len(black)
    assert len(m["losses"]) == 1 and m["losses"][0]["frame"] == black[0] and "black" in m["losses"][0]["reason"]
    # the first frame after them relocalises (against the map) and becomes a keyframe
    first = black[-1] + 1
    assert m["relocalised"][0]["frame"] == first and status[first] == "relocalised"
    assert m["relocalised"][0]["lost_frames"] == len(black) and m["relocalised"][0]["zncc"] >= 0.5
    keyframes = [int(ln.split()[0]) for ln in (out / "keyframes.txt").read_text().splitlines()
                 if not ln.startswith("#")]
    assert first in keyframes and not set(black) & set(keyframes)
    # one log line per loss and per recovery
    assert sum("tracking lost" in ln for ln in log.splitlines()) == len(m["losses"])
    assert sum("relocalised against keyframe" in ln for ln in log.splitlines()) == len(m["relocalised"])
    # the cut: tracked through or relocalised, never lost for long, and the poses stay on the path
    assert all(s != "lost" for k, s in enumerate(status) if orig[k] >= CUT.stop)
    from rosejax.io import read_tum_trajectory

    gt = read_tum_trajectory(seq / "groundtruth.txt")
    path = np.sum(np.linalg.norm(np.diff(gt.positions, axis=0), axis=1))
    assert m["ate_sim3_cm"] / 100 < 0.05 * path
    # every frame keeps its line in trajectory.txt; the readers of a run folder still read it
    assert len(read_tum_trajectory(out / "trajectory.txt")) == n
    from rosejax.report.rundir import read_run_dir

    run = read_run_dir(out)
    assert [r.tracked for r in run.frames] == [r[3] == "1" for r in rows]
    from rosejax.raster.__main__ import main as render_main

    assert render_main([str(out), "--out", str(tmp_path / "renders"), "--frames", "keyframes"]) == 0
