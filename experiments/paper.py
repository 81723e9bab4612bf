"""The paper's published numbers, as far as they are available offline.

Source: ../shared/DESIGN.md, section "The paper in one page", paragraph "Paper's reported
numbers, for orientation" (the only offline copy of any of the paper's numbers; the paper's
tables themselves are not available here, and neither is its text in the search corpus). It
gives:

- TUM RGB-D fr3 dynamic ATE (cm): average 1.3; walking_rpy 2.7, walking_xyz 1.2,
  walking_static 0.5, sitting_xyz 0.8;
- Wild-SLAM MoCap ATE: average 0.46 cm;
- Bonn reconstruction: accuracy 7.54 cm, completion 12.87 cm, completion ratio 43.68 %;
- runtime: tracking 97.5 ms and mapping 216.7 ms per frame on an RTX 4090 with 40 tracking and
  60 mapping iterations.

Everything else (per-sequence Bonn ATE and reconstruction, per-sequence Wild-SLAM ATE, the TUM
sequences not listed above, every ablation number) is None here and "n/a" in the tables: not
available offline, never guessed. Which sequences the paper's averages are taken over is not
known either; our averages are over the sequences of our table.
"""

from __future__ import annotations

SOURCE = "../shared/DESIGN.md ('Paper's reported numbers, for orientation')"
NOT_AVAILABLE = "n/a"

#: TUM fr3 ATE RMSE (cm) per sequence, short names as in experiments.tum.SEQUENCES
TUM_ATE_CM: dict[str, float | None] = {
    "walking_xyz": 1.2, "walking_static": 0.5, "walking_rpy": 2.7, "walking_halfsphere": None,
    "sitting_xyz": 0.8, "sitting_static": None, "sitting_rpy": None, "sitting_halfsphere": None,
}
TUM_ATE_AVG_CM: float | None = 1.3

#: Wild-SLAM MoCap ATE (cm): only the average is available
WILD_ATE_CM: dict[str, float | None] = {}
WILD_ATE_AVG_CM: float | None = 0.46

#: Bonn: no per-sequence number is available; the reconstruction figures as given (over the
#: paper's Bonn sequences)
BONN_ATE_CM: dict[str, float | None] = {}
BONN_ATE_AVG_CM: float | None = None
BONN_RECON: dict[str, float | None] = {"accuracy_cm": 7.54, "completion_cm": 12.87,
                                       "completion_ratio_pct": 43.68}

#: ablation (a) w/o long-term keyframe, (b) w/o L_sc, (c) w/o occlusion-aware keyframes, full:
#: none of its numbers is available offline
ABLATION: dict[str, float | None] = {"a": None, "b": None, "c": None, "full": None}

RUNTIME: dict[str, object] = {"tracking_ms_per_frame": 97.5, "mapping_ms_per_frame": 216.7,
                              "device": "RTX 4090", "tracking_iters": 40, "mapping_iters": 60}


def cell(value: float | None, digits: int = 2) -> str:
    """A published number as a table cell ("n/a" when not available)."""
    return NOT_AVAILABLE if value is None else f"{value:.{digits}f}"
