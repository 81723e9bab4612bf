"""Reproducing the paper's tables with rosejax (issue 30, parts 4 and 5).

    python -m experiments.tum [ROOT]        TUM RGB-D fr3 dynamic: ATE
    python -m experiments.bonn [ROOT]       Bonn RGB-D Dynamic: ATE and reconstruction
    python -m experiments.wild [ROOT]       Wild-SLAM MoCap: ATE
    python -m experiments.ablation [ROOT]   the ablation (a) (b) (c) of rosejax/config/ablation
    python -m experiments.runtime [ROOT]    time per frame of tracking and mapping

Common options: :mod:`experiments.common`; the runner (local pool, Ray, cache):
:mod:`experiments.runner`; the paper's numbers and where they come from: :mod:`experiments.paper`.
Without ROOT each uses offline stand-ins and its table says so.
"""
