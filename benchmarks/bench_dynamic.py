"""Dynamic-scene benchmark (issue 5): motion-mask quality, ATE against the static twin, and
whether the background behind the mover was filled in.

    python benchmarks/bench_dynamic.py [--case walker_dev|moved|walker|crowd|all] [--set key=value ...]
                                       [--work DIR] [--seed S] [--static-preset]

Cases:
  walker_dev  ../shared/data/teddy_walker_dev against ../shared/data/tum_fr3_teddy (monocular):
              mean mask IoU vs masks/, ATE of both, and PSNR of the final map rendered at the
              estimated poses against the CLEAN teddy frames inside the walker's GT mask
  moved       the synthetic `moved` preset against its static twin `static_moved` (the same room
              and camera path without the chair): share of the frames in which the chair is
              visible (GT mask non-empty) where >= 50 % of its pixels are masked, ATE of both;
              with --static-preset also against the `static` preset, whose camera sweeps a wider
              pan over 60 frames (a different trajectory: its ATE is no baseline for moved's)
  walker / crowd  synthetic presets: mask IoU, ATE
--seed: the synthetic presets' seed (another room texture draw and camera path; default 0).
Prints one table row per case; the run folders stay in --work for inspection (masks/,
semantics/, log.txt with per-frame mask statistics).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
#: a frame counts as "masked" for the moved preset when this share of the object is covered
MOVED_COVER: float = 0.5


def run(seq: Path, out: Path, sets: list[str]) -> dict:
    cmd = [sys.executable, "-m", "rosejax.run", str(seq), "--out", str(out), "--quiet"]
    for s in sets:
        cmd += ["--set", s]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT)
    m = json.loads((out / "metrics.json").read_text())
    m["wall_s"] = time.perf_counter() - t0
    return m


def render(run_dir: Path, out: Path, size=(320, 240)) -> Path:
    subprocess.run([sys.executable, "-m", "rosejax.raster", str(run_dir), "--out", str(out), "--frames", "all",
                    "--size", f"{size[0]}x{size[1]}"], check=True, cwd=ROOT)
    return out


def masked_psnr(render_dir: Path, seq_dir: Path, clean_dir: Path, size=(320, 240)) -> tuple[float, int]:
    """PSNR (dB, pooled over all pixels) of the renders against the clean frames of the same
    timestamps, inside the GT masks of seq_dir. -> (psnr, pixels)."""
    from rosejax.io import open_sequence

    seq = open_sequence(seq_dir, size=size)
    clean = open_sequence(clean_dir, size=size)
    cts = np.asarray(clean.timestamps)
    se, npx = 0.0, 0
    for i in range(len(seq)):
        gt = seq.load_mask(i)
        if gt is None or not gt.any():
            continue
        j = int(np.argmin(np.abs(cts - seq.timestamps[i])))
        if abs(cts[j] - seq.timestamps[i]) > 0.02:
            continue
        r = cv2.imread(str(render_dir / f"{seq.stems[i]}.png"))
        if r is None:
            continue
        r = cv2.cvtColor(r, cv2.COLOR_BGR2RGB).astype(np.float64) / 255
        c = clean.load_rgb(j).astype(np.float64) / 255
        se += float(np.sum((r[gt] - c[gt]) ** 2))
        npx += int(gt.sum()) * 3
    return (10 * np.log10(1.0 / (se / max(npx, 1))) if npx else float("nan")), npx // 3


def moved_cover(run_dir: Path, seq_dir: Path) -> tuple[float, int]:
    from rosejax.io import open_sequence

    seq = open_sequence(seq_dir)
    hits, vis = 0, 0
    for i in range(len(seq)):
        gt = seq.load_mask(i)
        if gt is None or not gt.any():
            continue
        m = cv2.imread(str(run_dir / "masks" / f"{seq.stems[i]}.png"), cv2.IMREAD_GRAYSCALE) > 127
        vis += 1
        hits += (m & gt).sum() >= MOVED_COVER * gt.sum()
    return hits / max(vis, 1), vis


def synthetic(preset: str, work: Path, seed: int = 0) -> Path:
    d = work / (f"data_{preset}" if seed == 0 else f"data_{preset}_s{seed}")
    if not d.exists():
        subprocess.run([sys.executable, "-m", "rosejax.data.synthetic", str(d), "--preset", preset,
                        "--seed", str(seed)], check=True, cwd=ROOT)
    return d


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="all", choices=["walker_dev", "moved", "walker", "crowd", "all"])
    ap.add_argument("--set", action="append", default=[], help="config override for every run")
    ap.add_argument("--work", default="/tmp/rosejax-bench-dynamic")
    ap.add_argument("--tag", default="default", help="name of this configuration in the run folders")
    ap.add_argument("--seed", type=int, default=0, help="seed of the synthetic presets")
    ap.add_argument("--static-preset", action="store_true",
                    help="moved: also run the `static` preset (another camera path) and report its ratio")
    args = ap.parse_args()
    if args.seed != 0:
        args.tag = f"{args.tag}-s{args.seed}"
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    cases = ["walker_dev", "moved", "walker", "crowd"] if args.case == "all" else [args.case]
    rows = []
    for case in cases:
        tag = f"{case}-{args.tag}"
        if case == "walker_dev":
            dyn, clean = DATA / "teddy_walker_dev", DATA / "tum_fr3_teddy"
            m = run(dyn, work / tag, args.set)
            ref = run(clean, work / f"teddy-{args.tag}", args.set)
            psnr, npx = masked_psnr(render(work / tag, work / f"{tag}-render"), dyn, clean)
            rows.append(dict(case=case, iou=m.get("mask_mean_iou"), precision=m.get("mask_mean_precision"),
                             recall=m.get("mask_mean_recall"), ate_cm=m.get("ate_sim3_cm"),
                             ate_static_cm=ref.get("ate_sim3_cm"),
                             ate_ratio=m.get("ate_sim3_cm", np.nan) / ref.get("ate_sim3_cm", np.nan),
                             psnr_in_mask_db=round(psnr, 2), mask_ms=m.get("mask_ms_median"),
                             s_per_frame=m.get("seconds_per_frame")))
        elif case == "moved":
            dyn, twin = synthetic("moved", work, args.seed), synthetic("static_moved", work, args.seed)
            m = run(dyn, work / tag, args.set)
            ref = run(twin, work / f"static_moved-{args.tag}", args.set)
            cover, vis = moved_cover(work / tag, dyn)
            row = dict(case=case, masked_frames=round(cover, 3), visible_frames=vis,
                       iou=m.get("mask_mean_iou"), ate_cm=m.get("ate_sim3_cm"),
                       ate_static_cm=ref.get("ate_sim3_cm"),
                       ate_ratio=m.get("ate_sim3_cm", np.nan) / ref.get("ate_sim3_cm", np.nan),
                       mask_ms=m.get("mask_ms_median"), s_per_frame=m.get("seconds_per_frame"))
            if args.static_preset:
                other = run(synthetic("static", work, args.seed), work / f"static-{args.tag}", args.set)
                row.update(ate_static_preset_cm=other.get("ate_sim3_cm"),
                           ate_ratio_static_preset=m.get("ate_sim3_cm", np.nan) / other.get("ate_sim3_cm", np.nan))
            rows.append(row)
        else:
            dyn = synthetic(case, work, args.seed)
            m = run(dyn, work / tag, args.set)
            rows.append(dict(case=case, iou=m.get("mask_mean_iou"), precision=m.get("mask_mean_precision"),
                             recall=m.get("mask_mean_recall"), ate_cm=m.get("ate_sim3_cm"),
                             mask_ms=m.get("mask_ms_median"), s_per_frame=m.get("seconds_per_frame")))
        print(json.dumps(rows[-1]), flush=True)
    print(f"config: {args.tag} {' '.join(args.set)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
