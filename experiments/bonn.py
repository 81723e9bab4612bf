"""Bonn RGB-D Dynamic: ATE, and reconstruction accuracy / completion / completion ratio against
the ground-truth cloud, in the paper's layout beside its numbers.

    python -m experiments.bonn [ROOT] [--gt-cloud FILE] [options of experiments.common]

ROOT holds the Bonn folders (``rgbd_bonn_balloon`` ...; the GT poses are corrected by the reader).
The GT cloud: ``--gt-cloud FILE``, else per sequence the first of ``static_cloud.ply``,
``gt_cloud.ply`` or a ``*groundtruth*.ply`` in its folder, else a ``*groundtruth*.ply`` /
``*gt*.ply`` directly in ROOT. It must be in the frame of the sequence's (corrected) GT
trajectory; this frame convention could not be checked against the real Bonn files offline.
Reconstruction = the run's mesh.ply (sampled, NICE-SLAM's protocol) or, without a mesh, the
Gaussian centres; it is mapped onto GT by the Sim(3) of the camera poses (positions and
orientations, :func:`rosejax.eval.recon.map_alignment`), the GT cloud is culled to
what the GT cameras see (:func:`experiments.evaluate.recon`).
Without ROOT: the synthetic presets walker and crowd and teddy_walker_dev, each with its
static_cloud.ply.
"""

from __future__ import annotations

import sys
from pathlib import Path

from experiments import common, paper
from experiments.datasets import Sequence, shared_data, synthetic_standin
from experiments.runner import ExperimentError
from experiments.tables import Table, average, cell, write_tables

NAME = "bonn"
TITLE = "Bonn RGB-D Dynamic"
#: the Bonn sequences of the Wild-SLAM reference configs (shared/reference/calibrations.md);
#: which of them the paper's table uses is not available offline
SEQUENCES = {n: rf"rgbd_bonn_{n}$" for n in ("balloon", "balloon2", "crowd", "crowd2", "dynamic",
                                             "moving_nonobstructing_box", "moving_nonobstructing_box2",
                                             "person_tracking", "person_tracking2")}
RECON = (("Acc. [cm]", "recon_accuracy_cm", "accuracy_cm"), ("Comp. [cm]", "recon_completion_cm", "completion_cm"),
         ("Comp. ratio [%]", "recon_completion_ratio_pct", "completion_ratio_pct"))


def standins(args) -> list[Sequence]:
    frames, size = (common.QUICK_FRAMES, common.QUICK_SIZE) if args.quick else (None, None)
    c = common.cache_dir(args)
    out = [Sequence("synthetic walker", str(synthetic_standin(c, "walker", frames, size)), "a person crossing the room")]
    if not args.quick:
        out.append(Sequence("synthetic crowd", str(synthetic_standin(c, "crowd", frames, size)), "crowd / crowd2"))
    out.append(Sequence("teddy_walker_dev", str(shared_data() / "teddy_walker_dev"), "person_tracking (real frames)"))
    return out


def gt_cloud_for(args, seq: Sequence) -> str | None:
    if args.gt_cloud:
        return str(Path(args.gt_cloud).resolve())
    folder = Path(seq.path) if seq.path else None
    if folder is not None and folder.exists():
        folder = folder.resolve()  # a --max-frames cut links the original's files
        for name in ("static_cloud.ply", "gt_cloud.ply"):
            if (folder / name).exists():
                return str((folder / name).resolve())
        hits = sorted(folder.glob("*groundtruth*.ply"))
        if hits:
            return str(hits[0].resolve())
    if args.root:
        root = Path(args.root)
        hits = sorted(root.glob("*groundtruth*.ply")) + sorted(root.glob("*gt*.ply"))
        if hits:
            return str(hits[0].resolve())
    return None


def recon_table(seqs, outcomes, notes) -> Table:
    cells = common.by_cell(outcomes)
    cols = ["Method / sequence"] + [c[0] for c in RECON]
    rows = [["RoSe-SLAM (paper, over its Bonn sequences)"] + [paper.cell(paper.BONN_RECON[c[2]]) for c in RECON]]
    per_metric = {c[1]: [] for c in RECON}
    for s in seqs:
        row = [f"rosejax: {s.label}"]
        for _, key, _ in RECON:
            group = cells.get((s.label, "default"), [])
            errs = [o.metrics["recon_error"] for o in group if o.ok and "recon_error" in o.metrics]
            text, num = cell(group, key, missing_note="no reconstruction")
            if num is None and errs:
                text = f"failed: {errs[0]}"
            row.append(text)
            per_metric[key].append(num)
        rows.append(row)
    rows.append(["rosejax (ours, mean)"] + [average(per_metric[c[1]]) for c in RECON])
    foot = ["NICE-SLAM's protocol (rosejax.eval.recon): accuracy = mean distance map -> GT, completion = mean "
            "GT -> map, ratio = % of GT points within 5 cm; the map after the Sim(3) that aligns its camera poses "
            "(positions and orientations) onto GT's."]
    return Table("Bonn RGB-D Dynamic: reconstruction", cols, rows, notes, foot, "recon")


def main(argv=None) -> int:
    ap = common.parser(NAME, __doc__)
    ap.add_argument("--gt-cloud", help="the ground-truth cloud of every sequence")
    args = ap.parse_args(argv)
    try:
        seqs, notes = common.resolve_sequences(args, SEQUENCES, standins)
        seqs = [Sequence(s.name, s.path, s.standin, gt_cloud_for(args, s)) for s in seqs]
        specs = common.specs_for(args, seqs, evaluate=("recon",),
                                 eval_options=lambda s: {"gt_cloud": s.gt_cloud or ""})
        outcomes = common.execute(args, specs)
        ate = common.ate_table("Bonn RGB-D Dynamic: ATE RMSE [cm]", seqs, outcomes, paper.BONN_ATE_CM,
                               paper.BONN_ATE_AVG_CM, notes, args.seeds, slug="ate")
        rec = recon_table(seqs, outcomes, [])
        paths = write_tables(common.out_dir(args, NAME), NAME, [ate, rec], common.preamble(NAME, TITLE))
    except ExperimentError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(ate.markdown() + "\n" + rec.markdown())
    print("wrote " + ", ".join(map(str, paths)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
