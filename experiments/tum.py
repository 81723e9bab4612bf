"""TUM RGB-D fr3 dynamic sequences: ATE, in the paper's layout beside its numbers.

    python -m experiments.tum [ROOT] [options of experiments.common]

ROOT holds the TUM folders (``rgbd_dataset_freiburg3_walking_xyz`` ...). Without ROOT:
teddy_walker_dev (real fr3 frames with a synthetic walker, stands in for walking_*) and
tum_fr3_teddy (real fr3 teddy, for the static/sitting rows).
"""

from __future__ import annotations

import sys

from experiments import common, paper
from experiments.datasets import Sequence, shared_data

NAME = "tum"
TITLE = "TUM RGB-D fr3 dynamic: ATE RMSE [cm]"
#: the fr3 dynamic sequences, short name -> folder-name pattern
SEQUENCES = {f"{a}_{m}": rf"freiburg3_{a}_{m}(_validation)?$"
             for a in ("walking", "sitting") for m in ("xyz", "static", "rpy", "halfsphere")}


def standins(args) -> list[Sequence]:
    d = shared_data()
    return [Sequence("teddy_walker_dev", str(d / "teddy_walker_dev"), "fr3 walking_* (a walker in a real fr3 scene)"),
            Sequence("tum_fr3_teddy", str(d / "tum_fr3_teddy"), "fr3 sitting_* / static (real fr3, small motion)")]


def main(argv=None) -> int:
    return common.ate_experiment(argv, NAME, TITLE, __doc__, SEQUENCES, standins, paper.TUM_ATE_CM, paper.TUM_ATE_AVG_CM)


if __name__ == "__main__":
    sys.exit(main())
