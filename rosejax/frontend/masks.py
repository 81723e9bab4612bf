"""Spatial-temporal motion masks (paper Eq. 4-7) and the long-term movable-object case.

For frame t the mask is ``M_t = M_global ∪ M_local ∪ M_seg`` (Eq. 7), plus mover tracks:

* references: the long-term keyframe I* (Eq. 4: the keyframe maximising
  ``λ·O(I_t, I_i) + (1-λ)·ΔT(i, t)``, O the overlap of Eq. 5 warping, ΔT the time gap
  normalised over the candidates; ``long_term`` switches it off, ablation (a)) and the
  ``window`` previous frames (the local window);
* per reference: dense DIS flow I_t -> reference with a forward-backward check, a RANSAC
  fundamental matrix on the flow, and every consistent pixel whose Sampson distance is
  ``>= e_th`` (Eq. 6, :func:`sampson_evidence`). Extension (``rigid``): the Sampson distance is
  blind to motion ALONG epipolar lines — a person walking parallel to a sideways-moving camera,
  measured on teddy_walker_dev: walker Sampson 0.2-1 px, the same as the static floor — so the
  flow is also compared with the rigid flow of the static map's depth at the tracked pose
  (:func:`rigid_residual`), kept only where the colour disagrees with the rigid warp too
  (:func:`rigid_photometric_residual`: DIS smears a mover's motion onto its static neighbours,
  whose colour still agrees);
* evidence: pixels flagged by at least ``min_votes`` references, on texture (flat walls and
  floors get smooth, fb-consistent and wrong flow), minus background that I* saw as static
  (``reveal``: a mover hid it in the recent frames, so it is revealed, not moving), minus
  regions below ``min_region``;
* ``M_seg``, whole objects (``segments``): by default ``'graphcut'``: each mask component
  seeds a GrabCut colour model of the object against its surroundings within ``seg_band_px``,
  and the graph cut decides the object's extent (:func:`object_extent`: fills the patchy
  flow evidence inside a mover and trims the halo that is coloured like the background);
  ``'superpixel'``: SLIC segments in which ``seg_fraction`` of the textured pixels carry
  evidence (:func:`segment_vote`; measured worse than none: superpixels straddle borders);
* mover tracks: the previous mask's strength is carried along the flow t -> t-1 and fades by
  ``track_decay`` per frame without evidence, except where the track has had evidence in
  ``permanent_after`` frames: a confirmed mover stays masked (a chair put down is movable),
  also where a static map's render agrees with it once it has stopped, if the map disagreed
  with it in 5 frames of its evidence and it still looks as it did then (:func:`at_rest`: the
  map absorbed the mover where it came to rest); and with such a track, once it holds most of its
  mover's evidence, the whole object as the graph cut last held it while it moved
  (:func:`object_snapshot`, :func:`snapshot_at_rest`: the pixels that kept evidence are a part).

The long-term case (an object that stood still, then moved): when a mover is confirmed, its
mask component is carried BACK through the stored frame-to-frame flows (:meth:`backfill`), so
the frames before the move mask it too (with ``backfill_extent`` the graph cut's object, carried
back again from the next frames while the cut's object grows fast: at first it may hold only a
part of it); the host then removes the Gaussians that keyframes among them had seeded on it
(:func:`anchored_in_mask`).

Pure JAX (jitted) kernels: :func:`sampson_evidence`, :func:`rigid_tests`,
:func:`long_term_scores`, :func:`segment_vote`, :func:`anchored_in_mask`; slow references
(``*_reference``) beside them are compared in tests/test_masks.py. Host parts (OpenCV flow,
RANSAC, superpixels, connected components): :class:`MotionMasker`.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from rosejax.errors import InputError
from rosejax.geometry import epipolar
from rosejax.frontend import flow as flowmod
from rosejax.geometry.warp import apply3, centre_pixels, overlap_ratio, pixel_grid, transfer_pixels

#: pixel quantities below are for a 320-pixel-wide image and scale with the working width
REFERENCE_WIDTH: int = 320
#: overlap is computed on depth maps subsampled by this factor (it is a ratio: coarse is enough)
OVERLAP_SUBSAMPLE: int = 4
#: correspondences handed to RANSAC per flow (speed; F has 7 degrees of freedom)
F_MAX_POINTS: int = 500
#: robust estimators of F for the masks (masks.f_method; 5 fits per frame). Measured on
#: teddy_walker_dev (bench_masks.py, 100 frames): classic RANSAC 0.5-0.7 ms per fit against
#: USAC_FAST's 2.3-3.1, mean IoU 0.738 vs 0.738 on one map and 0.587 vs 0.553 on another; on the
#: synthetic `moved` preset RANSAC's masks gave a worse ATE (see README)
F_METHODS: dict[str, int] = {"ransac": cv2.FM_RANSAC, "usac_fast": cv2.USAC_FAST, "magsac": cv2.USAC_MAGSAC}
#: a flow correspondence enters the F fit only above this forward-backward confidence
F_MIN_CONFIDENCE: float = 0.3
#: a large rigid residual counts only where the flow's forward-backward error is below this
#: fraction of it (a tracked mover has a consistent flow; occlusions and blur do not)
RIGID_FB_RATIO: float = 0.3
#: texture gate: structure-tensor block size and least eigenvalue (grey in [0, 1]); measured on
#: teddy_walker_dev it keeps ~90 % of the walker's pixels and drops the flat floor and walls
TEXTURE_BLOCK: int = 5
TEXTURE_MIN_EIG: float = 2e-5
#: the backfill stops where the carried pixels stop matching (median CIE Lab distance, OpenCV's
#: 8-bit Lab) the pixels they were carried from
BACKFILL_MAX_LAB_DISTANCE: float = 25.0
#: ... or where the carried region's mean Lab colour drifted this far from the mover's at
#: confirmation
BACKFILL_MAX_MEAN_DRIFT: float = 12.0
#: ... or (masks.backfill_map) where the static map's render agrees with more than this fraction
#: of the carried region: the map holds it, so it is static scene there
BACKFILL_MAX_MAP_AGREEMENT: float = 0.5
#: ... unless the map did not hold the carried region in this many frames before: a region that
#: the map has not held for that long is a mover, and a map that holds it further back absorbed
#: it where it stood still (the long-term case: a chair the online masks missed before its
#: move); a pose error's disagreement is shorter
BACKFILL_MOVER_FRAMES: int = 5
#: masks.backfill_extent: within BACKFILL_REGROW_FRAMES frames of a mover's confirmation its
#: graph-cut object is carried back again once it has grown by more than this factor over what was
#: carried back (or the cut had dropped it), and again within as many frames of that regrowth:
#: the cut holds a part of a just-lifted camouflaged object, or nothing (moved seed 1: nothing at
#: confirmation, 57 % of the chair a frame later, 91 % two frames later; seed 4: 55 / 67 / 74 %
#: of it, with 312 / 248 / 124 false pixels: 1.15 carries back the 74 %, 1.3 did not). Replays of
#: the last round, 1.3 -> 1.15: moved seeds 0 / 1 / 3 / 4 100 / 100 / 100 / 51 -> 100 / 100 / 100 /
#: 87 % of the frames, IoU 0.688 / 0.565 / 0.516 / 0.415 -> 0.688 / 0.612 / 0.516 / 0.459;
#: teddy_walker_dev 0.736 -> 0.736
BACKFILL_REGROW: float = 1.15
#: ... within this many frames of the confirmation (or of the last regrowth)
BACKFILL_REGROW_FRAMES: int = 2
#: a confirmed track pixel that the map has disagreed with in BACKFILL_MOVER_FRAMES frames of
#: evidence stays permanent where the map agrees with it later, while its track component's
#: (REST_BLUR-smoothed) Lab colour stays within this median distance of its colour at its last
#: evidence: a mover come to rest that the map absorbed (the chair put down); a mover that
#: walked on leaves its track on background, which looks different
REST_MAX_LAB_DISTANCE: float = 15.0
#: ... box filter (px) of the Lab images it compares
REST_BLUR: int = 9
#: ... in a track component where at most this fraction has fresh evidence (it stopped)
REST_MAX_FRESH: float = 0.1
#: masks.rest: the graph cut's object is the snapshot of a mover (kept, carried along the flow,
#: while the cut holds less) when it covers at least this fraction of the mover's evidence: a
#: mover that stops loses its evidence, and a camouflaged one the cut's hold on it, so what comes
#: to rest is the object as last seen whole, not the pixels that kept evidence (moved seed 3: 35 %
#: of the chair)
REST_SNAPSHOT_HELD: float = 0.8
#: ... and it comes to rest with a component whose evidence is at rest (at_rest) in this fraction
REST_SNAPSHOT_MIN_REST: float = 0.5
#: a confirmed track stays permanent within this many pixels (at 320 wide) of fb-consistent flow
TRACK_VALID_PX: float = 2.0
#: a new mover region must be this many times min_region to be carried back
BACKFILL_MIN_REGIONS: int = 4
#: box filter (px) of the grey images of the photometric test
PHOTO_BLUR: int = 5
#: superpixels are computed at this fraction of the working size (SLIC is the costliest part)
SEGMENT_SCALE: float = 0.5
#: graph-cut M_seg: a mask component is closed by this many pixels (at 320 wide) before it
#: seeds the foreground colour model (flow evidence on a mover is patchy)
OBJECT_CLOSE_PX: int = 9
#: ... components smaller than this many pixels (at the graph cut's scale) are kept as they are
OBJECT_MIN_PIXELS: int = 64
#: ... a cut that keeps less than this fraction of a closed component means that the colour
#: models cannot tell it from its surroundings: a small component is then dropped (on
#: teddy_walker_dev these are flow false alarms on the teddy: precision 0.70 -> 0.86 with the
#: ideal map), a component of at least OBJECT_KEEP_AREA of the image is kept as it was (a large
#: coherent region of motion evidence is a mover, if one coloured like its surroundings)
OBJECT_MIN_KEPT: float = 0.5
OBJECT_KEEP_AREA: float = 0.02
#: ... and a cut that grows a component beyond this factor of its area is not trusted either (a
#: patch of false evidence on a large static object would take all of it); teddy_walker_dev,
#: pipeline inputs replayed: IoU 0.47 / 0.50 / 0.50 at 2 / 3 / unlimited
OBJECT_MAX_GROWTH: float = 3.0


@dataclasses.dataclass(frozen=True)
class MaskConfig:
    """Settings of the motion mask (the ``masks`` section of the config)."""

    enabled: bool = True
    #: Eq. 6 against the long-term keyframe I* (ablation (a) switches it off)
    long_term: bool = True
    #: frames of the local window (0: no M_local)
    window: int = 4
    #: a pixel carries evidence when this many references (I* and the window) flag it: single
    #: flows flag the halo that DIS smears around a mover
    min_votes: int = 2
    #: Sampson threshold e_th, as a distance in pixels (sqrt of the squared-pixel Sampson)
    e_th_px: float = 1.5
    #: λ of Eq. 4
    overlap_weight: float = 0.5
    #: keyframes that overlap less than this are no long-term candidates (their flow fails)
    min_overlap: float = 0.6
    #: candidates at most this many frames back (DIS fails on very wide baselines)
    max_age: int = 60
    #: M_seg: 'graphcut' (object extent by a colour graph cut seeded by the mask), 'superpixel'
    #: (SLIC segments that carry evidence) or 'none'
    segments: str = "graphcut"
    #: graphcut: the object may extend this far (pixels at 320 wide) beyond its mask component
    seg_band_px: float = 30.0
    #: graphcut: it runs at this fraction of the working size (cost ~ area)
    seg_scale: float = 0.75
    #: graphcut: GrabCut iterations
    seg_iters: int = 1
    #: superpixel: segments, and the fraction of a segment that must carry motion evidence
    n_segments: int = 250
    seg_fraction: float = 0.5
    #: a pixel stays in the mask while its carried track strength is at least this
    track_fraction: float = 0.5
    #: carry the previous mask along the flow (mover tracks) ...
    track: bool = True
    #: ... losing this factor of strength per frame without fresh evidence (0.8: ~3 frames)
    track_decay: float = 0.8
    #: ... except where the track saw fresh evidence in this many frames: a confirmed mover stays
    #: masked while the flow carries it (0: always fade)
    permanent_after: int = 5
    #: also test the rigid-flow residual against the static map's depth (sees motion along
    #: epipolar lines, which the Sampson distance cannot)
    rigid: bool = True
    #: a residual counts above max(rigid_px, rigid_factor x the frame's median residual)
    rigid_px: float = 2.0
    rigid_factor: float = 3.0
    #: ... and only where the frame's colour disagrees with the rigid warp of the reference by
    #: this many standard deviations of the grey image (kills the flow's halo around movers)
    photo_th: float = 0.3
    #: ... or with the static map's render at the frame's pose. The reference frame shows the
    #: mover too: inside a slow mover with coarse texture its colour at the rigid landing spot is
    #: still the mover's, the map's is the background's. For a map that is good where the mover
    #: is not (the offline rounds'); the online map is not (more false alarms, see README)
    map_photo: bool = False
    #: the backfill also stops at frames whose static-map render reproduces the carried region
    #: (a static object flagged after a pose error is not painted onto the frames before it),
    #: unless the map had not held it in BACKFILL_MOVER_FRAMES frames before (a mover, which the
    #: map absorbed where it stood still); like map_photo, for a map that holds the static scene
    #: (the rounds', not the online one)
    backfill_map: bool = False
    #: no evidence, and no track carried, where the static map's render reproduces the frame:
    #: background that a mover has just uncovered (the local references show the mover at its
    #: rigid landing spot, so their colour test fires there) is static when the map holds it.
    #: For a map cleared of the mover (the rounds' after the first: the first one's map still
    #: holds the mover's remnants, and the veto then takes the mover too, see README)
    map_veto: bool = False
    #: the pipeline renders the static map for these tests at this fraction of the working size
    #: (the masker takes the map's depth and colour at any size and resizes them)
    map_scale: float = 0.5
    #: ... but not where a static point whose inverse depth differs from the map's by at most
    #: this fraction explains the flow (0: off)
    depth_tolerance: float = 0.0
    #: drop local evidence on pixels that the long-term keyframe saw as static background
    reveal: bool = True
    #: evidence regions and mask components smaller than this fraction of the image are noise
    min_region: float = 0.002
    #: dilate the final mask by this many pixels (at 320 wide): flow blurs object borders
    dilate_px: int = 1
    #: robust estimator of each reference's fundamental matrix (F_METHODS)
    f_method: str = "usac_fast"
    #: OpenCV DIS preset for the mask flows ('fast' is off by 1.5-2.4 px on a plaid moving 4 px per
    #: frame even one frame back, 'medium' by 0.1-0.2 px; see flow_chain)
    flow_preset: str = "medium"
    #: the local window's flows I_t -> I_{t-k}, k > 1, chained from the flow I_t -> I_{t-1} and
    #: I_{t-1}'s flow to I_{t-k} (:func:`rosejax.frontend.flow.chain_flows`) instead of computed
    #: directly: a direct flow over k frames aliases on periodic texture that moves about a period
    #: in between. Its links' errors are shared by the older references, which min_votes counts as
    #: independent: on the ideal-map walker of tests/test_masks.py, online settings, more false
    #: alarms than direct flows; in the rounds (the map's tests) fewer (see README, Known limits)
    flow_chain: bool = True
    #: propagate new movers backward through earlier frames (the long-term case) ...
    backfill: bool = True
    #: ... at most this many frames
    max_backfill: int = 120
    #: a confirmed mover that stops stays masked where the static map's render agrees with it, if
    #: the map disagreed with it while it moved (:func:`at_rest`: the map absorbed the chair where
    #: it was put down), as the whole object the graph cut last held (:func:`object_snapshot`);
    #: for a map that holds the static scene (the rounds: refine.remask_trust_map)
    rest: bool = False
    #: ... carrying back the new mover's whole object (segments: 'graphcut'), not its evidence
    #: component, and nothing where the graph cut dropped it unless the cut finds it within
    #: BACKFILL_REGROW_FRAMES frames (again while it keeps growing; the rounds: refine.remask_trust_map)
    backfill_extent: bool = False


def validate_mask_config(cfg: MaskConfig) -> None:
    def need(ok, key, what):
        if not ok:
            raise InputError(f"config masks.{key} = {getattr(cfg, key)!r}: expected {what}")
    need(cfg.window >= 0 and cfg.window <= 16, "window", "an integer in 0..16")
    need(np.isfinite(cfg.e_th_px) and cfg.e_th_px > 0, "e_th_px", "a positive distance in pixels")
    need(0.0 <= cfg.overlap_weight <= 1.0, "overlap_weight", "a number in [0, 1]")
    need(0.0 <= cfg.min_overlap <= 1.0, "min_overlap", "a number in [0, 1]")
    need(cfg.max_age >= 1, "max_age", "an integer >= 1")
    need(cfg.segments in ("graphcut", "superpixel", "none"), "segments", "graphcut, superpixel or none")
    need(np.isfinite(cfg.seg_band_px) and 1.0 <= cfg.seg_band_px <= 200.0, "seg_band_px", "pixels in [1, 200]")
    need(np.isfinite(cfg.seg_scale) and 0.1 <= cfg.seg_scale <= 1.0, "seg_scale", "a fraction in [0.1, 1]")
    need(1 <= cfg.seg_iters <= 10, "seg_iters", "an integer in 1..10")
    need(np.isfinite(cfg.map_scale) and 0.1 <= cfg.map_scale <= 1.0, "map_scale", "a fraction in [0.1, 1]")
    need(8 <= cfg.n_segments <= 5000, "n_segments", "an integer in 8..5000")
    need(0.0 < cfg.seg_fraction <= 1.0, "seg_fraction", "a fraction in (0, 1]")
    need(0.0 < cfg.track_fraction <= 1.0, "track_fraction", "a fraction in (0, 1]")
    need(np.isfinite(cfg.depth_tolerance) and 0.0 <= cfg.depth_tolerance <= 10.0, "depth_tolerance",
         "a fraction in [0, 10] (0: off)")
    need(0.0 <= cfg.min_region < 0.5, "min_region", "a fraction of the image in [0, 0.5)")
    need(0 <= cfg.dilate_px <= 32, "dilate_px", "an integer in 0..32")
    need(cfg.flow_preset in flowmod.PRESETS, "flow_preset", ", ".join(flowmod.PRESETS))
    need(cfg.f_method in F_METHODS, "f_method", ", ".join(F_METHODS))
    need(isinstance(cfg.map_photo, bool), "map_photo", "true or false")
    need(isinstance(cfg.backfill_map, bool), "backfill_map", "true or false")
    need(isinstance(cfg.map_veto, bool), "map_veto", "true or false")
    need(isinstance(cfg.flow_chain, bool), "flow_chain", "true or false")


# --- pure JAX kernels --------------------------------------------------------------------------


@jax.jit
def sampson_evidence(F: Float[Array, "R 3 3"], flows: Float[Array, "R H W 2"], valid: Bool[Array, "R H W"],
                     e_th_px: Float[Array, ""]) -> Bool[Array, "R H W"]:
    """Eq. 6 for R references at once: a pixel of I_t is dynamic against reference r when its
    flow is forward-backward consistent and its Sampson distance to F_r is >= e_th (pixels)."""
    d2 = jax.vmap(epipolar.sampson_map)(F, flows)  # (R, H, W) squared pixels
    return valid & (d2 >= jnp.square(e_th_px))


def long_term_scores(overlap: Float[Array, " K"], gap: Float[Array, " K"], candidate: Bool[Array, " K"],
                     lam: float) -> Float[Array, " K"]:
    """Eq. 4: λ·O(I_t, I_i) + (1-λ)·ΔT(i, t), ΔT the time gap normalised by the largest gap of
    the candidates; non-candidates score -inf (argmax picks I*)."""
    g = jnp.where(candidate, gap, 0.0)
    dt = g / jnp.maximum(jnp.max(g), 1e-12)
    return jnp.where(candidate, lam * overlap + (1.0 - lam) * dt, -jnp.inf)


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
    Kinv = np.linalg.inv(K)
    for v in range(h):
        for u in range(w):
            d = depth[v, u]
            if d <= 0:
                continue
            X = T_rt[:3, :3] @ (d * Kinv @ np.array([u, v, 1.0])) + T_rt[:3, 3]
            if X[2] <= 0:
                continue
            x, y = (K @ (X / X[2]))[:2]
            if not (0 <= x <= w - 1 and 0 <= y <= h - 1):
                continue
            x0, y0 = min(int(np.floor(x)), w - 2), min(int(np.floor(y)), h - 2)
            a, b = x - x0, y - y0
            val = ((1 - a) * (1 - b) * gray_r[y0, x0] + a * (1 - b) * gray_r[y0, x0 + 1]
                   + (1 - a) * b * gray_r[y0 + 1, x0] + a * b * gray_r[y0 + 1, x0 + 1])
            out[v, u] = abs(gray_t[v, u] - val)
    return out


def smoothed_gray(rgb: np.ndarray) -> np.ndarray:
    """(H, W) float32 grey in [0, 1], 5x5 box-filtered and normalised to zero mean and unit
    standard deviation over the image (auto-exposure changes the brightness between frames)."""
    g = cv2.blur(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0, (PHOTO_BLUR, PHOTO_BLUR))
    return ((g - g.mean()) / max(float(g.std()), 1e-3)).astype(np.float32)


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


def map_agrees(rgb: np.ndarray, map_rgb: np.ndarray, seen: np.ndarray, photo_th: float) -> np.ndarray:
    """(H, W) bool: where the static map's render matches the frame, in 5x5-smoothed grey
    normalised to zero mean and unit std over the pixels the map covers (exposure differs)."""
    if seen.sum() < 16:
        return np.zeros(seen.shape, bool)
    def norm(img):
        g = cv2.blur(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0, (PHOTO_BLUR, PHOTO_BLUR))
        return (g - g[seen].mean()) / max(float(g[seen].std()), 1e-3)
    return seen & (np.abs(norm(rgb) - norm(map_rgb)) < photo_th)


def rigid_residual_reference(flow: np.ndarray, depth: np.ndarray, K: np.ndarray, T_rt: np.ndarray) -> np.ndarray:
    """Slow reference of :func:`rigid_residual`, pixel by pixel."""
    h, w = depth.shape
    out = np.full((h, w), np.inf)
    Kinv = np.linalg.inv(K)
    for v in range(h):
        for u in range(w):
            d = depth[v, u]
            if d <= 0:
                continue
            X = T_rt[:3, :3] @ (d * Kinv @ np.array([u, v, 1.0])) + T_rt[:3, 3]
            if X[2] <= 0:
                continue
            p = K @ (X / X[2])
            out[v, u] = np.hypot(p[0] - (u + flow[v, u, 0]), p[1] - (v + flow[v, u, 1]))
    return out


@functools.partial(jax.jit, static_argnames=("lam", "min_overlap", "size"))
def _long_term(depths: Float[Array, "K h w"], K: Float[Array, "3 3"], T_ti: Float[Array, "K 4 4"],
               gap: Float[Array, " K"], real: Bool[Array, " K"], min_overlap: float, lam: float,
               size: tuple[int, int]):
    """Overlaps of K keyframes with I_t and their Eq. 4 scores (padded rows: real = False)."""
    ov = jax.vmap(lambda d, T: overlap_ratio(d, K, K, T, size))(depths, T_ti)
    return ov, long_term_scores(ov, gap, real & (ov >= min_overlap), lam)


@functools.partial(jax.jit, static_argnames=("n_labels",))
def segment_fractions(labels: Int[Array, "H W"], values: Float[Array, "H W"], weight: Float[Array, "H W"],
                      n_labels: int) -> Float[Array, " L"]:
    """Weighted mean of ``values`` over each segment label 0..n_labels-1 (0 where a segment
    has no weight)."""
    flat = labels.reshape(-1)
    wv = weight.reshape(-1)
    s = jax.ops.segment_sum(values.reshape(-1) * wv, flat, num_segments=n_labels)
    c = jax.ops.segment_sum(wv, flat, num_segments=n_labels)
    return jnp.where(c > 0, s / jnp.maximum(c, 1e-12), 0.0)


def segment_vote(labels: Int[Array, "H W"], evidence: Float[Array, "H W"], textured: Float[Array, "H W"],
                 track: Float[Array, "H W"], n_labels: int, seg_fraction: float,
                 track_fraction: float) -> Bool[Array, "H W"]:
    """M_seg: every pixel of a segment in which the motion evidence covers ``seg_fraction`` of
    the textured pixels (only they can carry evidence), or the mover track ``track_fraction``
    of all pixels."""
    fe = segment_fractions(labels, evidence, textured, n_labels)
    ft = segment_fractions(labels, track, jnp.ones_like(track), n_labels)
    return ((fe >= seg_fraction) | (ft >= track_fraction))[labels]


def segment_vote_reference(labels: np.ndarray, evidence: np.ndarray, textured: np.ndarray, track: np.ndarray,
                           seg_fraction: float, track_fraction: float) -> np.ndarray:
    """Slow reference of :func:`segment_vote`: one segment at a time."""
    out = np.zeros(labels.shape, bool)
    for lab in np.unique(labels):
        sel = labels == lab
        tex = textured[sel]
        fe = (evidence[sel] * tex).sum() / tex.sum() if tex.sum() > 0 else 0.0
        if fe >= seg_fraction or track[sel].mean() >= track_fraction:
            out[sel] = True
    return out


def textured(rgb: np.ndarray) -> np.ndarray:
    """(H, W) bool: enough local structure (min eigenvalue of the structure tensor) for the flow
    to be trusted. On flat walls and floors DIS interpolates: its flow is smooth, passes the
    forward-backward check, and is still wrong by a pixel or more."""
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    return cv2.cornerMinEigenVal(gray, TEXTURE_BLOCK, 3) >= TEXTURE_MIN_EIG


# --- host helpers ------------------------------------------------------------------------------


def drop_small(mask: np.ndarray, min_pixels: int) -> np.ndarray:
    """Remove 8-connected components of fewer than ``min_pixels`` pixels."""
    if min_pixels <= 1 or not mask.any():
        return mask
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_pixels
    return keep[lab]


def new_regions(mask: np.ndarray, tracked: np.ndarray, min_pixels: int) -> np.ndarray:
    """Connected components of ``mask`` of at least ``min_pixels`` that do not touch the
    ``tracked`` mask at all: movers seen for the first time (a component that touches the
    track is the same mover, grown)."""
    if not mask.any():
        return mask
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    touched = np.zeros(n, bool)
    touched[np.unique(lab[tracked & mask])] = True
    keep = (stats[:, cv2.CC_STAT_AREA] >= min_pixels) & ~touched
    keep[0] = False
    return keep[lab]


def carried_lab_distance(lab_src: np.ndarray, lab_dst: np.ndarray, flow_dst_to_src: np.ndarray,
                         border: int = cv2.BORDER_CONSTANT) -> np.ndarray:
    """(H, W) CIE Lab distance (OpenCV 8-bit Lab, 3x3-smoothed) between each pixel p of ``lab_dst``
    and the pixel p + flow(p) of ``lab_src`` (bilinear; what :func:`carry` takes from with the
    default ``border``, 0 outside)."""
    h, w = lab_dst.shape[:2]
    grid = flowmod.pixel_grid(h, w) + flow_dst_to_src
    taken = cv2.remap(cv2.blur(lab_src.astype(np.float32), (3, 3)), grid[..., 0], grid[..., 1], cv2.INTER_LINEAR,
                      borderMode=border, borderValue=0.0)
    return np.linalg.norm(cv2.blur(lab_dst.astype(np.float32), (3, 3)) - taken, axis=-1)


def carry_mismatch(lab_prev: np.ndarray, lab_next: np.ndarray, flow_prev_to_next: np.ndarray,
                   region: np.ndarray) -> float:
    """Median CIE Lab distance (OpenCV 8-bit Lab, 3x3-smoothed) between the pixels of ``region``
    in the earlier frame and the pixels of the later frame the flow sends them to."""
    d = carried_lab_distance(lab_next, lab_prev, flow_prev_to_next, cv2.BORDER_REPLICATE)
    return float(np.median(d[region]))


def at_rest(track: np.ndarray, fresh: np.ndarray, mover: np.ndarray, change: np.ndarray) -> np.ndarray:
    """The 8-connected components of ``track`` that stopped: at most REST_MAX_FRESH of their
    pixels carry fresh evidence (a walking person's track is mostly fresh), and their ``mover``
    pixels look as they did at their last evidence (median ``change``, the Lab distance, at most
    REST_MAX_LAB_DISTANCE: where a mover walked on, its track lies on background). Per component:
    a textured mover's per-pixel colour changes under the flow's sub-pixel errors."""
    if not (track & mover).any():
        return np.zeros_like(track)
    n, lab = cv2.connectedComponents(track.astype(np.uint8), connectivity=8)
    area = np.bincount(lab.ravel(), minlength=n)
    hot = np.bincount(lab[fresh], minlength=n)
    keep = hot <= REST_MAX_FRESH * area
    keep[0] = False
    for i in np.flatnonzero(keep):
        sel = (lab == i) & mover
        keep[i] = sel.any() and float(np.median(change[sel])) <= REST_MAX_LAB_DISTANCE
    return keep[lab] & mover


def components_touching(mask: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """The 8-connected components of ``mask`` that contain at least one ``seeds`` pixel."""
    if not (mask & seeds).any():
        return np.zeros_like(mask)
    n, lab = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    keep[np.unique(lab[mask & seeds])] = True
    keep[0] = False
    return keep[lab]


def object_extent(rgb: np.ndarray, seeds: np.ndarray, band_px: float, scale: float = 1.0,
                  iters: int = 1) -> np.ndarray:
    """M_seg by graph cut: the whole objects that the mask components ``seeds`` (H, W) bool lie
    on, (H, W) bool. Per component, at ``scale`` of the image: GrabCut with the closed, hole-filled
    component as probable foreground, the ``band_px`` band around it as probable background and
    everything beyond as background; the graph cut then takes the pixels whose colour fits the
    component's model (filling the patches flow evidence missed inside a mover) and drops those
    that fit the surroundings (the halo DIS smears onto them). The object cannot grow beyond the
    band, so a false alarm grows by at most ``band_px``. Where the cut drops most of a component
    (the colours cannot tell it from its surroundings), a small one is dropped and one of at least
    OBJECT_KEEP_AREA is kept as it was; a cut that grows a component beyond OBJECT_MAX_GROWTH times
    its area keeps the component as it was."""
    from scipy import ndimage

    if not seeds.any():
        return seeds
    h, w = seeds.shape
    sw, sh = max(8, int(round(w * scale))), max(8, int(round(h * scale)))
    s = sw / w
    img = cv2.cvtColor(cv2.resize(rgb, (sw, sh), interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2BGR)
    sm = cv2.resize(seeds.astype(np.uint8), (sw, sh), interpolation=cv2.INTER_AREA) > 0
    px = w / REFERENCE_WIDTH * s
    band = max(1, int(round(band_px * px)))
    close = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * max(1, int(round(OBJECT_CLOSE_PX * px / 2))) + 1,) * 2)
    grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * band + 1,) * 2)
    out = np.zeros((sh, sw), bool)
    big = OBJECT_KEEP_AREA * sw * sh
    n, lab, stats, _ = cv2.connectedComponentsWithStats(sm.astype(np.uint8), connectivity=8)
    for i in range(1, n):
        x, y, bw, bh, area = stats[i]
        x0, y0, x1, y1 = max(0, x - band), max(0, y - band), min(sw, x + bw + band), min(sh, y + bh + band)
        comp = lab[y0:y1, x0:x1] == i
        if area < OBJECT_MIN_PIXELS:
            out[y0:y1, x0:x1] |= comp
            continue
        core = ndimage.binary_fill_holes(cv2.morphologyEx(comp.astype(np.uint8), cv2.MORPH_CLOSE, close) > 0)
        gc = np.full(comp.shape, cv2.GC_BGD, np.uint8)
        gc[cv2.dilate(core.astype(np.uint8), grow) > 0] = cv2.GC_PR_BGD
        gc[core] = cv2.GC_PR_FGD
        if (gc == cv2.GC_BGD).sum() < OBJECT_MIN_PIXELS // 4:  # no surroundings to model: keep it
            out[y0:y1, x0:x1] |= core
            continue
        cv2.setRNGSeed(0)  # GrabCut's k-means initialisation draws from OpenCV's global RNG
        try:
            cv2.grabCut(np.ascontiguousarray(img[y0:y1, x0:x1]), gc, None, np.zeros((1, 65)), np.zeros((1, 65)),
                        iters, cv2.GC_INIT_WITH_MASK)
        except cv2.error:  # degenerate colour model (e.g. a flat image): keep the component
            out[y0:y1, x0:x1] |= core
            continue
        fg = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
        if area >= big and (fg & core).sum() < OBJECT_MIN_KEPT * core.sum():
            fg = comp  # camouflaged, but too large to be a flow false alarm: keep the evidence
        elif fg.sum() > OBJECT_MAX_GROWTH * comp.sum():
            fg = comp  # a patch of evidence on a larger object (a false alarm on the teddy) must not take all of it
        out[y0:y1, x0:x1] |= fg
    out = ndimage.binary_fill_holes(out)
    if s != 1.0:
        out = cv2.resize(out.astype(np.uint8) * 255, (w, h), interpolation=cv2.INTER_LINEAR) > 127
    return out


def object_snapshot(cut: np.ndarray, evidence: np.ndarray, carried: np.ndarray, band_px: float) -> np.ndarray:
    """The movers' whole-object snapshot, (H, W) bool: per evidence component, grown by ``band_px``
    (the graph cut's reach), the cut's object ``cut`` where it holds at least REST_SNAPSHOT_HELD of
    the component's ``evidence`` pixels and of its ``carried`` snapshot (of the previous frame),
    else that snapshot: it shrinks no faster than that per frame (a mover that stops loses its
    evidence, and the cut seeded by what is left holds less of it);
    nothing away from the evidence (a track that died takes its snapshot along)."""
    if not evidence.any():
        return np.zeros_like(evidence)
    r = max(1, int(round(band_px)))
    near = cv2.dilate(evidence.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2))
    n, lab = cv2.connectedComponents(near, connectivity=8)
    area = np.bincount(lab[cut], minlength=n)
    held = area >= REST_SNAPSHOT_HELD * np.maximum(np.bincount(lab[evidence], minlength=n),
                                                   np.bincount(lab[carried], minlength=n))
    return np.where(held[lab], cut, carried) & (lab > 0)


def snapshot_at_rest(snapshot: np.ndarray, evidence: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """The 8-connected components of ``snapshot`` in which the ``rest`` pixels make up at least
    REST_SNAPSHOT_MIN_REST of the ``evidence`` pixels: movers that stopped as a whole (a walker
    whose one foot rests does not bring back the whole of its last snapshot)."""
    if not (rest & snapshot).any():
        return np.zeros_like(snapshot)
    n, lab = cv2.connectedComponents(snapshot.astype(np.uint8), connectivity=8)
    keep = np.bincount(lab[rest & evidence], minlength=n) >= REST_SNAPSHOT_MIN_REST * np.maximum(
        np.bincount(lab[evidence], minlength=n), 1)
    keep[0] = False
    return keep[lab]


def superpixels(rgb: np.ndarray, n_segments: int) -> tuple[np.ndarray, int]:
    """SLIC superpixels of an (H, W, 3) uint8 image at SEGMENT_SCALE, labels upsampled to
    (H, W) int32 (nearest). -> (labels, number of labels)."""
    from skimage.segmentation import slic

    h, w = rgb.shape[:2]
    sw, sh = max(8, int(round(w * SEGMENT_SCALE))), max(8, int(round(h * SEGMENT_SCALE)))
    small = cv2.resize(rgb, (sw, sh), interpolation=cv2.INTER_AREA)
    lab = slic(small, n_segments=n_segments, compactness=10.0, start_label=0, max_num_iter=5)
    lab = cv2.resize(lab.astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST)
    return lab, int(lab.max()) + 1


def carry(mask: np.ndarray, flow_to_prev: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """A mask of the previous frame carried into the current one: pixel p takes the previous
    mask at p + flow(p) (flow from the current to the previous frame), as a float in [0, 1]
    (bilinear). Any (H, W, ...) float image carries too."""
    h, w = mask.shape[:2]
    grid = flowmod.pixel_grid(h, w) + flow_to_prev
    out = cv2.remap(mask.astype(np.float32), grid[..., 0], grid[..., 1], interpolation=cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    return out


@dataclasses.dataclass
class KeyframeView:
    frame: int
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (h, w) subsampled pseudo-depth (0 unknown)
    w2c: np.ndarray  # (4, 4)


@dataclasses.dataclass
class MaskResult:
    mask: np.ndarray  # (H, W) bool, True = dynamic
    long_term: int  # frame of I* (-1: none)
    stats: dict
    #: earlier frames whose masks the backfill extended -> their new mask
    changed: dict = dataclasses.field(default_factory=dict)


class MotionMasker:
    """Per-frame motion masks of a sequence, fed frame by frame (host side).

    ``masker(t, rgb, w2c)`` -> :class:`MaskResult` for frame t; ``masker.add_keyframe(...)``
    makes a frame a long-term candidate. The masker keeps the last ``window`` frames and the
    frame-to-frame flows (for :meth:`backfill`).
    """

    def __init__(self, K: np.ndarray, size: tuple[int, int], cfg: MaskConfig):
        validate_mask_config(cfg)
        self.cfg = cfg
        self.K = np.asarray(K, np.float64)
        self.w, self.h = size
        self.px = self.w / REFERENCE_WIDTH
        self.dis = flowmod.make_dis(cfg.flow_preset)
        self.keyframes: list[KeyframeView] = []
        self.recent: list[tuple[int, np.ndarray, np.ndarray]] = []  # (frame, rgb, w2c) of the local window
        self.prev_strength: np.ndarray | None = None
        self.prev_count: np.ndarray | None = None
        #: masks.rest: per track pixel, evidence frames in which the map disagreed, and its Lab at its last evidence
        self.prev_moved: np.ndarray | None = None
        self.prev_look: np.ndarray | None = None
        self.prev_frame: int | None = None
        #: masks.rest: the movers' last whole-object snapshot (object_snapshot)
        self.prev_object: np.ndarray | None = None
        #: masks.backfill_extent: (frames left, region, area carried back) of the movers just confirmed
        self.regrow: tuple[int, np.ndarray, int] | None = None
        #: masks.flow_chain: the previous call's flows to its local references, by reference frame
        self.prev_flows: dict[int, flowmod.FlowResult] = {}
        #: frame t -> flow from t to the previous processed frame (float16, for backfill)
        self.back_flows: dict[int, tuple[int, np.ndarray]] = {}
        self.masks: dict[int, np.ndarray] = {}
        #: frame -> its CIE Lab image (uint8), for the backfill's appearance check
        self.lab: dict[int, np.ndarray] = {}
        #: frame -> where the static map's render agreed with it (masks.backfill_map)
        self.map_agree: dict[int, np.ndarray] = {}
        self.min_pixels = int(round(cfg.min_region * self.w * self.h))
        s = OVERLAP_SUBSAMPLE
        self.K_small = self.K.copy()
        self.K_small[:2] /= s
        self.K_small[:2, 2] = (self.K[:2, 2] + 0.5) / s - 0.5
        self.small = (max(1, self.w // s), max(1, self.h // s))

    # -- long-term keyframe (Eq. 4) --
    def add_keyframe(self, frame: int, rgb: np.ndarray, depth: np.ndarray, w2c: np.ndarray) -> None:
        d = cv2.resize(np.asarray(depth, np.float32), self.small, interpolation=cv2.INTER_NEAREST)
        self.keyframes.append(KeyframeView(frame, rgb, d, np.asarray(w2c, np.float64)))

    def select_long_term(self, t: int, w2c_t: np.ndarray):
        """Eq. 4 over the keyframes outside the local window -> (index, candidates, overlaps) or None."""
        cfg = self.cfg
        window = {f for f, _, _ in self.recent}
        cands = [k for k in self.keyframes if k.frame < t and t - k.frame <= cfg.max_age and k.frame not in window]
        if not cands:
            return None
        n = len(cands)
        pad = 1 << (n - 1).bit_length()  # a few padded shapes: one compile each
        depths = np.zeros((pad,) + cands[0].depth.shape, np.float32)
        T = np.tile(np.eye(4, dtype=np.float32), (pad, 1, 1))
        gap = np.zeros(pad, np.float32)
        for i, k in enumerate(cands):
            depths[i], T[i], gap[i] = k.depth, w2c_t @ np.linalg.inv(k.w2c), t - k.frame
        # O(I_t, I_i) measured from the keyframe's side: its pixels (it carries the depth) that
        # land in I_t
        ov, scores = _long_term(jnp.asarray(depths), jnp.asarray(self.K_small, jnp.float32), jnp.asarray(T),
                                jnp.asarray(gap), jnp.asarray(np.arange(pad) < n), cfg.min_overlap,
                                cfg.overlap_weight, self.small)
        ov, scores = np.asarray(ov)[:n], np.asarray(scores)[:n]
        if not np.isfinite(scores).any():
            return None
        return int(np.argmax(scores)), cands, ov

    # -- one frame --
    def _evidence(self, rgb: np.ndarray, refs: list[tuple[np.ndarray, np.ndarray]], depth: np.ndarray | None,
                  w2c_t: np.ndarray, ref_masks: list, has_global: bool, agree: np.ndarray | None = None,
                  chain: list[flowmod.FlowResult | None] | None = None):
        """Flows I_t -> each reference (rgb, w2c), F per flow, per-reference evidence (R, H, W)
        bool: the Sampson test (Eq. 6), or'ed with the rigid-flow + colour test when I_t has a
        map depth; then the long-term keyframe's reveal veto on the local references. ``agree``:
        where the static map's render matches I_t (:func:`map_agrees`), or None. ``chain[r]``
        (masks.flow_chain): the previous frame's flow to reference r, which the flow I_t -> I_{t-1}
        (the reference before r, computed directly) is chained with; None: computed directly."""
        cfg = self.cfg
        flows, valid, Fs = [], [], []
        if not refs:
            return [], np.zeros((0, self.h, self.w), bool)
        step = None
        for r, (im, _) in enumerate(refs):
            if chain is not None and chain[r] is not None and step is not None:
                fl = flowmod.chain_flows(step, chain[r])
            else:
                fl = flowmod.flow_with_check(rgb, im, preset=cfg.flow_preset, dis=self.dis)
                if chain is not None and r + 1 < len(chain) and chain[r + 1] is not None:
                    step = fl
            try:
                res = epipolar.estimate_fundamental(fl.flow, fl.confidence, min_confidence=F_MIN_CONFIDENCE,
                                                    max_points=F_MAX_POINTS, method=F_METHODS[cfg.f_method])
                F, good = res.F, True
            except (InputError, cv2.error):  # no camera motion or no consistent flow: no evidence from it
                F, good = np.eye(3), False
            flows.append(fl)
            Fs.append(F)
            valid.append(fl.valid & good)
        ev = np.array(sampson_evidence(jnp.asarray(np.stack(Fs), jnp.float32),
                                         jnp.asarray(np.stack([f.flow for f in flows])), jnp.asarray(np.stack(valid)),
                                         jnp.float32(cfg.e_th_px * self.px)))
        if cfg.rigid and depth is not None and (depth > 0).any():
            Kj = jnp.asarray(self.K, jnp.float32)
            T_rt = np.stack([w2c_r @ np.linalg.inv(w2c_t) for _, w2c_r in refs]).astype(np.float32)
            res, photo, tgt, ratio, across = (None if x is None else np.asarray(x) for x in rigid_tests(
                jnp.asarray(np.stack([f.flow for f in flows])), jnp.asarray(depth, jnp.float32), Kj, jnp.asarray(T_rt),
                jnp.asarray(smoothed_gray(rgb)), jnp.asarray(np.stack([smoothed_gray(im) for im, _ in refs])),
                split=cfg.depth_tolerance > 0))
            seen = np.zeros((self.h, self.w), bool)
            differs = (depth > 0) & ~agree if cfg.map_photo and agree is not None else np.zeros((self.h, self.w), bool)
            for r, fl in enumerate(flows):
                fin = np.isfinite(res[r]) & fl.valid
                if fin.sum() < 0.05 * fin.size:
                    continue
                # the static scene's residual (pose and depth errors) sets the scale
                thr = max(cfg.rigid_px * self.px, cfg.rigid_factor * float(np.median(res[r][fin])))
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
        if cfg.map_veto and agree is not None:
            ev &= ~agree[None]
        return flows, ev

    def __call__(self, t: int, rgb: np.ndarray, w2c_t: np.ndarray, depth: np.ndarray | None = None,
                 map_rgb: np.ndarray | None = None) -> MaskResult:
        """The mask of frame t (rgb (H, W, 3) uint8, pose w2c_t; depth (h, w) of the static map
        at t, 0 = unknown, or None; map_rgb (h, w, 3) uint8 its colour, where depth > 0). A map
        view of another size than the frame's is resized to it (depth: nearest, so that the
        map's edges and holes stay where they are)."""
        cfg = self.cfg
        t0 = time.perf_counter()
        if depth is not None and depth.shape != (self.h, self.w):
            depth = cv2.resize(np.asarray(depth, np.float32), (self.w, self.h), interpolation=cv2.INTER_NEAREST)
        if map_rgb is not None and map_rgb.shape[:2] != (self.h, self.w):
            map_rgb = cv2.resize(map_rgb, (self.w, self.h), interpolation=cv2.INTER_LINEAR)
        blank = np.zeros((self.h, self.w), bool)
        if not cfg.enabled:
            self.masks[t] = blank
            return MaskResult(blank, -1, {"dynamic": 0.0, "ms": 0.0})
        # where the static map's render matches the frame: once per frame for the colour evidence
        # (map_photo), the backfill's stop (backfill_map) and the permanent-track check
        agree = map_agrees(rgb, map_rgb, depth > 0, cfg.photo_th) if map_rgb is not None and depth is not None else None
        refs, names, ref_masks = [], [], []
        lt = -1
        if cfg.long_term:
            sel = self.select_long_term(t, w2c_t)
            if sel is not None:
                k, cands, _ = sel
                lt = cands[k].frame
                refs.append((cands[k].rgb, cands[k].w2c))
                names.append("global")
                ref_masks.append(self.masks.get(lt))
        window = self.recent[-cfg.window:] if cfg.window > 0 else []
        for f, im, T in reversed(window):
            refs.append((im, T))
            ref_masks.append(self.masks.get(f))
            names.append(f"local{t - f}")
        chain = None
        if cfg.flow_chain and window and self.prev_frame == window[-1][0]:
            # I_t -> I_{t-1} is computed, and chained with I_{t-1}'s flows to the older window frames
            chain = [None] * (len(refs) - len(window)) + [None] + [self.prev_flows.get(f) for f, _, _ in
                                                                    reversed(window[:-1])]
        flows, ev = self._evidence(rgb, refs, depth, w2c_t, ref_masks, bool(names) and names[0] == "global", agree,
                                   chain)
        if cfg.flow_chain:
            self.prev_flows = {f: flows[len(refs) - len(window) + i] for i, (f, _, _) in enumerate(reversed(window))}
        tex = textured(rgb)
        votes = ev.sum(axis=0) if len(refs) else np.zeros((self.h, self.w), int)
        raw = drop_small((votes >= min(cfg.min_votes, len(refs))) & tex, self.min_pixels) if len(refs) else blank
        m_global = drop_small(ev[0], self.min_pixels) if names and names[0] == "global" else blank
        # mover track: the previous track strength carried along the flow to the previous frame
        carried = np.zeros((self.h, self.w), np.float32)
        count = np.zeros((self.h, self.w), np.float32)
        # masks.rest's state (the rounds' only): per track pixel, evidence frames in which the map
        # disagreed, and its smoothed Lab at its last evidence
        lab_img = cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB) if cfg.backfill or cfg.rest else None
        moved = look = lab_s = None
        if cfg.rest:
            moved = np.zeros((self.h, self.w), np.float32)
            lab_s = look = cv2.blur(lab_img.astype(np.float32), (REST_BLUR, REST_BLUR))
        rest = np.zeros((self.h, self.w), bool)
        prev_idx = next((i for i, nm in enumerate(names) if nm.startswith("local")), None)
        follows = False  # the previous call was on the previous window frame: its state carries along fl
        if prev_idx is not None:
            f_prev = window[-1][0]
            fl = flows[prev_idx]
            follows = self.prev_frame == f_prev
            if cfg.backfill:  # the flow t-1 -> t on t-1's pixels carries a mask of t back to t-1
                self.back_flows[t] = (f_prev, fl.flow_bw.astype(np.float16))
                for old in [f for f in self.back_flows if f < t - cfg.max_backfill]:
                    del self.back_flows[old]
                    self.lab.pop(old, None)
                    self.map_agree.pop(old, None)
        if cfg.backfill:
            self.lab[t] = lab_img
            if cfg.backfill_map and agree is not None:
                self.map_agree[t] = agree
        n_seg = 0
        if cfg.segments == "superpixel":
            labels, n_seg = superpixels(rgb, cfg.n_segments)
            lab, rj, tj = jnp.asarray(labels), jnp.asarray(raw, jnp.float32), jnp.asarray(tex, jnp.float32)
            fresh = raw | np.asarray(segment_vote(lab, rj, tj, jnp.zeros((self.h, self.w), jnp.float32), n_seg,
                                                  cfg.seg_fraction, 2.0))
        else:
            fresh = raw
        if cfg.track and follows and self.prev_strength is not None:
            carried = carry(self.prev_strength, fl.flow)
            count = carry(self.prev_count, fl.flow)
            if cfg.rest:
                moved = carry(self.prev_moved, fl.flow)
                # (as the count below: the mover's pixels carried as a mask, or they erode)
                was = carry(self.prev_moved >= BACKFILL_MOVER_FRAMES - 0.5, fl.flow) >= 0.5
                moved = np.where(was, np.maximum(moved, BACKFILL_MOVER_FRAMES), moved)
                look = carry(self.prev_look, fl.flow)
            # a confirmed mover (evidence in permanent_after frames) does not fade: a chair put
            # down is still movable
            # (the confirmed region is carried as a mask, not through the interpolated counts,
            # whose border falls below the threshold at every sub-pixel shift: a track confirmed
            # a few frames ago eroded away within 10 frames once its evidence stopped)
            # With masks.rest only (the rounds'): end to end on teddy_walker_dev, online too, the
            # final IoU fell 0.723 -> 0.650
            th = cfg.permanent_after - 0.5
            keep_rest = cfg.rest and agree is not None
            if cfg.permanent_after <= 0:
                permanent = count < 0
            elif not keep_rest:
                permanent = count >= th
            else:
                permanent = carry(self.prev_count >= th, fl.flow) >= 0.5
                count = np.where(permanent, np.maximum(count, cfg.permanent_after), count)
            # ... near flow that is forward-backward consistent: on the background a mover has just
            # uncovered it is not, and a permanent track carried there would stay behind on static
            # pixels (M3DGR: boxes and floor behind the walking person). Measured, masked share on
            # M3DGR / ideal-map IoU on teddy_walker_dev: 5.2 % / 0.74 without this, 4.4 % / 0.64
            # on consistent pixels only, 4.7 % / 0.72 within TRACK_VALID_PX of them
            r = max(1, int(round(TRACK_VALID_PX * self.px)))
            permanent &= cv2.dilate(fl.valid.astype(np.uint8), np.ones((2 * r + 1,) * 2, np.uint8)) > 0
            if agree is not None:
                # ... unless the static map agrees with what is seen there (a false alarm that
                # got confirmed must not stay forever), except (masks.rest) on a mover come to
                # rest that the map absorbed: it disagreed with the map while it moved, and still
                # looks as it did then
                if keep_rest:
                    rest = (moved >= BACKFILL_MOVER_FRAMES - 0.5) & permanent
                    rest &= at_rest(carried >= cfg.track_fraction, fresh, rest, np.linalg.norm(lab_s - look, axis=-1))
                permanent &= ~agree | rest
            if keep_rest:  # a permanent pixel is renewed (repeated bilinear carries blur a resting track away)
                carried = np.where(permanent & (carried >= cfg.track_fraction), 1.0, carried)
            carried = np.where(permanent, carried, carried * cfg.track_decay)
            if cfg.map_veto and agree is not None:
                carried = np.where(agree & ~rest, 0.0, carried)  # ... nor is the track carried onto it

        # the track adds pixels, not segments: a false positive must not grow from frame to frame
        mask = fresh | (carried >= cfg.track_fraction)
        mask = drop_small(mask, self.min_pixels)
        # strength: 1 where there is fresh evidence, the decayed carried value elsewhere in the mask
        strength = np.where(fresh & mask, 1.0, np.where(mask, carried, 0.0)).astype(np.float32)
        count_before = count
        count = np.where(mask, np.minimum(count + fresh, 1e3), 0.0).astype(np.float32)
        if cfg.rest:
            differs = fresh if agree is None else fresh & ~agree
            moved = np.where(mask, np.minimum(moved + differs, 1e3), 0.0).astype(np.float32)
            look = np.where((fresh & mask)[..., None], lab_s, look).astype(np.float32)
        r = int(round(cfg.dilate_px * self.px))
        if r > 0 and mask.any():
            mask = cv2.dilate(mask.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2)) > 0
        evidence_mask = mask
        if cfg.segments == "graphcut" and mask.any():
            # whole objects; the track state above and the backfill below stay the evidence's, so
            # the graph cut's growth is recomputed each frame and never compounds (measured on
            # the static teddy: a grown false alarm carried back through 30 frames took the teddy)
            mask = drop_small(object_extent(rgb, mask, cfg.seg_band_px, cfg.seg_scale, cfg.seg_iters),
                              self.min_pixels)
            if cfg.rest:
                # a mover come to rest keeps the whole object the cut last held while it moved
                carried_obj = blank
                if follows and self.prev_object is not None:
                    carried_obj = carry(self.prev_object.astype(np.float32), fl.flow) >= 0.5
                    if f_prev in self.lab:
                        # only where the frame still looks like the pixel it was carried from: a
                        # snapshot carried onto the background a mover just left would stay there
                        carried_obj &= (carried_lab_distance(self.lab[f_prev], lab_img, fl.flow)
                                        <= BACKFILL_MAX_LAB_DISTANCE)
                snapshot = object_snapshot(mask, evidence_mask, carried_obj, cfg.seg_band_px * self.px)
                mask |= snapshot_at_rest(snapshot, evidence_mask, rest)
                self.prev_object = snapshot
            # the cut drops components its colour models cannot tell from their surroundings
            # (flow false alarms); a mover come to rest that the map absorbed stays (the chair)
            mask |= evidence_mask & rest
        elif cfg.rest:
            self.prev_object = None
        self.prev_strength, self.prev_count, self.prev_frame = strength, count, t
        self.prev_moved, self.prev_look = moved, look
        changed: dict[int, np.ndarray] = {}
        if cfg.backfill:
            # a mover just confirmed (evidence in permanent_after frames, or a large region seen for
            # the first time when permanence is off): it was there before, still (the long-term case)
            # or entering; carry its whole mask component back through the earlier frames
            if cfg.permanent_after > 0:
                th = cfg.permanent_after - 0.5
                born = (count >= th) & (count_before < th)
                new = (components_touching(evidence_mask, born)
                       & ~components_touching(evidence_mask, count_before >= th))
            else:
                new = new_regions(fresh & evidence_mask, carried >= 0.5, BACKFILL_MIN_REGIONS * self.min_pixels)
            regrow = None
            if cfg.backfill_extent and cfg.segments == "graphcut":
                # the whole object the graph cut found, not the patchy evidence: the first detection
                # of a chair lifted off the floor is its leading part. Where the cut dropped the
                # component (its colours match the surroundings: most flow false alarms) nothing
                # is carried back, unless it appears within BACKFILL_REGROW_FRAMES frames; while it
                # keeps growing BACKFILL_REGROW-fold it is carried back again (an entering walker's
                # backfill still stops at the frames it was not there in: the Lab checks in backfill())
                if self.regrow is not None and follows:
                    left, region, area = self.regrow
                    region = carry(region.astype(np.float32), fl.flow) >= 0.5
                    grown = components_touching(mask, region)
                    if grown.sum() > BACKFILL_REGROW * area:
                        changed = self.backfill(t, grown)
                        regrow = (BACKFILL_REGROW_FRAMES, grown | region, int(grown.sum()))
                    elif left > 1:
                        regrow = (left - 1, region, area)
                if new.any():
                    obj = components_touching(mask, new)
                    if regrow is None:
                        regrow = (BACKFILL_REGROW_FRAMES, obj | new, int(obj.sum()))
                    else:  # a regrown object and a new one: the two must grow
                        regrow = (BACKFILL_REGROW_FRAMES, regrow[1] | obj | new, int((regrow[1] | obj).sum()))
                    new = obj
            self.regrow = regrow
            if new.any():
                changed.update(self.backfill(t, new))
        self.recent = (self.recent + [(t, rgb, np.asarray(w2c_t, np.float64))])[-max(cfg.window, 1):]
        self.masks[t] = mask
        stats = {"dynamic": float(mask.mean()), "global": float(m_global.mean()), "evidence": float(raw.mean()),
                 "track": float((carried >= 0.5).mean()), "refs": len(refs), "long_term": lt,
                 "segments": n_seg, "backfilled": len(changed), "ms": 1000 * (time.perf_counter() - t0)}
        return MaskResult(mask, lt, stats, changed)

    def backfill(self, t: int, region: np.ndarray) -> dict[int, np.ndarray]:
        """Carry ``region`` (a mask of frame t) back through the stored frame-to-frame flows and
        add it to the earlier masks, until it leaves the image, shrinks below min_region or
        max_backfill frames are done. -> {frame: its updated mask}."""
        changed = {}
        cur, f = region.astype(np.float32), t
        look = self.lab[t][region].mean(0) if t in self.lab else None
        unheld = 0  # frames so far in which the map did not hold the carried region
        for _ in range(self.cfg.max_backfill):
            if f not in self.back_flows:
                break
            f_prev, fw = self.back_flows[f]
            fw = fw.astype(np.float32)
            cur = carry(cur, fw)
            m = drop_small(cur >= 0.5, self.min_pixels)
            if not m.any() or f_prev not in self.masks:
                break
            # the object must still be there. Each carried pixel must look like the pixel of the later
            # frame it was carried from (stops at the frame where a mover appeared), and the region
            # must keep the mover's mean colour (stops where a mover that walked in has slid out of
            # the carried region, which then lies on background); a chair that stood still passes both.
            # With backfill_map, the static map must not reproduce the region there either
            if f_prev in self.lab:
                if f in self.lab and carry_mismatch(self.lab[f_prev], self.lab[f], fw, m) > BACKFILL_MAX_LAB_DISTANCE:
                    break
                if look is not None and np.linalg.norm(self.lab[f_prev][m].mean(0) - look) > BACKFILL_MAX_MEAN_DRIFT:
                    break
            if f_prev in self.map_agree and unheld < BACKFILL_MOVER_FRAMES:
                if self.map_agree[f_prev][m].mean() > BACKFILL_MAX_MAP_AGREEMENT:
                    break
                unheld += 1
            old = self.masks[f_prev]
            if (m & ~old).sum() > 0.02 * m.sum():  # frames where the mover was masked already pass
                self.masks[f_prev] = old | m
                changed[f_prev] = self.masks[f_prev]
            cur, f = m.astype(np.float32), f_prev
        return changed


@jax.jit
def anchored_in_mask(means: Float[Array, "M 3"], anchor: Int[Array, " M"], frame: Int[Array, ""],
                     w2c: Float[Array, "4 4"], K: Float[Array, "3 3"], mask: Bool[Array, "H W"]) -> Bool[Array, " M"]:
    """Gaussians spawned by keyframe ``frame`` whose centre projects into its motion mask: they
    were seeded on a mover (the mask of that keyframe grew after it was mapped)."""
    u, v, _, inside = centre_pixels(means, w2c, K, mask.shape)
    return (anchor == frame) & inside & mask[v, u]
