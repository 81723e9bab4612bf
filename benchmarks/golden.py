"""Behaviour-preservation check for refactors: run the embedded demo and the synthetic `walker`
with two versions of the code and compare what they wrote.

    python benchmarks/golden.py --before REV [--after worktree|REV] [--work DIR] [--cases demo,walker]
    python benchmarks/golden.py --compare RUN_A RUN_B          # two existing run folders

Each version runs from its own git worktree (built in place with ``setup.py build_ext``), on
the same generated sequence (written once, by the `before` version's generator), as
``python -m rosejax.run``. Compared, per case:
  - trajectory positions: max |p_a - p_b| over the frames, relative to the path length [<= 1e-5]
  - masks: share of pixels (all frames) that agree [>= 99.9 %]
  - Gaussian counts (gaussians.ply vertices): relative difference [<= 0.1 %]
and beside them ATE, mask IoU and seconds from each run's metrics.json. Exit status 1 when a
case misses one of the three thresholds.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
#: the thresholds of the stages issue
POS_TOL, MASK_AGREE, COUNT_TOL = 1e-5, 0.999, 1e-3
#: the cases: (synthetic preset, frames)
CASES = {"demo": ("demo", 48), "walker": ("walker", None)}


def _sh(cmd, cwd, env=None):
    subprocess.run(cmd, cwd=cwd, env=env, check=True)


def checkout(rev: str, work: Path) -> Path:
    """A built worktree of ``rev`` ('worktree': this checkout as it is)."""
    if rev == "worktree":
        return ROOT
    tree = work / f"tree-{rev}"
    if not tree.exists():
        _sh(["git", "worktree", "add", "--detach", str(tree), rev], cwd=ROOT)
        _sh([sys.executable, "setup.py", "-q", "build_ext", "--inplace"], cwd=tree)
    return tree


def _env(tree: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(tree)
    return env


def sequence(case: str, tree: Path, work: Path) -> Path:
    preset, frames = CASES[case]
    seq = work / f"seq-{case}"
    if not seq.exists():
        cmd = [sys.executable, "-m", "rosejax.data.synthetic", str(seq), "--preset", preset]
        if frames:
            cmd += ["--frames", str(frames)]
        _sh(cmd, cwd=tree, env=_env(tree))
    return seq


def run(tree: Path, seq: Path, out: Path, preimport: str | None = None) -> Path:
    """``python -m rosejax.run SEQ`` with ``tree``'s code; ``preimport``: modules imported before
    rosejax.run (comma-separated), to give two versions the same import order (see --preimport)."""
    if not (out / "metrics.json").exists():
        args = [str(seq), "--out", str(out), "--quiet"]
        if preimport:
            code = "".join(f"import {m}; " for m in preimport.split(",")) + \
                "import sys; from rosejax.run import main; sys.exit(main(sys.argv[1:]))"
            cmd = [sys.executable, "-c", code] + args
        else:
            cmd = [sys.executable, "-m", "rosejax.run"] + args
        _sh(cmd, cwd=tree, env=_env(tree))
    return out


def _positions(run_dir: Path) -> np.ndarray:
    rows = [ln.split() for ln in (run_dir / "trajectory.txt").read_text().splitlines()
            if ln.strip() and not ln.startswith("#")]
    return np.array([[float(v) for v in r[1:4]] for r in rows])


def _ply_vertices(path: Path) -> int:
    with open(path, "rb") as f:
        for line in f:
            if line.startswith(b"element vertex"):
                return int(line.split()[2])
            if line.startswith(b"end_header"):
                break
    raise ValueError(f"{path}: no vertex count in the header")


def compare(a: Path, b: Path) -> dict:
    pa, pb = _positions(a), _positions(b)
    if pa.shape != pb.shape:
        return dict(ok=False, why=f"trajectories differ in length ({len(pa)} vs {len(pb)})")
    length = float(np.sum(np.linalg.norm(np.diff(pa, axis=0), axis=1)))
    pos = float(np.max(np.linalg.norm(pa - pb, axis=1))) / max(length, 1e-12)
    agree = total = 0
    names = sorted(p.name for p in (a / "masks").glob("*.png"))
    for name in names:
        ma = cv2.imread(str(a / "masks" / name), cv2.IMREAD_GRAYSCALE)
        mb = cv2.imread(str(b / "masks" / name), cv2.IMREAD_GRAYSCALE)
        if mb is None:
            return dict(ok=False, why=f"{b / 'masks' / name} missing")
        agree += int(np.sum((ma > 127) == (mb > 127)))
        total += ma.size
    mask = agree / max(total, 1)
    na, nb = _ply_vertices(a / "gaussians.ply"), _ply_vertices(b / "gaussians.ply")
    count = abs(na - nb) / max(na, 1)
    ma_, mb_ = (json.loads((d / "metrics.json").read_text()) for d in (a, b))
    ok = pos <= POS_TOL and mask >= MASK_AGREE and count <= COUNT_TOL
    return dict(ok=ok, pos_rel=pos, path_m=length, mask_agree=mask, gaussians=(na, nb), count_rel=count,
                ate_cm=(ma_.get("ate_sim3_cm"), mb_.get("ate_sim3_cm")),
                iou=(ma_.get("mask_mean_iou"), mb_.get("mask_mean_iou")),
                seconds=(ma_.get("seconds_total"), mb_.get("seconds_total")))


def report(case: str, r: dict) -> None:
    if "why" in r:
        print(f"{case}: FAIL ({r['why']})")
        return
    print(f"{case}: {'OK' if r['ok'] else 'FAIL'}  positions {r['pos_rel']:.2e} of the {r['path_m']:.3f} m path "
          f"[<= {POS_TOL:g}], masks agree {r['mask_agree']:.5%} [>= {MASK_AGREE:.1%}], Gaussians "
          f"{r['gaussians'][0]} / {r['gaussians'][1]} ({r['count_rel']:.3%}) [<= {COUNT_TOL:.1%}]; "
          f"ATE {r['ate_cm'][0]} / {r['ate_cm'][1]} cm, IoU {r['iou'][0]} / {r['iou'][1]}, "
          f"{r['seconds'][0]} / {r['seconds'][1]} s")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", help="git revision of the reference version")
    ap.add_argument("--after", default="worktree", help="git revision or 'worktree' (default)")
    ap.add_argument("--work", default=None, help="folder for worktrees, sequences and runs (kept)")
    ap.add_argument("--cases", default="demo,walker")
    ap.add_argument("--compare", nargs=2, metavar="RUN", help="compare two existing run folders")
    ap.add_argument("--before-preimport", default=None, metavar="MODULES",
                    help="modules the `before` run imports first (28763c9 gives other numbers when rosejax.masks is "
                         "imported before rosejax.run: pass rosejax.masks to compare with today's import order)")
    args = ap.parse_args(argv)
    if args.compare:
        r = compare(Path(args.compare[0]), Path(args.compare[1]))
        report("runs", r)
        return 0 if r["ok"] else 1
    if not args.before:
        ap.error("--before REV (or --compare A B) is required")
    work = Path(args.work or tempfile.mkdtemp(prefix="rosejax-golden-")).resolve()
    work.mkdir(parents=True, exist_ok=True)
    before, after = checkout(args.before, work), checkout(args.after, work)
    fails = 0
    for case in args.cases.split(","):
        seq = sequence(case, before, work)
        a = run(before, seq, work / f"run-{case}-before{'-pre' if args.before_preimport else ''}",
                args.before_preimport)
        b = run(after, seq, work / f"run-{case}-after")
        r = compare(a, b)
        report(case, r)
        fails += not r["ok"]
    print(f"runs kept in {work}")
    return 1 if fails else 0


if __name__ == "__main__":
    sys.exit(main())
