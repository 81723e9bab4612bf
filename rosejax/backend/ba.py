"""Bundle adjustment of frame poses (and the focal) on star tracks, point depths eliminated.

Two entry points over :class:`rosejax.backend.tracks.Star` tracks:

* :func:`bundle_adjust_stars`: f and the poses of all frames of the stars, from two-view starts
  (the second half of the focal self-calibration, :mod:`rosejax.init.focal`). Frames shared
  between stars tie them into one trajectory: the multi-view constraints fix f far better than
  the pairs' fundamental matrices.
* :func:`bundle_adjust_poses`: the keyframes of a run, from given poses (f fixed by default).

Both minimise the robust (soft-L1) reprojection error of all tracks. Each point's inverse depth
along its reference ray is solved in closed form for the current poses (variable projection,
:func:`_project_star`), which leaves only 1 + 6 x (frames) unknowns: the per-star normal
equations come from exact forward-mode Jacobians in JAX (float64) and optimistix's
Levenberg-Marquardt solves them (:func:`solve`, one jitted pure function over the arrays of a
:class:`BaProblem`; the robust soft-L1 loss enters as IRLS sqrt weights, the problem reaches the
solver compressed to its normal equations, :func:`_whitened`). Observations far off after a
first solve are trimmed (the closed-form depths are not robust) and the problem is solved again.
Each solve runs to convergence (BA_RTOL / BA_ATOL on Jacobi-scaled parameters), so its answer is
the minimum itself, not the point where a cost-decrease test happened to stop.

Poses are world-to-camera (R, t) with x_cam = R x_world + t in the OpenCV camera frame; pixels
(u, v) with the pixel-centre convention of :mod:`rosejax.geometry.epipolar`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import jax.scipy.linalg
import numpy as np
import scipy.optimize
from jax.custom_derivatives import SymbolicZero

from rosejax.backend.tracks import MIN_POINTS_PER_STAR, STAR_POINTS, Star
from rosejax.errors import InputError
from rosejax.geometry import epipolar
from rosejax.geometry.epipolar import intrinsics, principal_point

#: focal bounds as multiples of the image width: 0.3 W (~117 deg horizontal field of view) to
#: 3 W (~19 deg) covers phone, action and webcam lenses. Fixed: a property of the cameras
#: rosejax serves, not of the scene (also the range of the focal search, rosejax.init.focal)
FOCAL_RANGE_W: tuple[float, float] = (0.3, 3.0)
#: residual scale (px) of the soft-L1 loss of the bundle adjustment and the two-view pose
#: refinement (~ 3-5 x the DIS flow noise: inliers are weighted almost quadratically, outliers
#: linearly). Fixed: a property of DIS's error, not of the scene
REFINE_LOSS_SCALE_PX: float = 1.0
#: bundle-adjustment shapes are padded to multiples of these (stars, points per star). Fixed:
#: compile-cache granularity (each new shape is an XLA compile), no effect on the result
STAR_BUCKET: int = 4
POINT_BUCKET: int = 100
#: observations with a reprojection residual above this (px) are dropped before the final solve.
#: Fixed: ~15 x DIS's flow noise, so only gross flow errors (movers, occlusions) go
BA_OUTLIER_PX: float = 3.0
#: optimistix Levenberg-Marquardt tolerances (relative and absolute, max-norm) on the steps of
#: the scaled parameters (one unit moves the residuals by ~sqrt(1 / BA_LAMBDA0) px) and on the
#: compressed residuals. The IRLS solve converges linearly (~x0.26 per step on the demo, ~x0.6
#: on teddy). At 1e-4 the teddy solution is 2.4e-7 (relative) from the one at 1e-6, far below
#: what float noise moves the minimum itself, in 27 + 16 steps instead of 36 + 24; the old
#: cost-decrease test (1e-6 of the cost) stopped short along the slow directions, at a point
#: that depended on the iteration count. Below 1e-6 hits the float noise floor (~1e-7 units):
#: rejected steps until the step shrinks. Fixed: a convergence criterion, not a tuning
BA_RTOL: float = 1e-4
BA_ATOL: float = 1e-4
#: optimistix steps per solve (accepted and rejected). Fixed: the solves converge in far fewer;
#: a bound on time, not a tuning
BA_MAX_STEPS: int = 100
#: initial Levenberg-Marquardt damping relative to diag(J^T J) (the parameter scaling puts it
#: at optimistix's lambda = 1). Fixed: the trust region adapts it within a few steps
BA_LAMBDA0: float = 1e-3
#: diagonal added to the scaled J^T J (whose diagonal is 1 / BA_LAMBDA0 at the start) before its
#: Cholesky factor: keeps it positive definite in directions no residual constrains. Fixed: a
#: numerical floor, 1e-12 of the diagonal
BA_JITTER: float = 1e-9
#: at most this many stars' normal-equation blocks are formed at once (the others in a loop). Fixed:
#: a bound on the temporaries (~11 MiB a star at 5 views of 400 points), not a tuning
BA_STAR_CHUNK: int = 16
#: Gauss-Newton steps of the closed-form per-point inverse depth. Fixed: the linear start is
#: already close; two steps reach the reprojection optimum well below the flow noise
INV_DEPTH_GN_STEPS: int = 2
#: smallest inverse depth (unit-baseline units): points at most 1e6 baselines away. Fixed: a
#: numerical floor (such points carry no depth information anyway)
RHO_MIN: float = 1e-6


def rodrigues(r, xp=np):
    """(..., 3) rotation vectors -> (..., 3, 3) rotations (numpy or jax.numpy via ``xp``).

    Written in theta^2 with a series below 1e-8 so that it is exact and differentiable at 0,
    where every bundle-adjustment update starts.
    """
    th2 = xp.sum(r * r, axis=-1)[..., None, None]
    small = th2 < 1e-8
    th = xp.sqrt(xp.where(small, 1.0, th2))
    a = xp.where(small, 1.0 - th2 / 6.0, xp.sin(th) / th)
    b = xp.where(small, 0.5 - th2 / 24.0, (1.0 - xp.cos(th)) / xp.where(small, 1.0, th2))
    z = xp.zeros_like(r[..., 0])
    k = xp.stack([xp.stack([z, -r[..., 2], r[..., 1]], -1),
                  xp.stack([r[..., 2], z, -r[..., 0]], -1),
                  xp.stack([-r[..., 1], r[..., 0], z], -1)], -2)
    return xp.eye(3) + a * k + b * (k @ k)


def _project_star(f, pp, pts, obs, mask, R, t, xp=np, gn_steps: int = INV_DEPTH_GN_STEPS):
    """Per-point inverse depth (variable projection) and reprojection residuals of one star.

    pts (N, 2), obs (V, N, 2), mask (V, N), R (V, 3, 3), t (V, 3) -> (rho (N,) inverse depth
    along each reference ray, residuals (V, N, 2) px, 0 off mask). With X = ray / rho the view
    point is proportional to R ray + rho t, so each projection is linear in rho up to the
    division: a linear least-squares start plus a few Gauss-Newton steps gives the
    reprojection-optimal rho in closed form, which removes the N point parameters from the
    outer solver. Works for numpy and jax.numpy (``xp``).
    """
    c = xp.asarray(pp)
    ray = xp.concatenate([(pts - c) / f, xp.ones(pts.shape[:-1] + (1,))], -1)  # (N, 3)
    a = xp.einsum("vij,nj->vni", R, ray)  # (V, N, 3) ray direction in each view
    tt = t[:, None, :]  # (V, 1, 3)
    nrm = (obs - c) / f  # (V, N, 2) normalised observed coordinates
    m = mask[..., None]
    A = nrm * tt[..., 2:3] - tt[..., :2]
    B = a[..., :2] - nrm * a[..., 2:3]
    rho = xp.sum(xp.where(m, A * B, 0.0), (0, 2)) / xp.maximum(
        xp.sum(xp.where(m, A * A, 0.0), (0, 2)), 1e-20)
    rho = xp.maximum(rho, RHO_MIN)

    def residual(rho):
        q = a + rho[None, :, None] * tt  # (V, N, 3)
        z = q[..., 2:3]
        z = xp.where(xp.abs(z) < 1e-9, 1e-9, z)
        return q, z, f * q[..., :2] / z + c - obs

    for _ in range(gn_steps):
        q, z, r = residual(rho)
        J = f * (tt[..., :2] * z - q[..., :2] * tt[..., 2:3]) / z ** 2  # d residual / d rho
        step = xp.sum(xp.where(m, J * r, 0.0), (0, 2)) / xp.maximum(
            xp.sum(xp.where(m, J * J, 0.0), (0, 2)), 1e-20)
        rho = xp.maximum(rho - step, RHO_MIN)
    return rho, xp.where(m, residual(rho)[2], 0.0)


def _init_star(star: Star, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Initial (R (V, 3, 3), t (V, 3), usable views (V,) bool) of a star at intrinsics K.

    Each view's pose comes from its own essential matrix (unit t); the translations of views
    1..V-1 are then scaled to view 0's gauge by the median ratio of their two-view inverse depths
    on shared points.
    """
    V = len(star.views)
    Rs, ts, ok = np.tile(np.eye(3), (V, 1, 1)), np.tile([0.0, 0.0, 1.0], (V, 1)), np.zeros(V, bool)
    for v in range(V):
        mk = star.mask[v]
        if mk.sum() < MIN_POINTS_PER_STAR:
            continue
        try:
            Rs[v], ts[v], _ = epipolar.essential_pose(star.pts[mk], star.obs[v][mk], K)
            ok[v] = True
        except InputError:
            continue
    if not ok[0]:
        return Rs, ts, np.zeros(V, bool)
    pp = (K[0, 2], K[1, 2])
    rhos = [_project_star(K[0, 0], pp, star.pts, star.obs[v:v + 1], star.mask[v:v + 1],
                          Rs[v:v + 1], ts[v:v + 1])[0] for v in range(V)]
    for v in range(1, V):
        both = star.mask[0] & star.mask[v]
        if not ok[v] or both.sum() < MIN_POINTS_PER_STAR:
            ok[v] = False
            continue
        ts[v] *= view_scale(K[0, 0], pp, star.pts[both], star.obs[v][both], Rs[v], ts[v], rhos[0][both],
                            float(np.median(rhos[v][both] / rhos[0][both])))
    return Rs, ts, ok


#: candidate baselines of a view relative to its star's first view (see :func:`view_scale`):
#: 1e-4 (a camera at rest) to 1e3, about 33 % apart. Fixed: a search range, not a tuning
VIEW_SCALE_GRID: np.ndarray = np.geomspace(1e-4, 1e3, 57)


def view_scale(f, pp, pts, obs, R, t, rho0, ratio: float) -> float:
    """The length s of a view's unit two-view translation t in its star's gauge (the first
    view's baseline): the s whose pose (R, s t) reprojects the points at the first view's inverse
    depths rho0 (N,) best (soft-L1), over VIEW_SCALE_GRID and the median depth ratio ``ratio``,
    refined in log s between the best candidate's neighbours.

    The median ratio of the two views' inverse depths alone fails where a view has no parallax
    (a robot at rest): its two-view depths are noise and the ratio can be 70 first-view
    baselines, a start the bundle adjustment does not recover from (M3DGR: 236 px residuals)."""
    c = np.asarray(pp, np.float64)
    ray = np.concatenate([(pts - c) / f, np.ones((len(pts), 1))], 1)  # (N, 3)
    a = ray @ R.T  # (N, 3)
    b = rho0[:, None] * t[None, :]  # (N, 3)

    def cost(s: float) -> float:
        q = a + s * b
        z = np.where(np.abs(q[:, 2:]) < 1e-9, 1e-9, q[:, 2:])
        r2 = np.sum((f * q[:, :2] / z + c - obs) ** 2, 1)
        r2 = np.where(q[:, 2] > 0, r2, 1e12)  # behind the camera
        return float(np.sum(np.sqrt(1.0 + r2 / REFINE_LOSS_SCALE_PX ** 2) - 1.0))

    cands = np.append(VIEW_SCALE_GRID, ratio) if np.isfinite(ratio) and ratio > 0 else VIEW_SCALE_GRID
    costs = np.array([cost(s) for s in cands])
    k = int(np.argmin(costs))
    if k >= len(VIEW_SCALE_GRID):  # the median ratio itself
        return float(cands[k])
    lo, hi = VIEW_SCALE_GRID[max(k - 1, 0)], VIEW_SCALE_GRID[min(k + 1, len(VIEW_SCALE_GRID) - 1)]
    res = scipy.optimize.minimize_scalar(lambda u: cost(math.exp(u)), bounds=(math.log(lo), math.log(hi)),
                                         method="bounded", options={"xatol": 1e-3})
    return float(math.exp(res.x)) if res.fun <= costs[k] else float(cands[k])


def _init_graph(stars: Sequence[Star], inits: Sequence[tuple], link: bool = True):
    """Chain the stars' relative poses inits[k] = (R (V, 3, 3), t (V, 3), ok (V,)) into
    absolute poses of frame nodes.

    Stars are taken in reference-frame order. With ``link``, a star whose reference frame already
    has a pose gets its scale from the views that also have one (median ratio of translation
    lengths) and poses its other views; a star that cannot be linked (or every star, without
    ``link``) starts a new component with its reference frame at the origin and its own scale.
    Nodes are (frame, component) pairs with world-to-camera poses in their component's frame.

    Returns (nodes [(frame, comp)], R0 (K, 3, 3), t0 (K, 3), ref_node (S,), view_nodes
    (S, V) (padding: the ref node), views_ok (S, V) bool, kept star indices).
    """
    node_of: dict = {}
    R0: list = []
    t0: list = []

    def add(frame, comp, R, t):
        node_of[(frame, comp)] = len(R0)
        R0.append(R)
        t0.append(t)

    n_comp = 0
    refs, views, oks, kept = [], [], [], []
    for k in sorted(range(len(stars)), key=lambda k: stars[k].ref):
        star = stars[k]
        Rs, ts, ok = inits[k]
        if not ok[0]:
            continue
        comp, lam = None, None
        # link into the first component that poses the reference and one of the views
        for c in range(n_comp if link else 0):
            if (star.ref, c) not in node_of:
                continue
            Ri, ti = R0[node_of[(star.ref, c)]], t0[node_of[(star.ref, c)]]
            ratios = []
            for v, j in enumerate(star.views):
                if ok[v] and (j, c) in node_of:
                    Rj, tj = R0[node_of[(j, c)]], t0[node_of[(j, c)]]
                    t_ji = tj - Rj @ Ri.T @ ti
                    ratios.append(np.linalg.norm(t_ji) / max(np.linalg.norm(ts[v]), 1e-12))
            if ratios:
                comp, lam = c, float(np.median(ratios))
                break
        if comp is None:
            comp, lam = n_comp, 1.0
            n_comp += 1
            add(star.ref, comp, np.eye(3), np.zeros(3))
        Ri, ti = R0[node_of[(star.ref, comp)]], t0[node_of[(star.ref, comp)]]
        for v, j in enumerate(star.views):
            if ok[v] and (j, comp) not in node_of:
                add(j, comp, Rs[v] @ Ri, Rs[v] @ ti + lam * ts[v])
        refs.append(node_of[(star.ref, comp)])
        views.append([node_of[(j, comp)] if ok[v] else node_of[(star.ref, comp)]
                      for v, j in enumerate(star.views)])
        oks.append(ok)
        kept.append(k)
    if not kept:
        raise InputError("bundle adjustment: no frame pair could be initialised")
    nodes = sorted(node_of, key=node_of.get)
    V = max(len(v) for v in views)
    view_nodes = np.array([v + [r] * (V - len(v)) for v, r in zip(views, refs)])
    views_ok = np.array([np.r_[o, np.zeros(V - len(o), bool)] for o in oks])
    return nodes, np.stack(R0), np.stack(t0), np.array(refs), view_nodes, views_ok, kept


class _Problem(NamedTuple):
    """A bundle-adjustment problem: S stars padded to V views and N points, K frame nodes."""

    pts: np.ndarray  # (S, N, 2) reference pixels
    obs: np.ndarray  # (S, V, N, 2) observations
    mask: np.ndarray  # (S, V, N) bool
    ref_node: np.ndarray  # (S,) int
    view_nodes: np.ndarray  # (S, V) int (padding: the ref node, masked out)
    R0: np.ndarray  # (K, 3, 3) initial world-to-camera rotations of the nodes
    t0: np.ndarray  # (K, 3)
    free: np.ndarray  # (1 + 6 K,) bool: [log f, per node (rotation 3, translation 3)]


def _make_problem(stars: Sequence[Star], inits: Sequence[tuple], fix_focal: bool, link: bool):
    """Chain (see _init_graph) and pad stars; fix each component's gauge (root pose and one
    scale coordinate). Returns (problem, nodes, kept star indices)."""
    nodes, R0, t0, refs, view_nodes, views_ok, kept = _init_graph(stars, inits, link)
    # pad to bucketed shapes: each new (S, V, N) costs a ~10 s XLA compile of the Jacobian, so
    # problems of similar size (and both stages of one solve) share one; padded stars observe
    # nothing and touch node 0 only
    V = view_nodes.shape[1]
    S = -(-len(kept) // STAR_BUCKET) * STAR_BUCKET
    N = max(max(len(stars[k].pts) for k in kept), STAR_POINTS)
    N = -(-N // POINT_BUCKET) * POINT_BUCKET
    refs = np.r_[refs, np.zeros(S - len(kept), int)]
    view_nodes = np.concatenate([view_nodes, np.zeros((S - len(kept), V), int)])
    pts, obs, mask = np.zeros((S, N, 2)), np.zeros((S, V, N, 2)), np.zeros((S, V, N), bool)
    for s, k in enumerate(kept):
        v_n, n_n = stars[k].obs.shape[:2]
        pts[s, :n_n], obs[s, :v_n, :n_n] = stars[k].pts, stars[k].obs
        mask[s, :v_n, :n_n] = stars[k].mask & views_ok[s, :v_n, None]
    free = np.ones(1 + 6 * len(nodes), bool)
    free[0] = not fix_focal
    comps = np.array([c for _, c in nodes])
    for c in np.unique(comps):
        members = np.flatnonzero(comps == c)
        root = members[0]
        free[1 + 6 * root: 7 + 6 * root] = False  # the component's frame
        far = members[np.argmax(np.linalg.norm(t0[members], axis=1))]
        if np.linalg.norm(t0[far]) > 0:  # the component's scale: its largest translation entry
            free[4 + 6 * far + int(np.argmax(np.abs(t0[far])))] = False
    return _Problem(pts, obs, mask, refs, view_nodes, R0, t0, free), nodes, kept


def _node_pose(q, R0, t0, xp=np):
    """Node pose parameters q (..., 6) -> (R (..., 3, 3), t (..., 3)): left rotation update and
    additive translation update of (R0, t0)."""
    return rodrigues(q[..., :3], xp) @ R0, t0 + q[..., 3:]


def _star_residuals_jax(log_f, q_ref, q_views, R0_ref, t0_ref, R0_views, t0_views, pts, obs,
                        mask, pp):
    """One star's residuals (V, N, 2) from log f and the pose parameters of its ref (6) and
    view (V, 6) nodes: relative poses T_ji = T_j T_i^-1, closed-form depths, reprojection."""
    R_i, t_i = _node_pose(q_ref, R0_ref, t0_ref, jnp)
    R_j, t_j = _node_pose(q_views, R0_views, t0_views, jnp)
    R_ji = R_j @ R_i.T
    t_ji = t_j - jnp.einsum("vij,j->vi", R_ji, t_i)
    return _project_star(jnp.exp(log_f), pp, pts, obs, mask, R_ji, t_ji, jnp)[1]


def robust_residuals(r, c):
    """Soft-L1 as least squares: residual 2-vectors r (..., 2) px -> r sqrt(w) with the sqrt
    weight w = rho(|r|^2) / |r|^2 = 2 / (1 + sqrt(1 + |r|^2 / c^2)), so that the squared norm of
    each is exactly scipy's soft-L1 loss rho(s) = 2 c^2 (sqrt(1 + s / c^2) - 1) of s = |r|^2.
    Smooth everywhere (w(0) = 1, inliers are weighted quadratically, outliers linearly), and
    differentiated exactly: the least-squares gradient is the robust cost's."""
    s = jnp.sum(r * r, axis=-1, keepdims=True)
    return r * jnp.sqrt(2.0 / (1.0 + jnp.sqrt(1.0 + s / (c * c))))


def _soft_l1(r2, c):
    """scipy's soft-L1 loss of squared residuals r2 at scale c: 2 c^2 (sqrt(1 + r2 / c^2) - 1)."""
    return 2.0 * c * c * (jnp.sqrt(1.0 + r2 / (c * c)) - 1.0)


def _star_blocks(log_f, q_ref, q_views, *consts_and_c):
    """IRLS Gauss-Newton blocks of one star over its parameters [log f, q_ref (6), q_views
    (6 V)]: (soft-L1 cost, H (7+6V, 7+6V), g (7+6V,)). Soft-L1 as reweighted least squares:
    each observation (2 residuals) gets the sqrt weight of w = rho'(|r|^2) = 1 / sqrt(1 +
    |r|^2 / c^2), so g = J^T W r is the exact gradient of half the robust cost and H = J^T W J
    its Gauss-Newton Hessian (exact forward-mode Jacobian, float64)."""
    *consts, c = consts_and_c
    r = _star_residuals_jax(log_f, q_ref, q_views, *consts)  # (V, N, 2)
    d = jax.jacfwd(_star_residuals_jax, argnums=(0, 1, 2))(log_f, q_ref, q_views, *consts)
    J = jnp.concatenate([d[0].reshape(-1, 1), d[1].reshape(r.size, -1),
                         d[2].reshape(r.size, -1)], axis=1)  # (V N 2, 7 + 6 V)
    r2 = jnp.sum(r * r, -1)
    w = jnp.repeat((1.0 / jnp.sqrt(1.0 + r2 / (c * c))).reshape(-1), 2)  # (V N 2,)
    Jw = J * w[:, None]
    return jnp.sum(_soft_l1(r2, c)), J.T @ Jw, Jw.T @ r.reshape(-1)


_AXES = (None, 0, 0, 0, 0, 0, 0, 0, 0, 0, None, None)


class BaProblem(NamedTuple):
    """The padded problem as a pytree of arrays (what :func:`solve` takes): S stars of V views
    and N points over K pose nodes, P = 1 + 6 K parameters x = [log f, per node (rotation 3,
    translation 3)] as increments on (R0, t0)."""

    pts: jax.Array  # (S, N, 2) reference pixels
    obs: jax.Array  # (S, V, N, 2) observations
    mask: jax.Array  # (S, V, N) bool
    ref_node: jax.Array  # (S,) int
    view_nodes: jax.Array  # (S, V) int (padding: the ref node, masked out)
    R0: jax.Array  # (K, 3, 3) initial world-to-camera rotations of the nodes
    t0: jax.Array  # (K, 3)
    free: jax.Array  # (P,) bool
    pp: jax.Array  # (2,) principal point


def _star_args(x, prob: BaProblem, mask):
    q = x[1:].reshape(-1, 6)
    return (x[0], q[prob.ref_node], q[prob.view_nodes], prob.R0[prob.ref_node], prob.t0[prob.ref_node],
            prob.R0[prob.view_nodes], prob.t0[prob.view_nodes], prob.pts, prob.obs, mask, prob.pp)


def residuals(x, prob: BaProblem, mask=None):
    """Reprojection residuals (S, V, N, 2) px (0 off the mask) at parameters x (P,)."""
    mask = prob.mask if mask is None else mask
    return jax.vmap(_star_residuals_jax, in_axes=_AXES[:-1])(*_star_args(x, prob, mask))


def _normal_equations(x, prob: BaProblem, mask, c):
    """(soft-L1 cost, H = J^T W J (P, P), g = J^T W r (P,)) over all parameters.

    The stars' blocks are made in chunks of at most BA_STAR_CHUNK stars: the forward-mode Jacobian
    carries 7 + 6 V tangents through every (V, N, 3) intermediate, about 11 MiB a star at V = 5,
    N = 400, so all stars at once took 2.0 GB of temporaries at 184 keyframes (now 93 MiB)."""
    log_f, *per_star, pp = _star_args(x, prob, mask)  # log f and pp shared, the rest per star
    S, V = prob.view_nodes.shape
    # the largest chunk up to BA_STAR_CHUNK that divides S (a multiple of STAR_BUCKET): no
    # remainder, whose second copy of the loop body doubled the compile time
    chunk = max(d for d in range(1, min(BA_STAR_CHUNK, S) + 1) if S % d == 0)
    cost, Hs, gs = jax.lax.map(lambda star: _star_blocks(log_f, *star, pp, c), tuple(per_star), batch_size=chunk)
    node_cols = lambda n: 1 + 6 * n[..., None] + jnp.arange(6)  # noqa: E731
    cols = jnp.concatenate([jnp.zeros((S, 1), prob.ref_node.dtype), node_cols(prob.ref_node),
                            node_cols(prob.view_nodes).reshape(S, 6 * V)], axis=1)  # (S, 7 + 6 V)
    P = x.shape[0]
    H = jnp.zeros((P, P), x.dtype).at[cols[:, :, None], cols[:, None, :]].add(Hs)
    g = jnp.zeros(P, x.dtype).at[cols].add(gs)
    return jnp.sum(cost), H, g


class _Scaled(NamedTuple):
    """The solve's fixed context: x = base + scale * y (scale 0 on held parameters)."""

    prob: BaProblem
    mask: jax.Array
    base: jax.Array  # (P,)
    scale: jax.Array  # (P,)
    c: jax.Array  # () soft-L1 scale, px


def _whitened_parts(y, sc: _Scaled):
    x = sc.base + sc.scale * y
    cost, H, g = _normal_equations(x, sc.prob, sc.mask, sc.c)
    held = sc.scale == 0
    Hy = sc.scale[:, None] * H * sc.scale[None, :] + jnp.diag(jnp.where(held, 1.0, BA_JITTER))
    L = jnp.linalg.cholesky(Hy)
    z = jax.scipy.linalg.solve_triangular(L, sc.scale * g, lower=True)
    # |z|^2 = g^T H^-1 g <= sum w |r|^2 <= the soft-L1 cost (rho concave, rho(0) = 0)
    rest = jnp.sqrt(jnp.maximum(cost - jnp.sum(z * z), 0.0))
    return jnp.concatenate([z, rest[None]]), L


@jax.custom_jvp
def _whitened(y, sc: _Scaled):
    """The robust least-squares problem compressed to P + 1 residuals with the same geometry:
    [L^-1 g, sqrt(cost - |L^-1 g|^2)] with L L^T = H = J^T W J and g = J^T W r in the scaled
    parameters y (IRLS sqrt weights W, see :func:`_star_blocks`). Its squared norm is the
    soft-L1 cost, and its Jacobian (custom JVP) is [L^T; 0], so J~^T J~ = H and J~^T r~ = g:
    every Levenberg-Marquardt step, predicted reduction and accepted cost of optimistix is that
    of the reweighted full residual vector (S V N 2 entries), while its dense linear algebra is
    (P + 1) x P. The per-star Jacobians are exact (forward mode) and assembled block-sparse."""
    return _whitened_parts(y, sc)[0]


def _whitened_jvp(primals, tangents):
    y, sc = primals
    dy, dsc = tangents
    out, L = _whitened_parts(y, sc)
    t = jnp.zeros_like(out) if isinstance(dy, SymbolicZero) else jnp.concatenate([L.T @ dy, jnp.zeros(1, out.dtype)])
    # data tangents (a caller differentiating through the solve, optimistix's implicit adjoint):
    # the exact derivative of the compressed vector at fixed y; skipped when zero (the solve)
    leaves, treedef = jax.tree_util.tree_flatten(sc)
    dleaves = treedef.flatten_up_to(dsc)
    idx = [i for i, d in enumerate(dleaves) if not isinstance(d, SymbolicZero)
           and jnp.issubdtype(jnp.result_type(leaves[i]), jnp.inexact)]
    if not idx:
        return out, t

    def of_data(*vals):
        ls = list(leaves)
        for i, v in zip(idx, vals):
            ls[i] = v
        return _whitened_parts(y, jax.tree_util.tree_unflatten(treedef, ls))[0]

    _, t_data = jax.jvp(of_data, tuple(leaves[i] for i in idx), tuple(dleaves[i] for i in idx))
    return out, t + t_data


_whitened.defjvp(_whitened_jvp, symbolic_zeros=True)


class SolveResult(NamedTuple):
    """Result of :func:`solve`."""

    x: jax.Array  # (P,) parameters
    mask: jax.Array  # (S, V, N) observations used (after the outlier trim)
    residuals: jax.Array  # (S, V, N, 2) px, 0 off mask
    sigma_first: jax.Array  # () formal standard error of x[0] (NaN if held)
    steps: jax.Array  # (2,) optimistix steps of the two solves
    converged: jax.Array  # (2,) bool: each solve met its tolerance within max_steps


def _jacobi_scale(H, free):
    """Parameter scaling of one solve from J^T W J at its start: 1 / sqrt(BA_LAMBDA0 diag) on
    the free parameters, 0 on held ones (and on parameters no residual depends on). Rotations
    (rad), translations (scene units) and log f become commensurate (conditioning), and
    optimistix's damping lambda I (lambda = 1 at the start) is Marquardt's BA_LAMBDA0 diag."""
    d = jnp.diag(H)
    ok = free & (d > 1e-12 * jnp.max(d))
    return jnp.where(ok, 1.0 / jnp.sqrt(BA_LAMBDA0 * jnp.where(ok, d, 1.0)), 0.0)


def _robust_solve(x0, scale, prob: BaProblem, mask, c, max_steps: int):
    """One optimistix Levenberg-Marquardt solve of the robust cost from x0 -> (x, steps, ok)."""
    import optimistix as optx

    sc = _Scaled(prob, mask, x0, scale, c)
    solver = optx.LevenbergMarquardt(rtol=BA_RTOL, atol=BA_ATOL)
    sol = optx.least_squares(lambda y, s: _whitened(y, s), solver, jnp.zeros_like(x0), sc,
                             max_steps=max_steps, throw=False)
    return x0 + scale * sol.value, sol.stats["num_steps"], sol.result == optx.RESULTS.successful


def solve(x0, prob: BaProblem, loss_scale=REFINE_LOSS_SCALE_PX, outlier_px=BA_OUTLIER_PX,
          bounds=(-np.inf, np.inf), *, max_steps: int = BA_MAX_STEPS, sigma: bool = True) -> SolveResult:
    """The bundle adjustment as one pure function over arrays (jit-compatible; float64 under
    ``jax.enable_x64``): robust (soft-L1) Levenberg-Marquardt of optimistix from x0, then the
    observations with a reprojection residual above outlier_px are dropped (the closed-form
    depths are not robust) and it is solved again from there. x[0] (log f) is clipped into
    ``bounds`` at the end; ``sigma``: also its formal standard error (NaN without). Can be
    differentiated through (optimistix's implicit adjoint) w.r.t. the problem's float arrays,
    the trim held."""
    c = jnp.asarray(loss_scale, x0.dtype)
    x, n1, ok1 = _solve_jit(x0, _jacobi_scale(_ne_jit(x0, prob, prob.mask, c)[1], prob.free), prob, prob.mask, c,
                            max_steps)
    mask = prob.mask & (jnp.linalg.norm(_residuals_jit(x, prob, prob.mask), axis=-1) < outlier_px)
    x, n2, ok2 = _solve_jit(x, _jacobi_scale(_ne_jit(x, prob, mask, c)[1], prob.free), prob, mask, c, max_steps)
    x = x.at[0].set(jnp.clip(x[0], bounds[0], bounds[1]))
    r = _residuals_jit(x, prob, mask)
    s = _first_sigma(x, prob, mask, c) if sigma else jnp.asarray(jnp.nan, x.dtype)
    return SolveResult(x, mask, r, s, jnp.stack([n1, n2]), jnp.stack([ok1, ok2]))


def _first_sigma(x, prob: BaProblem, mask, c):
    """Formal standard error of x[0] (NaN if held): Gauss-Newton (IRLS) covariance on the free
    parameters scaled by the residual variance. A lower bound in practice (correlated flow
    errors, rolling shutter make the real scatter larger): compare setups with it."""
    cost, H, _ = _ne_jit(x, prob, mask, c)
    n_free = jnp.sum(prob.free)
    Hf = jnp.where(prob.free[:, None] & prob.free[None, :], H, jnp.eye(H.shape[0]))
    var = 2.0 * cost / jnp.maximum(2 * jnp.sum(mask) - n_free, 1)
    e0 = jnp.zeros(H.shape[0], H.dtype).at[0].set(1.0)
    return jnp.where(prob.free[0], jnp.sqrt(var * jnp.linalg.solve(Hf, e0)[0]), jnp.nan)


_solve_jit = jax.jit(_robust_solve, static_argnums=5)
_ne_jit = jax.jit(_normal_equations)
_residuals_jit = jax.jit(residuals)


def _run(prob_np, pp, x0: np.ndarray, bounds, loss_scale: float, outlier_px: float, max_steps: int):
    """solve() on a numpy problem (float64) -> (x, mask, sigma, residuals) as numpy arrays."""
    with jax.enable_x64(True):  # float64: residual precision far below the 0.2 px flow noise
        f64 = lambda a: jnp.asarray(a, jnp.float64)  # noqa: E731
        prob = BaProblem(f64(prob_np.pts), f64(prob_np.obs), jnp.asarray(prob_np.mask),
                         jnp.asarray(prob_np.ref_node, jnp.int32), jnp.asarray(prob_np.view_nodes, jnp.int32),
                         f64(prob_np.R0), f64(prob_np.t0), jnp.asarray(prob_np.free), f64(pp))
        res = solve(f64(x0), prob, loss_scale, outlier_px, bounds, max_steps=max_steps,
                    sigma=bool(prob_np.free[0]))
        return (np.asarray(res.x), np.asarray(res.mask), float(res.sigma_first), np.asarray(res.residuals))


@dataclass(frozen=True)
class BundleResult:
    """Result of :func:`bundle_adjust_stars`."""

    focal: float
    nodes: tuple[tuple[int, int], ...]  # (frame, component) of each pose node
    rotations: np.ndarray  # (K, 3, 3) world-to-camera rotation of each node (its component's frame)
    translations: np.ndarray  # (K, 3); each component's scale is its own (gauge)
    star_index: tuple[int, ...]  # input stars that were adjusted
    inv_depth: list  # per adjusted star (N,) inverse depth of each point along its reference ray
    rms_px: float  # RMS reprojection residual (px per coordinate) over the used observations
    n_obs: int  # observations used after outlier trimming
    sigma_rel: float = float("nan")  # formal standard error of f relative to f (NaN if fixed)

    @property
    def n_components(self) -> int:
        return len({c for _, c in self.nodes})

    def relative_pose(self, i: int, j: int) -> np.ndarray | None:
        """(4, 4) T_ji (camera i -> camera j) when frames i and j share a component."""
        where = {n: k for k, n in enumerate(self.nodes)}
        for (frame, comp), k in where.items():
            if frame == i and (j, comp) in where:
                l = where[(j, comp)]
                R = self.rotations[l] @ self.rotations[k].T
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = R, self.translations[l] - R @ self.translations[k]
                return T
        return None


def _relative_poses(prob: _Problem, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per padded star, each view's pose relative to its reference: (S, V, 3, 3), (S, V, 3)."""
    R, t = _node_pose(x[1:].reshape(-1, 6), prob.R0, prob.t0)
    R_i, t_i = R[prob.ref_node], t[prob.ref_node]  # (S, 3, 3), (S, 3)
    R_ji = R[prob.view_nodes] @ np.swapaxes(R_i, -1, -2)[:, None]
    return R_ji, t[prob.view_nodes] - np.einsum("svij,sj->svi", R_ji, t_i)


def bundle_adjust_stars(stars: Sequence[Star], focal0: float, width: int, height: int, *,
                        fix_focal: bool = False, loss_scale: float = REFINE_LOSS_SCALE_PX,
                        outlier_px: float = BA_OUTLIER_PX, max_steps: int = BA_MAX_STEPS,
                        focal_range_w: tuple[float, float] = FOCAL_RANGE_W) -> BundleResult:
    """Bundle adjustment of f (unless fixed) and the absolute poses of all frames of the stars.

    Frames shared by several stars (a star's views are other stars' references or views) have one
    pose, so the stars' scales and poses must agree: multi-view constraints well beyond those of
    independent pairs. Point depths are eliminated in closed form (variable projection,
    :func:`_project_star`), leaving 1 + 6 x (frames) unknowns. Robust soft-L1 loss (scale
    loss_scale px); in each solve, observations with a residual above outlier_px after a first
    pass are dropped (the closed-form depths are not robust) and the problem is solved again.

    Two stages: every star is first adjusted on its own (f fixed at focal0, all stars batched in
    one block-diagonal problem) so that its views' poses and scale ratios agree with all of its
    tracks; only then are the stars chained into one trajectory and f is freed (chained raw
    two-view poses start the joint solve in focal0-dependent local minima).
    """
    pp = principal_point(width, height)
    K0 = intrinsics(focal0, width, height)
    bounds = (math.log(focal_range_w[0] * width), math.log(focal_range_w[1] * width))
    log_f0 = float(np.clip(math.log(focal0), *bounds))
    inits = [_init_star(star, K0) for star in stars]
    if len(stars) > 1:
        prob, _, kept = _make_problem(stars, inits, fix_focal=True, link=False)
        x = np.zeros(prob.free.size)
        x[0] = log_f0
        x, _, _, _ = _run(prob, pp, x, bounds, loss_scale, outlier_px, max_steps)
        R_ji, t_ji = _relative_poses(prob, x)
        for s, k in enumerate(kept):
            v_n = len(stars[k].views)
            inits[k] = (R_ji[s, :v_n], t_ji[s, :v_n], inits[k][2])
    prob, nodes, kept = _make_problem(stars, inits, fix_focal, link=True)
    x = np.zeros(prob.free.size)
    x[0] = log_f0
    x, mask, sigma, r = _run(prob, pp, x, bounds, loss_scale, outlier_px, max_steps)
    f = focal0 if fix_focal else math.exp(x[0])
    R, t = _node_pose(x[1:].reshape(-1, 6), prob.R0, prob.t0)
    R_ji, t_ji = _relative_poses(prob, x)
    rhos = [_project_star(f, pp, prob.pts[s], prob.obs[s], mask[s], R_ji[s], t_ji[s])[0]
            [:len(stars[k].pts)] for s, k in enumerate(kept)]
    n_obs = int(mask.sum())
    rms = math.sqrt(float((r ** 2).sum()) / max(n_obs, 1) / 2)
    return BundleResult(f, tuple(nodes), R, t, tuple(kept), rhos, rms, n_obs, sigma)


def bundle_adjust_poses(stars: Sequence[Star], frame_ids: Sequence[int], w2c0: np.ndarray,
                        K: np.ndarray, *, fix_focal: bool = True, fixed_frames: Sequence[int] = (),
                        return_structure: bool = False,
                        loss_scale: float = REFINE_LOSS_SCALE_PX,
                        outlier_px: float = BA_OUTLIER_PX, max_steps: int = BA_MAX_STEPS,
                        focal_range_w: tuple[float, float] = FOCAL_RANGE_W):
    """Bundle adjustment of the world-to-camera poses w2c0 (F, 4, 4) of frames ``frame_ids``
    (and of f unless fixed) from stars over those frames, starting from the given poses.

    The gauge is the first frame's pose and the largest translation coordinate of the frame
    furthest from it (so the scale stays that of w2c0). K may have fx != fy and any principal
    point: pixel rows are rescaled by fx / fy so that one focal describes both axes.
    fixed_frames: frames whose poses are held (e.g. keyframes adjusted before, when the other
    frames are added: each then gets a motion-only solve against them).
    Returns (w2c (F, 4, 4), K (3, 3), rms px, observations used), plus with return_structure a
    list of (reference frame, pts (N, 2), depth (N,) in the reference camera, usable (N,)) per star.
    """
    w2c0 = np.asarray(w2c0, np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    node = {int(f): k for k, f in enumerate(frame_ids)}
    kept = [s for s in stars if s.ref in node and all(v in node for v in s.views)]
    if not kept:
        raise InputError("bundle adjustment: no star over the given frames")
    V = max(len(s.views) for s in kept)
    S = -(-len(kept) // STAR_BUCKET) * STAR_BUCKET
    N = -(-max(max(len(s.pts) for s in kept), STAR_POINTS) // POINT_BUCKET) * POINT_BUCKET
    pts, obs, mask = np.zeros((S, N, 2)), np.zeros((S, V, N, 2)), np.zeros((S, V, N), bool)
    refs, view_nodes = np.zeros(S, int), np.zeros((S, V), int)
    ry = fx / fy
    for s, star in enumerate(kept):
        n_pts, n_v = len(star.pts), len(star.views)
        p = star.pts.copy()
        p[:, 1] = cy + (p[:, 1] - cy) * ry
        o = star.obs.copy()
        o[..., 1] = cy + (o[..., 1] - cy) * ry
        pts[s, :n_pts], obs[s, :n_v, :n_pts], mask[s, :n_v, :n_pts] = p, o, star.mask
        refs[s] = node[star.ref]
        view_nodes[s] = [node[v] for v in star.views] + [node[star.ref]] * (V - n_v)
    R0, t0 = w2c0[:, :3, :3], w2c0[:, :3, 3]
    free = np.ones(1 + 6 * len(frame_ids), bool)
    free[0] = not fix_focal
    free[1:7] = False
    rel = t0 - np.einsum("kij,j->ki", R0 @ R0[0].T, t0[0])  # translation relative to frame 0
    far = int(np.argmax(np.linalg.norm(rel, axis=1)))
    for f in fixed_frames:
        if int(f) in node:
            free[1 + 6 * node[int(f)]: 7 + 6 * node[int(f)]] = False
    if far != 0 and not fixed_frames:
        free[4 + 6 * far + int(np.argmax(np.abs(t0[far])))] = False
    prob = _Problem(pts, obs, mask, refs, view_nodes, R0, t0, free)
    width = 2 * cx + 1
    bounds = (math.log(focal_range_w[0] * width), math.log(focal_range_w[1] * width))
    x = np.zeros(free.size)
    x[0] = math.log(fx)
    x, used, _, r = _run(prob, (cx, cy), x, bounds, loss_scale, outlier_px, max_steps)
    R, t = _node_pose(x[1:].reshape(-1, 6), R0, t0)
    w2c = np.tile(np.eye(4), (len(frame_ids), 1, 1))
    w2c[:, :3, :3], w2c[:, :3, 3] = R, t
    f = math.exp(x[0])
    K_new = np.array([[f, 0, cx], [0, f / ry, cy], [0, 0, 1.0]])
    n_obs = int(used.sum())
    rms = math.sqrt(float((r ** 2).sum()) / max(n_obs, 1) / 2)
    if not return_structure:
        return w2c, K_new, rms, n_obs
    # the adjusted structure: each star's points with their depth in the reference camera (the
    # rescaled rows describe the same rays, so z is the physical depth)
    R_ji, t_ji = _relative_poses(prob, x)
    structure = []
    for s_i, star in enumerate(kept):
        n_pts = len(star.pts)
        rho, _ = _project_star(f, (cx, cy), pts[s_i], obs[s_i], used[s_i], R_ji[s_i], t_ji[s_i])
        rho = rho[:n_pts]
        good = used[s_i, :, :n_pts].any(0) & (rho > RHO_MIN)
        structure.append((star.ref, star.pts, np.where(good, 1.0 / np.maximum(rho, RHO_MIN), 0.0), good))
    return w2c, K_new, rms, n_obs, structure
