"""``python -m rosejax.raster RUN_DIR``: renders of a run folder, and the one reader of its
frames.txt / keyframes.txt (rosejax.io.frames, shared with the report) with one-line errors."""

from __future__ import annotations

import cv2
import pytest

from rosejax.errors import InputError
from rosejax.io.frames import FrameRow, read_frame_rows, read_run_frames
from rosejax.raster.__main__ import main as raster_main
from rosejax.report.rundir import read_run_dir
from tests.report.fake_run import KEYFRAMES, N, SIZE, UNTRACKED, make_run_dir, stem


@pytest.fixture
def run_dir(tmp_path):
    return make_run_dir(tmp_path, previews=False, gt=False)


def _one_line(err: str) -> str:
    err = err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err
    return err


def test_frame_rows_of_frames_and_keyframes(run_dir):
    frames = read_frame_rows(run_dir / "frames.txt")
    assert len(frames) == N and frames[2] == FrameRow(2, pytest.approx(2 / 30.0, abs=1e-6), stem(2), True)
    assert [r.index for r in frames if not r.tracked] == [UNTRACKED]
    assert frames[UNTRACKED].status == "unread" and frames[0].status == "tracked"  # no status column: derived
    kfs = read_frame_rows(run_dir / "keyframes.txt")  # no tracked column: tracked
    assert [r.index for r in kfs] == list(KEYFRAMES) and all(r.tracked for r in kfs)
    assert read_run_frames(run_dir, N) == frames
    run = read_run_dir(run_dir)  # the report reads the same rows
    assert run.frames == frames and run.keyframes == kfs


def test_frame_rows_read_the_status_column(tmp_path):
    p = tmp_path / "frames.txt"
    p.write_text("# frame_index timestamp stem tracked status\n0 0.0 a 1 tracked\n1 0.1 b 0 lost\n2 0.2 c 1 relocalised\n")
    assert [(r.tracked, r.status) for r in read_frame_rows(p)] == [(True, "tracked"), (False, "lost"), (True, "relocalised")]


def test_frame_rows_errors_name_the_file(run_dir):
    with pytest.raises(InputError, match=r"nope\.txt: missing \(expected the output folder"):
        read_frame_rows(run_dir / "nope.txt")
    with pytest.raises(InputError, match=r"frames\.txt: lists 10 frames but trajectory\.txt has 9 poses"):
        read_run_frames(run_dir, N - 1)
    bad = run_dir / "keyframes.txt"
    bad.write_text("# frame_index timestamp stem\n0 0.0 a\n3 x" + "y" * 100 + "\n")
    with pytest.raises(InputError) as err:
        read_frame_rows(bad)
    msg = str(err.value)
    assert msg.startswith(f"{bad}:3: expected 'frame_index timestamp stem ...'") and len(msg) < 250


def test_cli_renders_keyframes_and_reports_bad_lists_in_one_line(run_dir, tmp_path, capsys):
    out = tmp_path / "renders"
    assert raster_main([str(run_dir), "--out", str(out), "--frames", "keyframes"]) == 0
    for k in KEYFRAMES:
        img = cv2.imread(str(out / f"{stem(k)}.png"))
        assert img.shape == (SIZE[1], SIZE[0], 3)
        assert cv2.imread(str(out / "depth" / f"{stem(k)}.png"), cv2.IMREAD_UNCHANGED).dtype == "uint16"
    capsys.readouterr()
    (run_dir / "keyframes.txt").write_text(f"{N + 3} 0.0 far\n")
    assert raster_main([str(run_dir), "--out", str(tmp_path / "r2"), "--frames", "keyframes"]) == 2
    err = _one_line(capsys.readouterr().err)
    assert "keyframes.txt: frame index 13 is outside the trajectory's 10 poses" in err
    (run_dir / "frames.txt").write_text("0 0.0\n")
    assert raster_main([str(run_dir), "--out", str(tmp_path / "r3")]) == 2
    assert "frames.txt:1: expected 'frame_index timestamp stem ...'" in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "r2").exists() and not (tmp_path / "r3").exists()
