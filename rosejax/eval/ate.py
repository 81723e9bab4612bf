"""Absolute trajectory error (ATE), with evo 1.38.1's semantics and TUM's evaluate_ate.py mode.

evo mode (default; ``evo_ape tum GT EST -as`` for Sim(3), ``-a`` for SE(3), no flag for none)
----------------------------------------------------------------------------------------------
1. Association (evo.core.sync.associate_trajectories, nearest_time): the trajectory with FEWER
   poses is searched (on a tie in count: the estimate), each of its poses is matched to the
   nearest timestamp of the other one with ``|dt| <= max_diff`` (default 0.01 s, inclusive), so a
   pose of the longer trajectory may be matched several times. When the longer trajectory's
   timestamps are sorted, the nearest is found by a binary search whose tie-break is evo's: the
   earlier timestamp wins an exact tie; when they are not sorted, a linear search takes the first
   minimum in file order. Stamps outside the longer trajectory's span +- max_diff are skipped.
2. Alignment (evo.core.geometry.umeyama_alignment): the estimate's matched positions x are
   mapped onto GT's y by ``y ~ s R x + t`` (least squares, Umeyama 1991; s = 1 for SE(3)).
   Fewer than two non-zero singular values of the cross-covariance is an error (evo's check).
3. Error: ``e_i = || y_i - (s R x_i + t) ||`` in metres; RMSE = sqrt(mean(e^2)).

TUM mode (``assoc="tum"``, TUM RGB-D benchmark's evaluate_ate.py)
---------------------------------------------------------------
Greedy one-to-one matching: all (GT, EST) pairs with ``|dt| < max_diff`` (STRICT; default
0.02 s) sorted by (|dt|, t_gt, t_est) are taken in order when neither pose is used yet;
duplicate timestamps in a file collapse to the last line (the script reads a dict); at least 3
pairs are required. Alignment and errors as above (the script itself is SE(3)/Horn, which equals
Umeyama without scale).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rosejax.errors import InputError
from rosejax.io.trajectory import Trajectory

#: evo's default --t_max_diff (s)
EVO_MAX_DIFF: float = 0.01
#: evaluate_ate.py's default --max_difference (s)
TUM_MAX_DIFF: float = 0.02
#: evaluate_ate.py asserts more than 2 matches
TUM_MIN_PAIRS: int = 3
ALIGNMENTS: tuple[str, ...] = ("sim3", "se3", "none")
ASSOCIATIONS: tuple[str, ...] = ("evo", "tum")


# --- association -------------------------------------------------------------------------------


def matching_time_indices(stamps_1: np.ndarray, stamps_2: np.ndarray,
                          max_diff: float = EVO_MAX_DIFF) -> tuple[np.ndarray, np.ndarray]:
    """evo's ``matching_time_indices``: for each of the (N,) stamps_1, the nearest of the (M,)
    stamps_2 within max_diff (inclusive). -> (K,) indices into stamps_1, (K,) into stamps_2."""
    s1 = np.asarray(stamps_1, np.float64)
    s2 = np.asarray(stamps_2, np.float64)
    if s1.size == 0 or s2.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    if not np.all(np.diff(s2) >= 0):
        # evo's fallback for unsorted stamps: linear search, first minimum in file order
        i1, i2 = [], []
        for k, t in enumerate(s1):
            d = np.abs(s2 - t)
            j = int(np.argmin(d))
            if d[j] <= max_diff:
                i1.append(k)
                i2.append(j)
        return np.asarray(i1, np.int64), np.asarray(i2, np.int64)
    in_span = ~((s1 < s2[0] - max_diff) | (s1 > s2[-1] + max_diff))
    j = np.minimum(np.searchsorted(s2, s1, side="right"), s2.size - 1)
    diff_ub = s2[j] - s1
    diff_lb = np.where(j > 0, s1 - s2[np.maximum(j - 1, 0)], np.inf)
    take_ub = (diff_ub <= max_diff) & (diff_ub < diff_lb)
    take_lb = ~take_ub & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
    ok = in_span & (take_ub | take_lb)
    best = np.where(take_ub, j, j - 1)
    return np.nonzero(ok)[0].astype(np.int64), best[ok].astype(np.int64)


def associate_evo(t_gt: np.ndarray, t_est: np.ndarray,
                  max_diff: float = EVO_MAX_DIFF) -> tuple[np.ndarray, np.ndarray]:
    """evo's associate_trajectories(GT, EST): search from the trajectory with fewer poses
    (EST on a tie). -> (K,) GT indices, (K,) EST indices, in the searched trajectory's order."""
    est_longer = len(t_est) > len(t_gt)
    if est_longer:
        i_gt, i_est = matching_time_indices(t_gt, t_est, max_diff)
    else:
        i_est, i_gt = matching_time_indices(t_est, t_gt, max_diff)
    return i_gt, i_est


def associate_tum(t_gt: np.ndarray, t_est: np.ndarray,
                  max_diff: float = TUM_MAX_DIFF) -> tuple[np.ndarray, np.ndarray]:
    """evaluate_ate.py's greedy one-to-one association (|dt| < max_diff, strict), over unique
    timestamps (the last line of a duplicated timestamp wins). -> (K,) GT, (K,) EST indices
    sorted by GT timestamp."""
    g_t, g_i = _unique_last(np.asarray(t_gt, np.float64))
    e_t, e_i = _unique_last(np.asarray(t_est, np.float64))
    if g_t.size == 0 or e_t.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    # candidate pairs: for each GT stamp, the EST stamps inside (t - max_diff, t + max_diff)
    # (window padded so that float rounding of t +- max_diff never drops a pair; the exact
    # strict test below decides)
    pad = 2.0 * max_diff + 1e-6
    lo = np.searchsorted(e_t, g_t - pad, side="left")
    hi = np.searchsorted(e_t, g_t + pad, side="right")
    counts = hi - lo
    a = np.repeat(np.arange(g_t.size), counts)
    b = (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
         + np.repeat(lo, counts))
    diff = np.abs(g_t[a] - e_t[b])
    keep = diff < max_diff
    a, b, diff = a[keep], b[keep], diff[keep]
    order = np.lexsort((e_t[b], g_t[a], diff))  # sort by (|dt|, t_gt, t_est) like the script
    used_a = np.zeros(g_t.size, bool)
    used_b = np.zeros(e_t.size, bool)
    pairs = []
    for k in order:
        if not used_a[a[k]] and not used_b[b[k]]:
            used_a[a[k]] = used_b[b[k]] = True
            pairs.append((a[k], b[k]))
    pairs.sort()
    if not pairs:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pa, pb = np.asarray(pairs).T
    return g_i[pa].astype(np.int64), e_i[pb].astype(np.int64)


def _unique_last(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sorted unique timestamps and, for each, the index of its LAST occurrence."""
    rev = t[::-1]
    u, first_in_rev = np.unique(rev, return_index=True)
    return u, (t.size - 1 - first_in_rev)


# --- alignment -------------------------------------------------------------------------------


def umeyama(x: np.ndarray, y: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """evo's umeyama_alignment on (N, 3) points: R (3, 3), t (3,), s minimising
    sum ||y - (s R x + t)||^2 (s = 1 without scale). Raises InputError when degenerate."""
    x = np.asarray(x, np.float64).T  # (3, N) as in evo
    y = np.asarray(y, np.float64).T
    m, n = x.shape
    mean_x, mean_y = x.mean(axis=1), y.mean(axis=1)
    sigma_x = 1.0 / n * (np.linalg.norm(x - mean_x[:, None]) ** 2)
    cov_xy = (y - mean_y[:, None]) @ (x - mean_x[:, None]).T / n  # (3, 3)
    u, d, v = np.linalg.svd(cov_xy)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < m - 1:
        raise InputError(f"alignment is degenerate: the {n} matched positions do not span a "
                         f"plane (expected at least 3 non-collinear positions)")
    s = np.eye(m)
    if np.linalg.det(u) * np.linalg.det(v) < 0.0:
        s[m - 1, m - 1] = -1  # a rotation, not a reflection
    r = u @ s @ v
    c = float(1.0 / sigma_x * np.trace(np.diag(d) @ s)) if with_scale else 1.0
    t = mean_y - c * (r @ mean_x)
    return r, t, c


# --- ATE -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AteResult:
    """ATE of an estimate against GT. errors_m: (K,) per pair; gt_index / est_index: (K,) rows
    of the input trajectories; rotation (3, 3), translation (3,), scale: the alignment
    (est -> GT: p' = scale R p + t); aligned_est: (K, 3) aligned estimated positions."""

    errors_m: np.ndarray
    gt_index: np.ndarray
    est_index: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    scale: float
    aligned_est: np.ndarray
    align: str
    assoc: str
    max_diff: float
    n_gt: int
    n_est: int
    extra: dict = field(default_factory=dict)

    @property
    def n_pairs(self) -> int:
        return int(self.errors_m.size)

    @property
    def rmse_m(self) -> float:
        return float(np.sqrt(np.mean(self.errors_m ** 2)))

    def stats(self) -> dict:
        """evo's statistics (rmse, mean, median, std, min, max, sse) in metres."""
        e = self.errors_m
        return {"rmse_m": self.rmse_m, "mean_m": float(np.mean(e)),
                "median_m": float(np.median(e)), "std_m": float(np.std(e)),
                "min_m": float(np.min(e)), "max_m": float(np.max(e)),
                "sse_m2": float(np.sum(e ** 2))}

    def to_dict(self) -> dict:
        """JSON-ready summary: stats, n_pairs, scale, alignment and settings."""
        return {**self.stats(), "n_pairs": self.n_pairs, "scale": self.scale,
                "align": self.align, "assoc": self.assoc, "max_diff_s": self.max_diff,
                "n_gt": self.n_gt, "n_est": self.n_est,
                "rotation": self.rotation.tolist(), "translation": self.translation.tolist()}


def align_trajectory(gt: Trajectory, est: Trajectory, *, align: str = "sim3",
                     max_diff: float | None = None,
                     assoc: str = "evo") -> tuple[np.ndarray, np.ndarray, float, np.ndarray, np.ndarray]:
    """Associate and align ``est`` onto ``gt``. -> (R (3, 3), t (3,), s, gt_index (K,),
    est_index (K,)). Raises InputError when nothing matches or the alignment is degenerate."""
    if align not in ALIGNMENTS:
        raise InputError(f"align: expected one of {', '.join(ALIGNMENTS)}, got {align!r}")
    if assoc not in ASSOCIATIONS:
        raise InputError(f"assoc: expected one of {', '.join(ASSOCIATIONS)}, got {assoc!r}")
    if max_diff is None:
        max_diff = EVO_MAX_DIFF if assoc == "evo" else TUM_MAX_DIFF
    if not (np.isfinite(max_diff) and max_diff >= 0):
        raise InputError(f"max_diff: expected a non-negative number of seconds, got {max_diff!r}")
    if assoc == "evo":
        gi, ei = associate_evo(gt.timestamps, est.timestamps, max_diff)
        min_pairs = 1
    else:
        gi, ei = associate_tum(gt.timestamps, est.timestamps, max_diff)
        min_pairs = TUM_MIN_PAIRS
    if gi.size < min_pairs:
        rel = "<=" if assoc == "evo" else "<"
        span = (f"GT spans {gt.timestamps.min():.6f}..{gt.timestamps.max():.6f} s, estimate "
                f"{est.timestamps.min():.6f}..{est.timestamps.max():.6f} s")
        raise InputError(f"found {gi.size} timestamp pairs with |dt| {rel} {max_diff:g} s "
                         f"(expected at least {min_pairs}; {span})")
    if align == "none":
        r, t, s = np.eye(3), np.zeros(3), 1.0
    else:
        r, t, s = umeyama(est.positions[ei], gt.positions[gi], with_scale=(align == "sim3"))
    return r, t, s, gi, ei


def compute_ate(gt: Trajectory, est: Trajectory, *, align: str = "sim3",
                max_diff: float | None = None, assoc: str = "evo") -> AteResult:
    """ATE of ``est`` against ``gt`` (see the module docstring). max_diff default: 0.01 s
    (evo) or 0.02 s (tum)."""
    r, t, s, gi, ei = align_trajectory(gt, est, align=align, max_diff=max_diff, assoc=assoc)
    aligned = s * est.positions[ei] @ r.T + t  # (K, 3)
    errors = np.linalg.norm(gt.positions[gi] - aligned, axis=1)
    md = max_diff if max_diff is not None else (EVO_MAX_DIFF if assoc == "evo" else TUM_MAX_DIFF)
    return AteResult(errors_m=errors, gt_index=gi, est_index=ei, rotation=r, translation=t,
                     scale=float(s), aligned_est=aligned, align=align, assoc=assoc,
                     max_diff=float(md), n_gt=len(gt), n_est=len(est))


def apply_sim3(points: np.ndarray, rotation: np.ndarray, translation: np.ndarray,
               scale: float) -> np.ndarray:
    """(N, 3) points -> scale R p + t."""
    return scale * np.asarray(points, np.float64) @ np.asarray(rotation).T + np.asarray(translation)
