"""SLAM speed: per-frame tracking and keyframe (mapping) milliseconds, total wall time, peak RSS
and the final Gaussian count, on TUM teddy (../shared/data/tum_fr3_teddy) and a synthetic preset.

    python benchmarks/bench_slam.py [--seq teddy|static|PATH ...] [--set key=value ...]

Medians exclude each step's first call (the compile). The time budget and the wall time include
writing the outputs (into a temporary folder). Prints one table row per sequence, plus
the ATE when the sequence has ground truth. Numbers depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TEDDY = ROOT.parent / "shared" / "data" / "tum_fr3_teddy"


def _median(xs):
    xs = list(xs)[1:]  # the first call compiles
    return float(np.median(xs)) if xs else float("nan")


def bench(path: Path, overrides: list[str]) -> dict:
    from rosejax.config import load_config
    from rosejax.eval import compute_ate
    from rosejax.io import open_sequence
    from rosejax.pipeline.driver import run_slam
    from rosejax.pipeline.context import calibration_arg

    cfg = load_config(None, overrides)
    d = cfg["data"]
    seq = open_sequence(path, size=tuple(d["size"]) if d["size"] else None, calibration=calibration_arg(d["calibration"]))
    from rosejax.run import write_outputs

    t0 = time.perf_counter()
    r = run_slam(seq, cfg, log=lambda s: None)
    with tempfile.TemporaryDirectory() as out:  # the outputs are part of the run's time
        budget = write_outputs(r, cfg, Path(out) / "run", [])["time_budget"]
    wall = time.perf_counter() - t0
    row = dict(sequence=seq.name, frames=len(seq), keyframes=len(r.keyframes), wall_s=wall, s_per_frame=wall / len(seq),
               flow_ms=_median(r.frame_ms["flow"]), track_ms=_median(r.frame_ms["track"]),
               keyframe_ms=_median(r.frame_ms["keyframe"]), ba_s=r.timings["ba"], refine_s=r.timings["refine"],
               gaussians=int(np.asarray(r.pool.active).sum()),
               peak_rss_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, focal=float(r.camera.fx),
               budget=budget)
    if seq.has_gt:
        a = compute_ate(seq.gt_trajectory(), r.trajectory, align="sim3")
        row["ate_cm"] = float(np.sqrt(np.mean(a.errors_m**2)) * 100)
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seq", action="append", help="teddy, static (synthetic preset) or a sequence folder")
    ap.add_argument("--set", action="append", default=[], help="config override")
    args = ap.parse_args()
    seqs = args.seq or ["teddy", "static"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in seqs:
            if name == "teddy":
                path = TEDDY
            elif name == "static":
                from rosejax.data.synthetic import generate_to_dir

                path = Path(tmp) / "static"
                generate_to_dir(path, "static")
            else:
                path = Path(name)
            rows.append(bench(path, args.set))
            r = rows[-1]
            print(f"{r['sequence']}: {r['frames']} frames, {r['keyframes']} keyframes, {r['wall_s']:.1f} s "
                  f"({r['s_per_frame']:.3f} s/frame); median flow+PnP {r['flow_ms']:.0f} ms, tracking step "
                  f"{r['track_ms']:.0f} ms, keyframe step {r['keyframe_ms']:.0f} ms; BA {r['ba_s']:.1f} s, "
                  f"refinement {r['refine_s']:.1f} s; {r['gaussians']} Gaussians; peak RSS {r['peak_rss_mib']:.0f} MiB"
                  + (f"; ATE {r['ate_cm']:.2f} cm" if "ate_cm" in r else ""), flush=True)
            print("  time budget (s, s/frame): " + ", ".join(f"{k} {v['s']:.1f} / {v['s_per_frame']:.3f}"
                                                         for k, v in r["budget"].items()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
