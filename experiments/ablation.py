"""The ablation table: (a) no long-term keyframe, (b) no semantic consistency L_sc, (c) no
occlusion-aware keyframes / L_occ, and the full system; ATE per sequence.

    python -m experiments.ablation [ROOT] [--variants full a b c all_off] [options of experiments.common]

The switches are the package's configs rosejax/config/ablation/*.yaml (no_long_term.yaml,
no_semantic_consistency.yaml, no_occlusion_keyframes.yaml, all_off.yaml), each applied on top
of --config (or the package defaults) with the same --set overrides. ROOT: a folder of
sequences; every sequence folder found in it (up to three levels down) is a column, or give them
with --sequence. Without ROOT: the synthetic walker preset and teddy_walker_dev.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import rosejax.config
from experiments import common, paper
from experiments.datasets import Sequence, shared_data, synthetic_standin, _candidates
from experiments.runner import ExperimentError
from experiments.tables import Table, average, cell, write_tables

NAME = "ablation"
TITLE = "Ablation: ATE RMSE [cm]"
ABLATION_DIR = Path(rosejax.config.__file__).resolve().parent / "ablation"
#: variant -> (row label, the ablation config file; None: the full system)
VARIANTS = {
    "a": ("(a) w/o long-term keyframe (M_global)", "no_long_term.yaml"),
    "b": ("(b) w/o semantic consistency L_sc", "no_semantic_consistency.yaml"),
    "c": ("(c) w/o occlusion-aware keyframes, L_occ", "no_occlusion_keyframes.yaml"),
    "all_off": ("w/o (a), (b) and (c) (not a row of the paper)", "all_off.yaml"),
    "full": ("full system", None),
}
DEFAULT_VARIANTS = ("a", "b", "c", "full")


def standins(args) -> list[Sequence]:
    frames, size = (common.QUICK_FRAMES, common.QUICK_SIZE) if args.quick else (None, None)
    c = common.cache_dir(args)
    out = [Sequence("synthetic walker", str(synthetic_standin(c, "walker", frames, size)), "the paper's dynamic scenes")]
    if not args.quick:
        out.append(Sequence("teddy_walker_dev", str(shared_data() / "teddy_walker_dev"), "the paper's dynamic scenes"))
    return out


def variant_config(args, variant: str, cache: Path) -> str | None:
    """The config file of a variant: the ablation file itself, or (with --config) a small file
    that inherits --config and then applies the ablation's switches."""
    fname = VARIANTS[variant][1]
    if fname is None:
        return args.config
    switch = ABLATION_DIR / fname
    if not args.config:
        return str(switch)
    import yaml

    body = yaml.safe_load(switch.read_text()) or {}
    folder = cache / "configs"
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / f"{Path(args.config).stem}+{Path(fname).stem}.yaml"
    text = yaml.safe_dump({"inherit_from": str(Path(args.config).resolve()), **body}, sort_keys=False)
    if not out.is_file() or out.read_text() != text:
        out.write_text(text)
    return str(out)


def table(seqs, outcomes, variants, notes, seeds) -> Table:
    cells = common.by_cell(outcomes)
    cols = ["Variant"] + [s.label for s in seqs] + ["Avg. (ours)", "Avg. (paper)"]
    rows = []
    for v in variants:
        texts, nums = [], []
        for s in seqs:
            t, n = cell(cells.get((s.label, v), []), "ate_sim3_cm")
            texts.append(t)
            nums.append(n)
        rows.append([VARIANTS[v][0]] + texts + [average(nums), paper.cell(paper.ABLATION.get(v))])
    foot = ["ATE RMSE in cm (Sim(3)); " + ("one seed" if len(seeds) == 1 else f"mean ± sd over seeds {seeds}") + ".",
            "The paper's ablation numbers are not available offline (n/a)."]
    return Table(TITLE, cols, rows, notes, foot)


def main(argv=None) -> int:
    ap = common.parser(NAME, __doc__)
    ap.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS), choices=list(VARIANTS))
    args = ap.parse_args(argv)
    try:
        if args.root and not args.sequence:  # every sequence folder of ROOT
            args.sequence = [f"{p.name}={p}" for p in _candidates(Path(args.root).resolve())]
            if not args.sequence:
                raise ExperimentError(f"{args.root}: no sequence folder (rgb.txt) found")
        seqs, notes = common.resolve_sequences(args, {}, standins)
        cache = common.cache_dir(args)
        variants = {v: variant_config(args, v, cache) for v in args.variants}
        outcomes = common.execute(args, common.specs_for(args, seqs, variants))
        tab = table(seqs, outcomes, args.variants, notes, args.seeds)
        paths = write_tables(common.out_dir(args, NAME), NAME, [tab], common.preamble(NAME, TITLE))
    except ExperimentError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(tab.markdown())
    print("wrote " + ", ".join(map(str, paths)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
