"""Wild-SLAM MoCap: ATE, in the paper's layout beside its numbers.

    python -m experiments.wild [ROOT] [options of experiments.common]

ROOT holds the Wild-SLAM MoCap folders (ANYmal1, ANYmal2, basketball, crowd, person_tracking,
racket, stones, table_tracking1, table_tracking2, umbrella) in TUM layout; the reader applies the
per-sequence published calibration when a folder has none (``--set data.calibration=published``).
Without ROOT: the synthetic presets crowd (two walkers and a ball) and moved (a carried chair).
"""

from __future__ import annotations

import sys

from experiments import common, paper
from experiments.datasets import Sequence, synthetic_standin

NAME = "wild"
TITLE = "Wild-SLAM MoCap: ATE RMSE [cm]"
SEQUENCES = {n: rf"^{n}$" for n in ("ANYmal1", "ANYmal2", "basketball", "crowd", "person_tracking", "racket",
                                    "stones", "table_tracking1", "table_tracking2", "umbrella")}


def standins(args) -> list[Sequence]:
    frames, size = (common.QUICK_FRAMES, common.QUICK_SIZE) if args.quick else (None, None)
    c = common.cache_dir(args)
    return [Sequence("synthetic crowd", str(synthetic_standin(c, "crowd", frames, size)), "crowded MoCap scenes"),
            Sequence("synthetic moved", str(synthetic_standin(c, "moved", frames, size)), "moved objects (table_*)")]


def main(argv=None) -> int:
    return common.ate_experiment(argv, NAME, TITLE, __doc__, SEQUENCES, standins, paper.WILD_ATE_CM, paper.WILD_ATE_AVG_CM)


if __name__ == "__main__":
    sys.exit(main())
