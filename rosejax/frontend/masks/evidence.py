"""Per-reference motion evidence of frame t (paper Eq. 6 and the rigid-flow extension).

Against each reference (the long-term keyframe I* and the local window): dense DIS flow I_t ->
reference with a forward-backward check, a RANSAC fundamental matrix on the flow, and every
consistent pixel whose Sampson distance is ``>= e_th`` (:func:`sampson_evidence`). The Sampson
distance is blind to motion ALONG epipolar lines (a person walking parallel to a sideways-moving
camera looks like the static floor), so with a map depth (``masks.rigid``) the flow is also compared
with the rigid flow of the static map's depth at the tracked pose (:func:`rigid_residual`), kept
only where the colour disagrees with the rigid warp too (:func:`rigid_photometric_residual`: DIS
smears a mover's motion onto its static neighbours, whose colour still agrees). The references'
votes on textured pixels then make the frame's evidence (:func:`frame_evidence`).

Pure JAX (jitted) kernels with slow ``*_reference`` twins beside them (compared in
tests/frontend/test_masks.py); the host parts (OpenCV flow, RANSAC) are :func:`reference_evidence`.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from rosejax.errors import InputError
from rosejax.frontend import flow as flowmod
from rosejax.frontend.masks.config import F_METHODS, MaskConfig, MaskGeometry
from rosejax.frontend.masks.maskops import drop_small
from rosejax.geometry import epipolar
from rosejax.geometry.warp import apply3, pixel_grid, transfer_pixels

#: correspondences handed to RANSAC per flow (speed; F has 7 degrees of freedom). Fixed: a cap on
#: the fit's time, beyond which more points do not make F better
F_MAX_POINTS: int = 500
#: a flow correspondence enters the F fit only above this forward-backward confidence. Fixed: a
#: property of the flow's check, not of the scene
F_MIN_CONFIDENCE: float = 0.3
#: a large rigid residual counts only where the flow's forward-backward error is below this
#: fraction of it (a tracked mover has a consistent flow; occlusions and blur do not). Fixed: a
#: ratio of two errors of the same flow, free of the image scale
RIGID_FB_RATIO: float = 0.3
#: texture gate: structure-tensor block size and least eigenvalue (grey in [0, 1]); it keeps most
#: of a textured mover and drops the flat floor and walls. Fixed: where DIS's flow can be trusted
#: is a property of DIS, not of the scene
TEXTURE_BLOCK: int = 5
TEXTURE_MIN_EIG: float = 2e-5
#: box filter (px) of the grey images of the photometric test. Fixed: a smoothing against
#: sub-pixel misalignment; masks.photo_th is the test's setting
PHOTO_BLUR: int = 5


# --- pure JAX kernels and their slow references -------------------------------------------------


@jax.jit
def sampson_evidence(F: Float[Array, "R 3 3"], flows: Float[Array, "R H W 2"], valid: Bool[Array, "R H W"],
                     e_th_px: Float[Array, ""]) -> Bool[Array, "R H W"]:
    """Eq. 6 for R references at once: a pixel of I_t is dynamic against reference r when its
    flow is forward-backward consistent and its Sampson distance to F_r is >= e_th (pixels)."""
    d2 = jax.vmap(epipolar.sampson_map)(F, flows)  # (R, H, W) squared pixels
    return valid & (d2 >= jnp.square(e_th_px))


@jax.jit
def rigid_residual(flow: Float[Array, "H W 2"], depth: Float[Array, "H W"], K: Float[Array, "3 3"],
                   T_rt: Float[Array, "4 4"]) -> Float[Array, "H W"]:
    """Distance (px) between where the flow sends each pixel of I_t and where a STATIC point at
    ``depth`` would land in the reference under the relative pose T_rt (Eq. 5); inf where the
    depth is unknown. Unlike the Sampson distance it also sees motion along epipolar lines
    (a person walking parallel to a sideways-moving camera)."""
    h, w = depth.shape
    uv = pixel_grid(h, w, flow.dtype)
    target, z = transfer_pixels(uv, jnp.where(depth > 0, depth, 1.0), K, K, T_rt)
    # per component (no (H, W, 2) difference array): XLA's CPU code fuses it
    err = jnp.hypot(target[..., 0] - uv[..., 0] - flow[..., 0], target[..., 1] - uv[..., 1] - flow[..., 1])
    return jnp.where((depth > 0) & (z > 0), err, jnp.inf)


def _static_landings(depth: np.ndarray, K: np.ndarray, T_rt: np.ndarray):
    """The slow references' loop: (v, u, p) for each pixel with a depth whose static point lies in
    front of the reference camera, p = K X / X_z its landing spot there (homogeneous, 3)."""
    h, w = depth.shape
    Kinv = np.linalg.inv(K)
    for v in range(h):
        for u in range(w):
            d = depth[v, u]
            if d <= 0:
                continue
            X = T_rt[:3, :3] @ (d * Kinv @ np.array([u, v, 1.0])) + T_rt[:3, 3]
            if X[2] <= 0:
                continue
            yield v, u, K @ (X / X[2])


def rigid_residual_reference(flow: np.ndarray, depth: np.ndarray, K: np.ndarray, T_rt: np.ndarray) -> np.ndarray:
    """Slow reference of :func:`rigid_residual`, pixel by pixel."""
    out = np.full(depth.shape, np.inf)
    for v, u, p in _static_landings(depth, K, T_rt):
        out[v, u] = np.hypot(p[0] - (u + flow[v, u, 0]), p[1] - (v + flow[v, u, 1]))
    return out


@jax.jit
def depth_explained_residual(flow: Float[Array, "H W 2"], depth: Float[Array, "H W"], K: Float[Array, "3 3"],
                             T_rt: Float[Array, "4 4"]) -> tuple[Float[Array, "H W"], Float[Array, "H W"]]:
    """The rigid residual split along the epipolar line -> (along / parallax, across) per pixel.

    A static point's landing spot in the reference moves along the epipolar line as its inverse
    depth ρ changes: p'(ρ) = π(K R K⁻¹ p + ρ K t), with dp'/dρ = J. ``along / parallax`` is the
    flow residual's component along J divided by |J|·ρ, the shift a 100 % change of inverse depth
    causes: the relative inverse-depth error of the map that would explain the flow (a near
    object with a poor monocular depth has a large residual but a small ratio; a mover walking
    along the epipolar lines needs an impossible depth). ``across`` (px) is the rest, which no
    depth explains. inf where the depth is unknown or there is no parallax."""
    h, w = depth.shape
    uv = pixel_grid(h, w, flow.dtype)
    x = jnp.concatenate([uv, jnp.ones_like(uv[..., :1])], -1)
    a = apply3(K @ T_rt[:3, :3] @ jnp.linalg.inv(K), x)  # (H, W, 3): the point at infinity
    b = K @ T_rt[:3, 3]
    rho = 1.0 / jnp.where(depth > 0, depth, 1.0)
    X = a + rho[..., None] * b
    z = X[..., 2]
    zs = jnp.where(jnp.abs(z) > 1e-9, z, 1e-9)
    p = X[..., :2] / zs[..., None]
    J = (b[:2] - p * b[2]) / zs[..., None]
    r = uv + flow - p
    jj = jnp.sum(J * J, -1)
    along = jnp.sum(r * J, -1) / jnp.sqrt(jnp.maximum(jj, 1e-18))
    across = jnp.abs(r[..., 0] * J[..., 1] - r[..., 1] * J[..., 0]) / jnp.sqrt(jnp.maximum(jj, 1e-18))
    parallax = jnp.sqrt(jj) * rho
    ok = (depth > 0) & (z > 0) & (parallax > 1e-6)
    return jnp.where(ok, jnp.abs(along) / jnp.maximum(parallax, 1e-6), jnp.inf), jnp.where(ok, across, jnp.inf)


def depth_explained_residual_reference(flow, depth, K, T_rt, eps: float = 1e-4):
    """Slow reference of :func:`depth_explained_residual`: per pixel, the landing spot at the
    map's inverse depth and at a slightly different one (a numerical derivative along the line)."""
    h, w = depth.shape
    ratio, across = np.full((h, w), np.inf), np.full((h, w), np.inf)
    Kinv = np.linalg.inv(K)
    R, t = T_rt[:3, :3], T_rt[:3, 3]

    def land(u, v, rho):
        X = R @ (Kinv @ np.array([u, v, 1.0])) / rho + t
        return (K @ (X / X[2]))[:2], X[2]

    for v in range(h):
        for u in range(w):
            if depth[v, u] <= 0:
                continue
            rho = 1.0 / depth[v, u]
            p, z = land(u, v, rho)
            if z <= 0:
                continue
            J = (land(u, v, rho * (1 + eps))[0] - land(u, v, rho * (1 - eps))[0]) / (2 * eps * rho)
            n = np.linalg.norm(J)
            if n * rho <= 1e-6:
                continue
            r = np.array([u, v]) + flow[v, u] - p
            ratio[v, u] = abs(r @ J) / n / (n * rho)
            across[v, u] = abs(r[0] * J[1] - r[1] * J[0]) / n
    return ratio, across


@jax.jit
def rigid_target(depth: Float[Array, "H W"], K: Float[Array, "3 3"], T_rt: Float[Array, "4 4"]) -> Float[Array, "H W 2"]:
    """Where each pixel of I_t lands in the reference if it is a static point at ``depth``."""
    h, w = depth.shape
    target, _ = transfer_pixels(pixel_grid(h, w, depth.dtype), jnp.where(depth > 0, depth, 1.0), K, K, T_rt)
    return target


@jax.jit
def rigid_photometric_residual(gray_t: Float[Array, "H W"], gray_r: Float[Array, "H W"], depth: Float[Array, "H W"],
                               K: Float[Array, "3 3"], T_rt: Float[Array, "4 4"]) -> Float[Array, "H W"]:
    """|I_t(p) - I_r(p')| with p' where a STATIC point at ``depth`` lands in the reference (Eq. 5),
    bilinear, on locally smoothed grey images; inf where there is no depth or p' is outside.
    Flow-free: DIS smears a mover's motion onto its static neighbours (their flow residual is
    large), but their colour still agrees with the rigid warp."""
    h, w = depth.shape
    uv = pixel_grid(h, w, gray_t.dtype)
    target, z = transfer_pixels(uv, jnp.where(depth > 0, depth, 1.0), K, K, T_rt)
    sampled = jax.scipy.ndimage.map_coordinates(gray_r, [target[..., 1], target[..., 0]], order=1, mode="nearest")
    inside = ((target[..., 0] >= 0) & (target[..., 0] <= w - 1) & (target[..., 1] >= 0) & (target[..., 1] <= h - 1))
    return jnp.where((depth > 0) & (z > 0) & inside, jnp.abs(gray_t - sampled), jnp.inf)


def rigid_photometric_residual_reference(gray_t, gray_r, depth, K, T_rt) -> np.ndarray:
    """Slow reference of :func:`rigid_photometric_residual`, pixel by pixel."""
    h, w = depth.shape
    out = np.full((h, w), np.inf)
    for v, u, p in _static_landings(depth, K, T_rt):
        x, y = p[:2]
        if not (0 <= x <= w - 1 and 0 <= y <= h - 1):
            continue
        x0, y0 = min(int(np.floor(x)), w - 2), min(int(np.floor(y)), h - 2)
        a, b = x - x0, y - y0
        val = ((1 - a) * (1 - b) * gray_r[y0, x0] + a * (1 - b) * gray_r[y0, x0 + 1]
               + (1 - a) * b * gray_r[y0 + 1, x0] + a * b * gray_r[y0 + 1, x0 + 1])
        out[v, u] = abs(gray_t[v, u] - val)
    return out


@functools.partial(jax.jit, static_argnames="split")
def rigid_tests(flows: Float[Array, "R H W 2"], depth: Float[Array, "H W"], K: Float[Array, "3 3"],
                T_rt: Float[Array, "R 4 4"], gray_t: Float[Array, "H W"], grays_r: Float[Array, "R H W"],
                split: bool = True):
    """The rigid-flow residual, the rigid photometric residual, the rigid landing points of I_t's
    pixels and the residual split along / across the epipolar line
    (:func:`depth_explained_residual`) for R references at once -> ((R, H, W), (R, H, W),
    (R, H, W, 2), (R, H, W), (R, H, W)); the last two are None unless ``split``."""
    res = jax.vmap(rigid_residual, (0, None, None, 0))(flows, depth, K, T_rt)
    photo = jax.vmap(rigid_photometric_residual, (None, 0, None, None, 0))(gray_t, grays_r, depth, K, T_rt)
    tgt = jax.vmap(rigid_target, (None, None, 0))(depth, K, T_rt)
    if not split:
        return res, photo, tgt, None, None
    ratio, across = jax.vmap(depth_explained_residual, (0, None, None, 0))(flows, depth, K, T_rt)
    return res, photo, tgt, ratio, across


# --- host side ---------------------------------------------------------------------------------


def smoothed_gray(rgb: np.ndarray) -> np.ndarray:
    """(H, W) float32 grey in [0, 1], 5x5 box-filtered and normalised to zero mean and unit
    standard deviation over the image (auto-exposure changes the brightness between frames)."""
    g = cv2.blur(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0, (PHOTO_BLUR, PHOTO_BLUR))
    return ((g - g.mean()) / max(float(g.std()), 1e-3)).astype(np.float32)


def map_agrees(rgb: np.ndarray, map_rgb: np.ndarray, seen: np.ndarray, photo_th: float) -> np.ndarray:
    """(H, W) bool: where the static map's render matches the frame, in 5x5-smoothed grey
    normalised to zero mean and unit std over the pixels the map covers (exposure differs)."""
    if seen.sum() < 16:
        return np.zeros(seen.shape, bool)
    def norm(img):
        g = cv2.blur(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0, (PHOTO_BLUR, PHOTO_BLUR))
        return (g - g[seen].mean()) / max(float(g[seen].std()), 1e-3)
    return seen & (np.abs(norm(rgb) - norm(map_rgb)) < photo_th)


def textured(rgb: np.ndarray) -> np.ndarray:
    """(H, W) bool: enough local structure (min eigenvalue of the structure tensor) for the flow
    to be trusted. On flat walls and floors DIS interpolates: its flow is smooth, passes the
    forward-backward check, and is still wrong by a pixel or more."""
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    return cv2.cornerMinEigenVal(gray, TEXTURE_BLOCK, 3) >= TEXTURE_MIN_EIG


def reference_flows(cfg: MaskConfig, dis, rgb: np.ndarray, refs: list[tuple[np.ndarray, np.ndarray]],
                    chain: list[flowmod.FlowResult | None] | None, fits: epipolar.FundamentalMemo | None = None,
                    known: "WindowFlows | None" = None):
    """Flows I_t -> each reference (rgb, w2c) and F per flow -> (flows, Fs, valid): ``valid[r]``,
    the flow's consistent pixels, or none where no F could be fitted (no camera motion or no
    consistent flow: no evidence from it). ``chain[r]`` (masks.flow_chain): the previous frame's
    flow to reference r, which the flow I_t -> I_{t-1} (the reference before r, computed
    directly) is chained with; None: computed directly with the DIS engine ``dis``. ``fits``: a
    memo of the F fits (the mask rounds fit the same flows again), or None. ``known``: the last
    references' (the local window's) flows and fits made ahead (:func:`window_flows`), or None."""
    n_known = 0 if known is None else len(known.flows)
    flows, valid, Fs = [], [], []
    step = None
    for r, (im, _) in enumerate(refs[:len(refs) - n_known]):
        if chain is not None and chain[r] is not None and step is not None:
            fl = flowmod.chain_flows(step, chain[r])
        else:
            fl = flowmod.flow_with_check(rgb, im, preset=cfg.flow_preset, dis=dis)
            if chain is not None and r + 1 < len(chain) and chain[r + 1] is not None:
                step = fl
        try:
            res = epipolar.estimate_fundamental(fl.flow, fl.confidence, min_confidence=F_MIN_CONFIDENCE,
                                                max_points=F_MAX_POINTS, method=F_METHODS[cfg.f_method], memo=fits)
            F, good = res.F, True
        except (InputError, cv2.error):  # no camera motion or no consistent flow: no evidence from it
            F, good = np.eye(3), False
        flows.append(fl)
        Fs.append(F)
        valid.append(fl.valid & good)
    if known is not None:
        flows, Fs, valid = flows + list(known.flows), Fs + list(known.Fs), valid + list(known.valid)
    return flows, Fs, valid


@dataclasses.dataclass(frozen=True)
class WindowFlows:
    """Frame t's flows to its local window and their F fits (:func:`reference_flows` over the
    window alone), made ahead of the masker's call: they read only images and the previous
    frame's flows, so a worker thread can make them while the caller does other work (the map
    render, tracking, the frame before). The long-term keyframe's flow waits for the pose."""

    frame: int
    rgb: np.ndarray  # (H, W, 3) uint8: the image of frame t they were made from
    window: tuple  # the WindowFrames they were made for (oldest first)
    chain: tuple | None  # the previous frame's flows they chained with (local_window's)
    flows: tuple
    Fs: tuple
    valid: tuple

    def made_for(self, t: int, rgb: np.ndarray, window, chain) -> bool:
        """Made from exactly these inputs: the same frame ids and the same image and flow
        objects (a masker call in between replaces its window and flows)."""
        same = lambda a, b: len(a) == len(b) and all(x is y for x, y in zip(a, b))  # noqa: E731
        return (self.frame == t and self.rgb is rgb and [f for f, _, _ in self.window] == [f for f, _, _ in window]
                and same([im for _, im, _ in self.window], [im for _, im, _ in window])
                and (self.chain is None) == (chain is None) and (chain is None or same(self.chain, chain)))


def window_flows(cfg: MaskConfig, dis, t: int, rgb: np.ndarray, window, chain,
                 fits: epipolar.FundamentalMemo | None = None) -> WindowFlows:
    """Frame t's flows to its local ``window`` (oldest first) chained with ``chain``
    (:func:`~rosejax.frontend.masks.references.local_window`), with their F fits: what
    :func:`reference_flows` computes for those references. ``dis``: a DIS engine of this thread."""
    flows, Fs, valid = reference_flows(cfg, dis, rgb, [(im, T) for _, im, T in reversed(window)], chain, fits)
    return WindowFlows(t, rgb, tuple(window), None if chain is None else tuple(chain), tuple(flows), tuple(Fs),
                       tuple(valid))


def rigid_evidence(cfg: MaskConfig, geom: MaskGeometry, rgb: np.ndarray, refs: list[tuple[np.ndarray, np.ndarray]],
                   flows: list[flowmod.FlowResult], ev: np.ndarray, depth: np.ndarray, w2c_t: np.ndarray,
                   ref_masks: list, has_global: bool, agree: np.ndarray | None) -> np.ndarray:
    """``ev`` (R, H, W) or'ed with the rigid-flow + colour test against the map ``depth``, then
    (masks.reveal) the long-term keyframe's reveal veto on the local references; updated in place
    and returned."""
    Kj = jnp.asarray(geom.K, jnp.float32)
    T_rt = np.stack([w2c_r @ np.linalg.inv(w2c_t) for _, w2c_r in refs]).astype(np.float32)
    res, photo, tgt, ratio, across = (None if x is None else np.asarray(x) for x in rigid_tests(
        jnp.asarray(np.stack([f.flow for f in flows])), jnp.asarray(depth, jnp.float32), Kj, jnp.asarray(T_rt),
        jnp.asarray(smoothed_gray(rgb)), jnp.asarray(np.stack([smoothed_gray(im) for im, _ in refs])),
        split=cfg.depth_tolerance > 0))
    seen = np.zeros((geom.h, geom.w), bool)
    differs = (depth > 0) & ~agree if cfg.map_photo and agree is not None else np.zeros((geom.h, geom.w), bool)
    for r, fl in enumerate(flows):
        fin = np.isfinite(res[r]) & fl.valid
        if fin.sum() < 0.05 * fin.size:
            continue
        # the static scene's residual (pose and depth errors) sets the scale
        thr = max(cfg.rigid_px * geom.px, cfg.rigid_factor * float(np.median(res[r][fin])))
        consistent = fl.fb_error < np.maximum(flowmod.FB_THRESHOLD_PX, RIGID_FB_RATIO * res[r])
        moving = np.isfinite(res[r]) & (res[r] >= thr) & consistent & ((photo[r] >= cfg.photo_th) | differs)
        if cfg.depth_tolerance > 0:
            # a flow that a static point at a depth near the map's explains is the map's
            # depth error, not motion (a near object seen with a poor monocular depth)
            moving &= ~((ratio[r] <= cfg.depth_tolerance) & (across[r] < thr))
        ev[r] |= moving
        if r == 0 and has_global:
            # background that a mover hid in the recent frames but the long-term keyframe saw:
            # it agrees in colour with the rigid warp of I*, so it is revealed, not moving
            seen = photo[0] < cfg.photo_th
            if ref_masks[0] is not None:
                seen &= cv2.remap(ref_masks[0].astype(np.uint8), tgt[0][..., 0], tgt[0][..., 1],
                                  cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=1) == 0
    if has_global and cfg.reveal:
        ev[1:] &= ~seen[None]
    return ev


def reference_evidence(cfg: MaskConfig, geom: MaskGeometry, dis, rgb: np.ndarray,
                       refs: list[tuple[np.ndarray, np.ndarray]], depth: np.ndarray | None, w2c_t: np.ndarray,
                       ref_masks: list, has_global: bool, agree: np.ndarray | None = None,
                       chain: list[flowmod.FlowResult | None] | None = None,
                       fits: epipolar.FundamentalMemo | None = None, known: WindowFlows | None = None):
    """Flows I_t -> each reference (rgb, w2c) and per-reference evidence (R, H, W) bool -> (flows,
    evidence): the Sampson test (Eq. 6), or'ed with the rigid-flow + colour test where I_t has a
    map depth (:func:`rigid_evidence`); none where the static map's render matches I_t (``agree``,
    :func:`map_agrees`, or None) with masks.map_veto. ``ref_masks``: the references' masks (or
    None); ``has_global``: refs[0] is I*; ``chain``, ``fits``, ``known``: see :func:`reference_flows`."""
    if not refs:
        return [], np.zeros((0, geom.h, geom.w), bool)
    flows, Fs, valid = reference_flows(cfg, dis, rgb, refs, chain, fits, known)
    ev = np.array(sampson_evidence(jnp.asarray(np.stack(Fs), jnp.float32),
                                     jnp.asarray(np.stack([f.flow for f in flows])), jnp.asarray(np.stack(valid)),
                                     jnp.float32(cfg.e_th_px * geom.px)))
    if cfg.rigid and depth is not None and (depth > 0).any():
        ev = rigid_evidence(cfg, geom, rgb, refs, flows, ev, depth, w2c_t, ref_masks, has_global, agree)
    if cfg.map_veto and agree is not None:
        ev &= ~agree[None]
    return flows, ev


def frame_evidence(cfg: MaskConfig, geom: MaskGeometry, rgb: np.ndarray, ev: np.ndarray,
                   has_global: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The frame's evidence from the per-reference evidence ``ev`` (R, H, W) -> (textured, raw,
    M_global), (H, W) bool each: ``raw``, the textured pixels flagged by min_votes references
    (single flows flag the halo that DIS smears around a mover; flat walls and floors get smooth,
    consistent and wrong flow), and ``M_global``, those flagged by I* (``has_global``); regions
    below min_region dropped from both."""
    blank = np.zeros((geom.h, geom.w), bool)
    tex = textured(rgb)
    if not len(ev):
        return tex, blank, blank
    raw = drop_small((ev.sum(axis=0) >= min(cfg.min_votes, len(ev))) & tex, geom.min_pixels)
    m_global = drop_small(ev[0], geom.min_pixels) if has_global else blank
    return tex, raw, m_global
