"""The runtime table: tracking and mapping time per frame, beside the paper's.

    python -m experiments.runtime [ROOT] [options of experiments.common]

ROOT: a folder of sequences (every sequence folder found, or --sequence). Without ROOT: the
synthetic demo preset and teddy_walker_dev. Times are metrics.json's ``timings`` of each run
(seconds of the stages step_track, step_map, total), divided by the number of frames: they
include JAX's compilation on the first calls, unlike a steady-state per-frame time. The device
is JAX's default device of the worker that ran it.
"""

from __future__ import annotations

import sys
from pathlib import Path

from experiments import common, paper
from experiments.datasets import Sequence, _candidates, shared_data, synthetic_standin
from experiments.runner import ExperimentError, resolved_config
from experiments.tables import Table, cell, write_tables

NAME = "runtime"
TITLE = "Runtime per frame"


def standins(args) -> list[Sequence]:
    frames, size = (common.QUICK_FRAMES, common.QUICK_SIZE) if args.quick else (None, None)
    c = common.cache_dir(args)
    out = [Sequence("synthetic demo", str(synthetic_standin(c, "demo", frames, size)), "the paper's sequences")]
    if not args.quick:
        out.append(Sequence("teddy_walker_dev", str(shared_data() / "teddy_walker_dev"), "the paper's sequences"))
    return out


def _per_frame(stage: str, scale: float):
    def get(m):
        t = m.get("timings", {}).get(stage)
        return None if t is None or not m.get("frames") else t / m["frames"] * scale
    return get


def table(seqs, outcomes, specs, notes) -> Table:
    cells = common.by_cell(outcomes)
    cols = ["Method / sequence", "Device", "Tracking [ms/frame]", "Mapping [ms/frame]", "Total [s/frame]",
            "Tracking iters", "Mapping iters", "Frames"]
    p = paper.RUNTIME
    rows = [["RoSe-SLAM (paper)", p["device"], paper.cell(p["tracking_ms_per_frame"], 1),
             paper.cell(p["mapping_ms_per_frame"], 1), paper.NOT_AVAILABLE, str(p["tracking_iters"]),
             str(p["mapping_iters"]), paper.NOT_AVAILABLE]]
    spec_of = {s.label: s for s in specs}
    for s in seqs:
        group = cells.get((s.label, "default"), [])
        ok = [o for o in group if o.ok]
        try:
            cfg = resolved_config(spec_of[s.label])
            iters = ("+".join(str(i) for i in cfg["tracking"]["iters"]), str(cfg["mapping"]["iters"]))
        except Exception:  # a config that does not load: the run's cell says why
            iters = (paper.NOT_AVAILABLE, paper.NOT_AVAILABLE)
        rows.append([f"rosejax: {s.label}", ok[0].metrics.get("device", "?") if ok else paper.NOT_AVAILABLE,
                     cell(group, _per_frame("step_track", 1000.0), 1)[0],
                     cell(group, _per_frame("step_map", 1000.0), 1)[0],
                     cell(group, _per_frame("total", 1.0), 3)[0], *iters,
                     str(ok[0].metrics.get("frames", "")) if ok else paper.NOT_AVAILABLE])
    foot = ["ms per input frame: the stage's total time over the run divided by its frames (rosejax tracks "
            "photometrically only keyframes and PnP failures by default, and maps keyframes only), compilation "
            "included; 'Total' is the whole run per frame. The paper's per-frame times are for an RTX 4090."]
    return Table(TITLE, cols, rows, notes, foot)


def main(argv=None) -> int:
    args = common.parser(NAME, __doc__).parse_args(argv)
    try:
        if args.root and not args.sequence:
            args.sequence = [f"{p.name}={p}" for p in _candidates(Path(args.root).resolve())]
            if not args.sequence:
                raise ExperimentError(f"{args.root}: no sequence folder (rgb.txt) found")
        seqs, notes = common.resolve_sequences(args, {}, standins)
        specs = common.specs_for(args, seqs, evaluate=("device",))
        outcomes = common.execute(args, specs)
        tab = table(seqs, outcomes, specs, notes)
        paths = write_tables(common.out_dir(args, NAME), NAME, [tab], common.preamble(NAME, TITLE))
    except ExperimentError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(tab.markdown())
    print("wrote " + ", ".join(map(str, paths)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
