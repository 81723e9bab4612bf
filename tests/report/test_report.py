"""The HTML report of a run folder: every section and picture present and decodable, the ATE
per frame against the ground truth, a headless-browser screenshot, and one-line errors."""

from __future__ import annotations

import base64
import io
import re
import shutil
import subprocess
import types

import numpy as np
import pytest
from PIL import Image

from rosejax.report import finish_run, write_report
from rosejax.report.__main__ import main as report_main
from rosejax.report.build import evenly, gt_alignment
from rosejax.report.extras import preview_indices, save_previews
from rosejax.report.plots import top_view_axes
from rosejax.report.rundir import read_run_dir
from tests.report.fake_run import GT_NOISE_M, KEYFRAMES, N, SIZE, make_run_dir

IMG_RE = re.compile(r'<img class="(\w+)" alt="([^"]*)" src="data:(image/\w+);base64,([A-Za-z0-9+/=]+)"')


def images(page: str) -> dict[str, tuple[str, Image.Image]]:
    """alt -> (mime, decoded image) of every inlined picture."""
    out = {}
    for _, alt, mime, data in IMG_RE.findall(page):
        img = Image.open(io.BytesIO(base64.b64decode(data)))
        img.load()
        out[alt] = (mime, img)
    return out


@pytest.fixture
def run_dir(tmp_path):
    return make_run_dir(tmp_path)


def test_report_holds_every_section_and_picture(run_dir):
    page = write_report(run_dir).read_text()
    assert (run_dir / "report.html").is_file()
    for sid in ("summary", "trajectory", "intrinsics", "masks", "keyframes", "timings", "warnings", "config"):
        assert f'<section id="{sid}">' in page
    pics = images(page)
    want = {"trajectory top view", "trajectory per axis", "ATE per frame", "mask strip", "mask animation",
            "masked fraction per frame", "keyframe inputs and renders", "time per stage"}
    assert want <= set(pics)
    for alt, (mime, img) in pics.items():
        assert img.width >= 200 and img.height >= 100, alt
        assert np.asarray(img.convert("L")).std() > 5, f"{alt} is blank"
    mime, gif = pics["mask animation"]
    assert mime == "image/gif" and gif.n_frames == N
    # keyframe mosaic: one row per keyframe, 5 tiles (input, render, depth, semantics, mask)
    mosaic = pics["keyframe inputs and renders"][1]
    tile_h = round(SIZE[1] * 240 / SIZE[0])
    assert mosaic.height == len(KEYFRAMES) * (tile_h + 3) - 3 and mosaic.width == 5 * (240 + 3) - 3
    assert "PnP against keyframe 3 failed" in page  # the warning
    assert "Warnings (1)" in page and "tau_sil" in page  # resolved config
    assert "50.000, 52.000" in page and "calibration file" in page  # intrinsics and source
    assert "src=\"http" not in page and "<script" not in page  # self-contained


def test_ate_per_frame_is_the_noise(run_dir):
    r, aligned = gt_alignment(read_run_dir(run_dir))
    assert r.n_pairs == N and abs(r.scale - 2.0) < 0.05
    assert r.errors_m.max() < 5 * GT_NOISE_M and aligned.shape == (N, 3)


def test_report_without_optional_files(tmp_path):
    run = make_run_dir(tmp_path, previews=False, gt=False)
    for p in ("masks", "keyframes.txt", "config.yaml", "log.txt"):
        shutil.rmtree(run / p) if (run / p).is_dir() else (run / p).unlink()
    page = write_report(run).read_text()
    pics = images(page)
    assert {"trajectory top view", "trajectory per axis", "time per stage"} <= set(pics)
    assert "ATE per frame" not in pics and "No masks/ folder" in page and "no keyframe pictures" in page


def test_cli_bad_input_is_one_line(tmp_path, run_dir, capsys):
    assert report_main([str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and len(err) <= 200 and "nope" in err
    (run_dir / "metrics.json").unlink()
    assert report_main([str(run_dir)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and len(err) <= 200 and "metrics.json" in err and "rerun" in err
    (run_dir / "metrics.json").write_text("{broken")
    assert report_main([str(run_dir)]) == 2
    assert "metrics.json" in capsys.readouterr().err


def test_finish_run_never_raises(run_dir):
    msgs = []
    assert finish_run(run_dir, types.SimpleNamespace(), warn=msgs.append) == run_dir / "report.html"
    assert len(msgs) == 1 and msgs[0].startswith("warning: report previews not saved")
    (run_dir / "trajectory.txt").write_text("garbage\n")
    assert finish_run(run_dir, types.SimpleNamespace(), warn=msgs.append) is None
    assert msgs[-1].startswith("warning: report.html not written") and "\n" not in msgs[-1]


def test_save_previews_from_a_result(tmp_path):
    """The run's in-memory part: inputs from the sequence, renders of gaussians.ply, GT, anchors."""
    from rosejax.core.state import GaussianPool
    from rosejax.io import open_sequence
    from rosejax.io.ply import read_gaussians_ply

    run = make_run_dir(tmp_path, previews=False, gt=False)
    (run / "source.json").unlink()
    seq = open_sequence(tmp_path / "seq")
    g = read_gaussians_ply(run / "gaussians.ply")
    active = np.ones(g.count + 3, bool)
    active[-3:] = False  # inactive rows are not in gaussians.ply and must not get an anchor
    anchor = np.r_[np.arange(g.count) % 4 * 3, [7, 7, 7]].astype(np.int32)
    result = types.SimpleNamespace(sequence=seq, keyframes=list(KEYFRAMES),
                                   pool=types.SimpleNamespace(active=active, anchor=anchor))
    save_previews(run, result)
    assert sorted(p.stem for p in (run / "preview" / "input").glob("*.jpg")) == [f"frame{i:03d}" for i in range(N)]
    for kind in ("render", "depth"):
        assert sorted(p.stem for p in (run / "preview" / kind).glob("*.jpg")) == [f"frame{k:03d}" for k in KEYFRAMES]
    render = np.asarray(Image.open(run / "preview" / "render" / "frame000.jpg"))
    assert render.shape == (SIZE[1], SIZE[0], 3) and render.std() > 5  # the map is in view
    assert np.array_equal(np.load(run / "preview" / "anchor.npy"), anchor[:-3])
    assert read_run_dir(run).source["path"] == str((tmp_path / "seq").resolve())


@pytest.mark.skipif(shutil.which("chromium") is None, reason="chromium not installed (apt-get install chromium)")
def test_report_in_headless_chromium(run_dir, tmp_path):
    page = write_report(run_dir)
    shot = tmp_path / "shot.png"
    subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                    f"--screenshot={shot}", "--window-size=1280,2400", page.as_uri()],
                   check=True, capture_output=True, timeout=120)
    img = np.asarray(Image.open(shot).convert("RGB")).astype(np.float64)
    assert img.shape[:2] == (2400, 1280)
    # the page's plots are rendered: many distinct colours, and the red / blue trajectory lines
    assert img.std() > 20
    colours = np.unique((img // 32).reshape(-1, 3), axis=0)
    assert len(colours) > 40
    red = (img[..., 0] > 180) & (img[..., 1] < 90) & (img[..., 2] < 90)
    blue = (img[..., 2] > 150) & (img[..., 0] < 80)
    assert red.sum() > 200 and blue.sum() > 200


def test_helpers():
    assert top_view_axes(np.array([[0, 0, 0], [1, 5, 0.1], [2, 0, 0.2]])) == (0, 1)
    assert evenly(list(range(10)), 3) == [0, 4, 9] and evenly([1, 2], 5) == [1, 2]
    assert preview_indices(100, [7, 50], count=3) == [0, 7, 50, 99]


def test_finish_run_writes_the_mask_overview(run_dir):
    import cv2

    finish_run(run_dir, types.SimpleNamespace(), warn=lambda m: None)
    pic = cv2.imread(str(run_dir / "masks_overlay.jpg"))
    assert pic is not None and pic.shape[0] > 50 and pic.shape[1] > 200
    masked = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE).mean() for p in sorted((run_dir / "masks").glob("*.png"))]
    if max(masked) > 0:  # the tint: pixels far redder than they are blue
        b, r = pic[..., 0].astype(int), pic[..., 2].astype(int)
        assert ((r - b) > 80).mean() > 0.001


def test_the_report_is_titled_by_the_run_not_its_temporary_folder(run_dir):
    html = write_report(run_dir, title="demo").read_text()
    assert "<title>rosejax run: demo</title>" in html
    assert f"rosejax run: {run_dir.resolve().name}</h1>" in write_report(run_dir).read_text()
