"""Tracking loss and relocalisation on TUM fr3/teddy with a cut and with dead frames (issue 29, part 2).

    python benchmarks/bench_reloc.py [--cases full,cut,black,blur] [--work DIR] [--src TEDDY_DIR]
                                     [--set key=value ...] [--eval-only]

Makes, under WORK/seq/ (symbolic links to ../shared/data/tum_fr3_teddy's images, its calibration
and ground truth):

- ``full``:  the 200 frames;
- ``cut``:   frames 80-119 removed (the camera jumps about 35 cm and 27 degrees between 79 and 120);
- ``black``: frames 100-114 replaced by black images;
- ``blur``:  frames 100-114 replaced by a Gaussian blur of sigma 25 px (at 640x480).

runs ``python -m rosejax.run`` on each into WORK/runs/<case> (``--set`` is passed on), and prints
per case: the frames reported lost (by index of the run's sequence and of the original 200), the
relocalisations, and the ATE (Sim(3), cm) over every tracked frame, over the tracked frames after
the cut (original frame >= 120 for ``cut``, >= 100 for the others: the same frames in ``full``,
aligned with the whole of ``full``) and, for black / blur, over the frames that were not replaced.
Results: docs/design/reloc.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

SRC = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "tum_fr3_teddy"
CUT = range(80, 120)
DEAD = range(100, 115)


def _lines(path: Path) -> list[str]:
    return [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]


def make_sequence(out: Path, src: Path = SRC, keep=None, replace=(), kind: str = "black", n: int = 200) -> list[int]:
    """A TUM folder of src's first n frames (keep: the original indices kept; replace: the ones
    replaced by black or blurred images). -> the original index of each frame of the new one."""
    shutil.rmtree(out, ignore_errors=True)
    (out / "rgb").mkdir(parents=True)
    rows, index = [], []
    for i, line in enumerate(_lines(src / "rgb.txt")[:n]):
        if keep is not None and i not in keep:
            continue
        name = line.split()[1]
        if i in replace:
            img = cv2.imread(str(src / name))
            img = np.zeros_like(img) if kind == "black" else cv2.GaussianBlur(img, (0, 0), 25)
            cv2.imwrite(str(out / name), img)
        else:
            os.symlink((src / name).resolve(), out / name)
        rows.append(line)
        index.append(i)
    (out / "rgb.txt").write_text("# color images\n" + "\n".join(rows) + "\n")
    for f in ("groundtruth.txt", "calibration.txt"):
        shutil.copy(src / f, out / f)
    return index


CASES = {
    "full": dict(),
    "cut": dict(keep=set(range(200)) - set(CUT)),
    "black": dict(replace=set(DEAD), kind="black"),
    "blur": dict(replace=set(DEAD), kind="blur"),
}


def read_run(run: Path):
    """(status per frame, tracked (N,) bool, trajectory, metrics) of a run folder."""
    from rosejax.io import read_tum_trajectory

    rows = [ln.split() for ln in _lines(run / "frames.txt")]
    status = [r[4] if len(r) > 4 else ("tracked" if r[3] == "1" else "untracked") for r in rows]
    tracked = np.array([r[3] == "1" for r in rows])
    return status, tracked, read_tum_trajectory(run / "trajectory.txt"), json.loads((run / "metrics.json").read_text())


def ate_cm(gt, traj, use: np.ndarray, subset: np.ndarray | None = None) -> float:
    """Sim(3) ATE (cm) of the frames ``use`` (aligned on all of them), RMSE over ``subset`` of them."""
    from rosejax.eval import compute_ate
    from rosejax.io import Trajectory

    idx = np.flatnonzero(use)
    r = compute_ate(gt, Trajectory(traj.timestamps[idx], traj.c2w[idx]), align="sim3")
    err = r.errors_m
    if subset is not None:
        keep = np.isin(idx[r.est_index], np.flatnonzero(subset))
        err = err[keep]
    return float(np.sqrt(np.mean(err ** 2)) * 100) if len(err) else float("nan")


def ranges(frames) -> str:
    frames, out, start = sorted(frames), [], None
    for k, i in enumerate(frames):
        start = i if start is None else start
        if k + 1 == len(frames) or frames[k + 1] != i + 1:
            out.append(f"{start}-{i}" if i > start else f"{start}")
            start = None
    return ", ".join(out) or "none"


def evaluate(work: Path, cases: list[str], src: Path = SRC) -> list[dict]:
    from rosejax.io import open_sequence

    gt = open_sequence(src).gt_trajectory()
    rows = []
    for case in cases:
        run = work / "runs" / case
        if not (run / "frames.txt").is_file():
            continue
        index = np.array(json.loads((work / "seq" / f"{case}.index.json").read_text()))
        status, tracked, traj, m = read_run(run)
        after = index >= (CUT.stop if case == "cut" else DEAD.start)
        others = ~np.isin(index, list(DEAD)) if case in ("black", "blur") else np.ones(len(index), bool)
        lost = [i for i, s in enumerate(status) if s == "lost"]
        row = dict(case=case, frames=len(index), lost=len(lost), lost_orig=ranges(index[lost]) if lost else "none",
                   reloc=", ".join(f"{index[e['frame']]} (kf {index[e['keyframe']]}, {e['via']})"
                                   for e in m.get("relocalised", [])) or "-",
                   ate_all=ate_cm(gt, traj, tracked), ate_after=ate_cm(gt, traj, tracked, after),
                   ate_others=ate_cm(gt, traj, tracked & others, None),
                   ate_all_frames=ate_cm(gt, traj, np.ones(len(index), bool)),
                   seconds=m.get("seconds_total"), keyframes=m.get("keyframes"))
        if case == "full":  # the same original frames as the others' "after" subsets
            for c, start in (("cut", CUT.stop), ("dead", DEAD.start)):
                row[f"ate_after_{c}"] = ate_cm(gt, traj, tracked, index >= start)
            row["ate_not_dead"] = ate_cm(gt, traj, tracked, ~np.isin(index, list(DEAD)))
        rows.append(row)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="full,cut,black,blur")
    ap.add_argument("--work", default="/tmp/bench_reloc")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--src", default=str(SRC), help="the tum_fr3_teddy folder")
    ap.add_argument("--eval-only", action="store_true")
    args = ap.parse_args(argv)
    work, cases, src = Path(args.work), args.cases.split(","), Path(args.src)
    for case in cases:
        seq = work / "seq" / case
        if not args.eval_only:
            index = make_sequence(seq, src, **CASES[case])
            (work / "seq" / f"{case}.index.json").write_text(json.dumps(index))
            cmd = [sys.executable, "-m", "rosejax.run", str(seq), "--out", str(work / "runs" / case), "--quiet"]
            for s in args.set:
                cmd += ["--set", s]
            print(" ".join(cmd), flush=True)
            subprocess.run(cmd, check=True)
    for row in evaluate(work, cases, src):
        print(json.dumps(row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
