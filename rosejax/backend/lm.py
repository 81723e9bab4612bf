"""A hand-written robust Levenberg-Marquardt solver for problems with few unknowns.

The bundle adjustments of :mod:`rosejax.backend.ba` eliminate the point depths in closed form,
leaving only 1 + 6 K unknowns (log f and K frame poses). So the problem assembles its dense
IRLS Gauss-Newton normal equations itself (exact Jacobians from JAX) and this loop only damps,
solves and accepts: no generic sparse least-squares machinery, and the problem's JAX kernels
stay compiled across iterations.

The problem is any object with ``normal_equations(x) -> (H, g, cost)`` over all parameters,
``cost(x) -> float`` (the same robust cost) and ``n_residuals`` (scalar residuals counted);
``x[0]`` is a bounded parameter (the bundle adjustments' log focal), whose standard error is
returned when it is free.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

#: initial Levenberg-Marquardt damping (relative to H's diagonal). Fixed: the solver's own
#: schedule (x4 on rejection, /3 on success) adapts it within a few steps on every problem
LM_LAMBDA0: float = 1e-3
#: largest damping before an iteration gives up: steps are then ~1e-8 of Gauss-Newton's, i.e.
#: the cost cannot drop any more. Fixed: a numerical bound, not a tuning
LM_LAMBDA_MAX: float = 1e8


class NormalEquationsProblem(Protocol):
    """What :func:`levenberg_marquardt` solves (see the module docstring)."""

    n_residuals: int

    def normal_equations(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]: ...

    def cost(self, x: np.ndarray) -> float: ...


def levenberg_marquardt(ev: NormalEquationsProblem, x: np.ndarray, free: np.ndarray, first_bounds,
                        max_iters: int, ftol: float) -> tuple[np.ndarray, float]:
    """Robust LM on the free entries of x; returns (x, standard error of x[0] or NaN).

    x[0] is clipped into ``first_bounds`` after every step. Stops when no damping lowers the
    cost, after ``max_iters`` accepted steps, or when the cost drops by less than ``ftol`` of
    itself or no step entry exceeds ``ftol``. The normal equations are solved by sparse LU.
    """
    idx = np.flatnonzero(free)
    lam = LM_LAMBDA0
    for _ in range(max_iters):
        H, g, cost = ev.normal_equations(x)
        H, g = H[np.ix_(idx, idx)], g[idx]
        diag = np.maximum(np.diag(H), 1e-12)
        improved = False
        while lam < LM_LAMBDA_MAX:
            # sparse LU: H is block diagonal (stage 1) or arrow-shaped around f; a dense
            # factorisation of ~1000 unknowns costs far more on a shared 2-core machine
            dx = scipy.sparse.linalg.spsolve(scipy.sparse.csc_matrix(H + lam * np.diag(diag)), -g)
            if not np.all(np.isfinite(dx)):
                lam *= 4.0
                continue
            x_new = x.copy()
            x_new[idx] += dx
            x_new[0] = np.clip(x_new[0], *first_bounds)
            new = ev.cost(x_new)
            if np.isfinite(new) and new < cost:
                improved = True
                break
            lam *= 4.0
        if not improved:
            break
        x, lam = x_new, max(lam / 3.0, 1e-9)
        if cost - new < ftol * cost or np.max(np.abs(dx)) < ftol:
            break
    sigma = _first_sigma(ev, x, idx) if free[0] else float("nan")
    return x, sigma


def _first_sigma(ev: NormalEquationsProblem, x: np.ndarray, idx: np.ndarray) -> float:
    """Standard error of x[0]: Gauss-Newton covariance (IRLS-weighted) scaled by the residual
    variance, NaN when H is singular.

    A lower bound in practice: correlated flow errors and rolling shutter make the real scatter
    larger, so use it to compare setups, not as an error bar.
    """
    H, _, cost = ev.normal_equations(x)
    var = 2.0 * cost / max(ev.n_residuals - idx.size, 1)
    try:
        return math.sqrt(var * np.linalg.inv(H[np.ix_(idx, idx)])[0, 0])
    except np.linalg.LinAlgError:
        return float("nan")
