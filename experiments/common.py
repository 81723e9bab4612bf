"""What the experiment scripts share: the command line, the run list, the ATE table.

Every script::

    python -m experiments.<name> [ROOT] [--out DIR] [--cache DIR] [--jobs N | --ray ADDRESS]
        [--config FILE] [--set KEY=VALUE ...] [--seeds 0 1 ...] [--max-frames N] [--quick]
        [--sequence NAME=PATH ...]

ROOT: a dataset root; without it the offline stand-ins are used and the tables say so.
``--quick``: small settings for checking the machinery, not for numbers (QUICK_OVERRIDES, the
stand-ins cut to 12 frames, of a longer sequence one in 2 of its first 24; the table says so).
``--sequence NAME=PATH`` replaces the search: exactly these folders are the table's sequences.
Outputs: OUT/<name>.md and .csv (default OUT: runs/experiments/<name>), the runs in CACHE
(default runs/experiments/cache).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from experiments import paper
from experiments.datasets import Sequence, cut_sequence, find_sequences
from experiments.runner import ExperimentError, RunSpec, code_version, run_all
from experiments.tables import Table, average, cell

#: --quick: a config that runs a tiny sequence in about half a minute of CPU (no bundle
#: adjustment, refinement, mask rounds, mesh or features; few iterations)
QUICK_OVERRIDES = ("data.size=[96,72]", "mapping.iters=5", "mapping.init_iters=20", "tracking.iters=[5]",
                   "init.calib_frames=12", "refine.iters=0", "refine.remask_rounds=0", "ba.enabled=false",
                   "mesh.enabled=false", "features.enabled=false", "masks.person_segments=false",
                   "masks.segments=none")
QUICK_FRAMES = 12
#: --quick takes every QUICK_SPREAD-th of a longer sequence's first QUICK_SPREAD x QUICK_FRAMES
#: frames: 12 consecutive frames of a real 30 Hz clip are 0.4 s, too little motion to start a map
#: on tum_fr3_teddy (its camera rests over the first frames)
QUICK_SPREAD = 2
QUICK_SIZE = (96, 72)
DEFAULT_OUT = Path("runs") / "experiments"


def parser(name: str, doc: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=f"python -m experiments.{name}", description=doc.strip().splitlines()[0])
    ap.add_argument("root", nargs="?", help="dataset root (default: the offline stand-ins)")
    ap.add_argument("--out", help=f"folder of the tables (default {DEFAULT_OUT}/{name})")
    ap.add_argument("--cache", help=f"run cache (default {DEFAULT_OUT}/cache)")
    ap.add_argument("--jobs", type=int, default=1, help="local worker processes (default 1)")
    ap.add_argument("--ray", metavar="ADDRESS", help="run on Ray: local, auto, or ray://HOST:PORT "
                    "(pip install 'rosejax[ray]')")
    ap.add_argument("--ray-upload", action="store_true", help="ship this repository to the Ray workers")
    ap.add_argument("--config", help="base YAML config of every run")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override for every run")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="features.seed values (default 0)")
    ap.add_argument("--max-frames", type=int, default=0, help="run only the first N frames of each sequence")
    ap.add_argument("--quick", action="store_true", help="tiny settings to check the machinery (not numbers)")
    ap.add_argument("--timeout", type=float, default=None, help="seconds per run before it counts as failed")
    ap.add_argument("--sequence", action="append", default=[], metavar="NAME=PATH",
                    help="use exactly these sequence folders (repeatable)")
    return ap


def out_dir(args, name: str) -> Path:
    return Path(args.out) if args.out else DEFAULT_OUT / name


def cache_dir(args) -> Path:
    return Path(args.cache) if args.cache else DEFAULT_OUT / "cache"


def overrides(args) -> tuple[str, ...]:
    return (QUICK_OVERRIDES if args.quick else ()) + tuple(args.set)


def max_frames(args) -> int:
    return args.max_frames or (QUICK_FRAMES if args.quick else 0)


def explicit_sequences(args) -> list[Sequence] | None:
    if not args.sequence:
        return None
    seqs = []
    for item in args.sequence:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ExperimentError(f"--sequence: expected NAME=PATH, got {item!r}")
        seqs.append(Sequence(name, str(Path(path).resolve())))
    return seqs


def resolve_sequences(args, patterns: dict[str, str], standins) -> tuple[list[Sequence], list[str]]:
    """(the table's sequences, header notes saying where they come from). ``standins(args)``
    returns the stand-in list when there is no root. Sequences not found under the root are
    kept, with an empty path (their cells say 'not found')."""
    seqs = explicit_sequences(args)
    cache = cache_dir(args)
    if seqs is not None:
        notes = ["Sequences given with --sequence: " + ", ".join(f"{s.name} = {s.path}" for s in seqs) + "."]
    elif args.root:
        found = find_sequences(args.root, patterns)
        seqs = [Sequence(n, str(found[n]) if n in found else "") for n in patterns]
        missing = [n for n in patterns if n not in found]
        notes = [f"Dataset root: {Path(args.root).resolve()} ({len(found)} of {len(patterns)} of the paper's "
                 "sequences found" + (f"; not found: {', '.join(missing)}" if missing else "") + ")."]
    else:
        seqs = standins(args)
        notes = ["**No dataset root given: every sequence of this table is an offline stand-in, not one of the "
                 "paper's sequences** (" + "; ".join(f"{s.name} for {s.standin}" for s in seqs) + "). "
                 "The paper's numbers are for its real sequences and are not comparable cell by cell."]
    n = max_frames(args)
    if n:
        spread = 1 if args.max_frames else QUICK_SPREAD
        seqs = [Sequence(s.name, str(cut_sequence(s.path, n, cache, spread)) if s.path and Path(s.path).exists()
                         else s.path, s.standin, s.gt_cloud) for s in seqs]
        notes.append(f"Only the first {n} frames of each sequence were run (--max-frames)." if spread == 1 else
                     f"Only {n} frames of each sequence were run (--quick: of a longer sequence one frame in {spread} "
                     f"of its first {spread * n}).")
    if args.quick:
        notes.append("--quick: tiny settings (" + " ".join(QUICK_OVERRIDES) + "); these numbers check the machinery "
                     "and say nothing about accuracy.")
    return seqs, notes


def specs_for(args, seqs: list[Sequence], variants: dict[str, str | None] | None = None,
              evaluate: tuple[str, ...] = (), eval_options=None) -> list[RunSpec]:
    """sequences x variants (name -> config file, None: --config) x seeds. A sequence without a
    folder gets a path that does not exist, so that its cells report it."""
    variants = variants or {"default": None}
    base = str(Path(args.config).resolve()) if args.config else None  # runs start in the repository root
    specs = []
    for s in seqs:
        path = s.path or f"<not found: {s.name}>"
        for vname, cfile in variants.items():
            for seed in args.seeds:
                opts = dict(eval_options(s) if callable(eval_options) else (eval_options or {}))
                cfg = str(Path(cfile).resolve()) if cfile else base
                specs.append(RunSpec(path, s.label, vname, cfg, overrides(args), seed, evaluate, opts,
                                     args.timeout))
    return specs


def execute(args, specs: list[RunSpec], log=None):
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    return run_all(specs, cache_dir(args), jobs=args.jobs, ray_address=args.ray, use_ray=bool(args.ray),
                   ray_upload=args.ray_upload, log=log)


def by_cell(outcomes) -> dict[tuple[str, str], list]:
    """{(label, variant): [outcomes over seeds]}."""
    out: dict[tuple[str, str], list] = {}
    for o in outcomes:
        out.setdefault((o.spec.label, o.spec.variant), []).append(o)
    return out


def preamble(name: str, title: str, extra: list[str] = ()) -> list[str]:
    return [f"# {title}", "", f"Written by `python -m experiments.{name}`; rosejax code version "
            f"{code_version()}. The paper's numbers: {paper.SOURCE}; `n/a` = not available offline (never "
            "guessed)."] + list(extra)


def ate_table(title: str, seqs: list[Sequence], outcomes, paper_per_seq: dict, paper_avg, notes: list[str],
              seeds: list[int], variant: str = "default", slug: str = "") -> Table:
    """The paper's layout of an ATE table: methods as rows, sequences as columns, then Avg."""
    cells = by_cell(outcomes)
    cols = ["Method"] + [s.label for s in seqs] + ["Avg."]
    paper_row = ["RoSe-SLAM (paper)"] + [paper.cell(paper_per_seq.get(s.name)) if not s.standin
                                         else paper.NOT_AVAILABLE for s in seqs] + [paper.cell(paper_avg)]
    rows = [paper_row]
    ours, nums = [], []
    for s in seqs:
        text, num = cell(cells.get((s.label, variant), []), "ate_sim3_cm")
        ours.append(text)
        nums.append(num)
    label = "rosejax (ours)" if len(seeds) == 1 else f"rosejax (ours, mean ± sd of seeds {seeds})"
    rows.append([label] + ours + [average(nums)])
    foot = ["ATE RMSE in cm after Sim(3) alignment (monocular), evo's association (metrics.json `ate_sim3_cm` "
            "of `python -m rosejax.run`).",
            "The paper's Avg. is over its own sequences (which ones is not available offline); ours is over the "
            "columns of this table, '(k of n)' when some have no number."]
    if any(s.standin for s in seqs):
        foot.append("Stand-in columns have no published number (n/a); the paper row's Avg. is the paper's, for "
                    "orientation only.")
    return Table(title, cols, rows, notes, foot, slug)


def ate_experiment(argv, name: str, title: str, doc: str, patterns: dict[str, str], standins,
                   paper_per_seq: dict, paper_avg) -> int:
    """The whole of an ATE-table experiment (tum, wild): find or stand in the sequences, run
    them, write the table beside the paper's numbers. -> the exit code (2: one-line error)."""
    from experiments.tables import write_tables

    args = parser(name, doc).parse_args(argv)
    try:
        seqs, notes = resolve_sequences(args, patterns, standins)
        outcomes = execute(args, specs_for(args, seqs))
        table = ate_table(title, seqs, outcomes, paper_per_seq, paper_avg, notes, args.seeds)
        paths = write_tables(out_dir(args, name), name, [table], preamble(name, title))
    except ExperimentError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(table.markdown())
    print("wrote " + ", ".join(map(str, paths)))
    return 0
