"""Tracking loss and relocalisation (host side: OpenCV ORB, DIS flow, RANSAC PnP).

What the online loop (``rosejax.pipeline.online``) asks of this module, and why each piece is
what it is (``docs/design/reloc.md``):

- :func:`texture` / :func:`textureless`: a frame with no texture (black, flat, heavily blurred)
  cannot be tracked and must not be mapped. Grey contrast below an absolute floor, or a sharpness
  (mean |Laplacian| after a 1 px Gaussian) below a fraction of the recent tracked frames' median:
  relative, so that it holds for any scene and resolution.
- :func:`photometric_check`: the frame against the static map's render at a pose, as a zero-mean
  normalised cross-correlation (ZNCC) of grey levels over the pixels the map covers. Unlike the
  step's L1 tracking loss it does not depend on the scene's contrast or exposure: a right pose
  gives 0.7-0.95 on TUM teddy, a wrong one (a cut) 0.0-0.4.
- :func:`global_descriptor` / :func:`rank_keyframes`: candidate keyframes for a lost frame, by a
  cheap global descriptor (a 32x24 blurred grey thumbnail, ZNCC, plus a hue-saturation histogram,
  Bhattacharyya coefficient).
- :func:`orb_hypothesis` (wide baselines) and :func:`flow_hypothesis` (small ones): a pose of the
  lost frame against one keyframe's pseudo-depth by RANSAC PnP.
- :func:`refine_against_map`: every hypothesis is judged against the map: the map is rendered at
  it, DIS flow from the render to the frame and PnP on the render's depth move it to where the
  map says it is, and it is accepted only with enough PnP inliers and a photometric check at the
  refined pose (a RANSAC consensus of a dozen ORB matches can be chance; a dense flow to a render
  that then correlates with the frame is not).

Everything is deterministic: the RANSAC calls seed OpenCV's generator themselves.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from rosejax.errors import InputError
from rosejax.frontend import depth as frontend
from rosejax.frontend import flow as flowmod

#: OpenCV's generator is seeded with this before each RANSAC of this module (repeatable, resumable)
RANSAC_SEED: int = 0
#: the thumbnail of the global descriptor (width, height) and its blur (px of the thumbnail)
THUMB_SIZE: tuple[int, int] = (32, 24)
THUMB_BLUR: float = 1.0
#: hue x saturation bins of the colour histogram
HIST_BINS: tuple[int, int] = (8, 4)
#: Lowe's ratio of the ORB matches; RANSAC iterations and confidence of the ORB PnP
ORB_RATIO: float = 0.8
ORB_RANSAC_ITERS: int = 500
ORB_RANSAC_CONFIDENCE: float = 0.999
#: the ORB PnP's reprojection threshold (px at REFERENCE_WIDTH: ORB keypoints are whole pixels of
#: a pyramid level, not DIS's sub-pixel flow)
ORB_THRESHOLD_PX: float = 3.0
#: blur (px) of both images before the ZNCC (the render is smoother than the frame)
ZNCC_BLUR: float = 1.0
#: the map's depth is kept for a relocalised keyframe where its render moves less than this (px at
#: 320 wide) to the frame (agreeing_depth)
AGREE_PX: float = 1.0
#: recent tracked frames whose sharpness forms the reference of the blur test, and the fewest needed
SHARPNESS_WINDOW: int = 30
SHARPNESS_MIN_HISTORY: int = 5


@dataclass(frozen=True)
class Texture:
    contrast: float  # grey standard deviation (0..255)
    sharpness: float  # mean |Laplacian| of the grey image after a 1 px Gaussian


@dataclass(frozen=True)
class Hypothesis:
    """A pose of the lost frame: world -> camera, from keyframe ``keyframe`` by ``via``."""

    w2c: np.ndarray
    keyframe: int
    via: str  # "flow" / "orb"
    inliers: int


@dataclass(frozen=True)
class Verdict:
    """A hypothesis judged against the map: the refined pose, the map-render PnP's inliers, the
    covered fraction and the ZNCC at the refined pose; ``depth``: the map's depth there."""

    w2c: np.ndarray
    inliers: int
    cover: float
    zncc: float
    accepted: bool
    depth: np.ndarray | None = None


def grey(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb


def texture(rgb: np.ndarray) -> Texture:
    """The frame's contrast and sharpness (uint8 RGB)."""
    g = grey(rgb).astype(np.float32)
    lap = cv2.Laplacian(cv2.GaussianBlur(g, (0, 0), 1.0), cv2.CV_32F)
    return Texture(float(g.std()), float(np.mean(np.abs(lap))))


def blurred(tex: Texture, history: tuple[float, ...], fraction: float) -> bool:
    """Whether the frame is blurrier than ``fraction`` of the recent tracked frames' median
    sharpness (``history``; False without enough of it, or with fraction 0)."""
    if fraction <= 0 or len(history) < SHARPNESS_MIN_HISTORY:
        return False
    return tex.sharpness < fraction * float(np.median(history))


def textureless(tex: Texture, history: tuple[float, ...], min_contrast: float, min_sharpness: float) -> str | None:
    """Why a frame cannot be tracked for want of texture (None: it has enough). ``history``: the
    sharpness of the recent tracked frames."""
    if tex.contrast < min_contrast:
        return f"no texture (grey contrast {tex.contrast:.1f} < {min_contrast:g}: a black or flat image)"
    if len(history) >= SHARPNESS_MIN_HISTORY:
        ref = float(np.median(history))
        if ref > 0 and tex.sharpness < min_sharpness * ref:
            return f"no texture (sharpness {tex.sharpness / ref:.2f}x the recent frames': heavy blur)"
    return None


def zncc(a: np.ndarray, b: np.ndarray, where: np.ndarray) -> float:
    """Zero-mean normalised cross-correlation of two grey images over ``where`` (-1..1; 0 when
    fewer than 100 pixels or one of them is flat there)."""
    if int(where.sum()) < 100:
        return 0.0
    a = cv2.GaussianBlur(a.astype(np.float32), (0, 0), ZNCC_BLUR)[where]
    b = cv2.GaussianBlur(b.astype(np.float32), (0, 0), ZNCC_BLUR)[where]
    a, b = a - a.mean(), b - b.mean()
    den = float(np.sqrt(np.sum(a * a) * np.sum(b * b)))
    return float(np.sum(a * b) / den) if den > 1e-6 else 0.0


def photometric_check(rgb: np.ndarray, map_depth: np.ndarray, map_rgb: np.ndarray) -> tuple[float, float]:
    """(covered fraction, ZNCC) of the frame (uint8 RGB, any size) against the map's render
    (depth, 0 = transparent; colour uint8), at the render's size."""
    h, w = map_depth.shape
    if rgb.shape[:2] != (h, w):
        rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
    seen = map_depth > 0
    return float(seen.mean()), zncc(grey(rgb), grey(np.asarray(map_rgb, np.uint8)), seen)


def global_descriptor(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(thumbnail: zero-mean unit-norm blurred grey 32x24, flattened; sqrt of the normalised
    hue-saturation histogram) of a uint8 RGB image."""
    t = cv2.resize(grey(rgb), THUMB_SIZE, interpolation=cv2.INTER_AREA).astype(np.float32)
    t = cv2.GaussianBlur(t, (0, 0), THUMB_BLUR).ravel()
    t = t - t.mean()
    t = t / max(float(np.linalg.norm(t)), 1e-6)
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
    hist = cv2.calcHist([hsv], [0, 1], None, list(HIST_BINS), [0, 180, 0, 256]).ravel()
    hist = np.sqrt(hist / max(float(hist.sum()), 1.0))
    return t, hist.astype(np.float32)


def similarity(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> float:
    """Mean of the thumbnails' correlation and the histograms' Bhattacharyya coefficient."""
    return 0.5 * float(a[0] @ b[0]) + 0.5 * float(a[1] @ b[1])


def rank_keyframes(desc: tuple[np.ndarray, np.ndarray], keyframes: list[tuple[int, tuple]], count: int) -> list[int]:
    """The ``count`` keyframes (frame, descriptor) most similar to ``desc``, best first."""
    scored = sorted(((similarity(desc, d), f) for f, d in keyframes), key=lambda x: (-x[0], x[1]))
    return [f for _, f in scored[:count]]


def weight_from_confidence(conf: np.ndarray) -> np.ndarray:
    """The depth filter's weight back from a stored keyframe confidence (frontend.confidence_from_weight)."""
    return (-np.log(np.maximum(1.0 - np.asarray(conf, np.float64), 1e-6))).astype(np.float32)


def _pose(rvec, tvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = np.asarray(tvec).reshape(3)
    return T


class OrbFrame:
    """ORB keypoints and descriptors of one image (computed once per lost frame / keyframe)."""

    def __init__(self, rgb: np.ndarray, n_features: int):
        orb = cv2.ORB_create(nfeatures=int(n_features), fastThreshold=7)
        kp, des = orb.detectAndCompute(grey(rgb), None)
        self.points = np.array([k.pt for k in kp], np.float64).reshape(-1, 2)
        self.descriptors = des if des is not None else np.zeros((0, 32), np.uint8)


def orb_hypothesis(frame: OrbFrame, kf: OrbFrame, kf_depth: np.ndarray, kf_weight: np.ndarray, kf_c2w: np.ndarray,
                   K: np.ndarray, *, keyframe: int, threshold_px: float, min_inliers: int) -> Hypothesis | None:
    """The frame's pose from ORB matches to keyframe ``kf`` whose keypoints have a pseudo-depth
    of weight >= frontend.DEPTH_MIN_WEIGHT, by RANSAC PnP then Levenberg-Marquardt on the inliers
    (None: fewer than ``min_inliers`` inliers)."""
    if len(kf.points) < min_inliers or len(frame.points) < min_inliers:
        return None
    h, w = kf_depth.shape
    uv = np.rint(kf.points).astype(int)
    uu, vv = np.clip(uv[:, 0], 0, w - 1), np.clip(uv[:, 1], 0, h - 1)
    has = (kf_depth[vv, uu] > 0) & (kf_weight[vv, uu] >= frontend.DEPTH_MIN_WEIGHT)
    if int(has.sum()) < min_inliers:
        return None
    idx = np.flatnonzero(has)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(kf.descriptors[idx], frame.descriptors, k=2)
    pairs = [(idx[m[0].queryIdx], m[0].trainIdx) for m in matches
             if len(m) == 2 and m[0].distance < ORB_RATIO * m[1].distance]
    if len(pairs) < min_inliers:
        return None
    qi, ti = (np.array(x) for x in zip(*pairs))
    z = kf_depth[vv[qi], uu[qi]].astype(np.float64)
    p = kf.points[qi]
    Xc = np.stack([(p[:, 0] - K[0, 2]) / K[0, 0] * z, (p[:, 1] - K[1, 2]) / K[1, 1] * z, z], -1)
    Xw = Xc @ kf_c2w[:3, :3].T + kf_c2w[:3, 3]
    x = frame.points[ti]
    cv2.setRNGSeed(RANSAC_SEED)
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(Xw, x, K, None, iterationsCount=ORB_RANSAC_ITERS,
                                                 reprojectionError=float(threshold_px),
                                                 confidence=ORB_RANSAC_CONFIDENCE, flags=cv2.SOLVEPNP_EPNP)
    except cv2.error:
        return None
    if not ok or inl is None or len(inl) < min_inliers:
        return None
    sel = inl[:, 0]
    rvec, tvec = cv2.solvePnPRefineLM(Xw[sel], x[sel], K, None, rvec, tvec)
    T = _pose(rvec, tvec)
    if not np.all(np.isfinite(T)):
        return None
    return Hypothesis(T, keyframe, "orb", int(len(sel)))


def flow_hypothesis(kf_rgb: np.ndarray, rgb: np.ndarray, kf_depth: np.ndarray, kf_weight: np.ndarray,
                    kf_c2w: np.ndarray, K: np.ndarray, *, keyframe: int, preset: str, dis=None) -> Hypothesis | None:
    """The frame's pose from DIS flow keyframe -> frame and the keyframe's pseudo-depth (the
    front end's PnP, from the keyframe's pose: a small baseline). None: PnP failed."""
    fl = flowmod.flow_with_check(kf_rgb, rgb, preset=preset, dis=dis)
    cv2.setRNGSeed(RANSAC_SEED)
    guess = frontend.pnp_guess(kf_depth, kf_weight, fl, K, np.eye(4))
    if not guess.ok:
        return None
    return Hypothesis(guess.T_rt @ np.linalg.inv(kf_c2w), keyframe, "flow", guess.inliers)


def refine_against_map(render: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], rgb: np.ndarray,
                       w2c: np.ndarray, K: np.ndarray, *, preset: str, dis=None, min_cover: float,
                       min_inliers: int, min_zncc: float) -> Verdict:
    """A pose judged against the map. ``render(w2c) -> (depth (H, W), colour (H, W, 3) uint8)``
    at the frame's size. DIS flow from the render at ``w2c`` to the frame and PnP on the render's
    depth give the refined pose; the map is rendered there again for the ZNCC. Accepted when
    the map covers >= ``min_cover`` of the frame, the PnP has >= ``min_inliers`` inliers and the
    ZNCC >= ``min_zncc``."""
    d0, c0 = render(w2c)
    cover0 = float((d0 > 0).mean())
    if cover0 < min_cover:
        return Verdict(w2c, 0, cover0, 0.0, False)
    fl = flowmod.flow_with_check(c0, rgb, preset=preset, dis=dis)
    weight = np.where(d0 > 0, frontend.DEPTH_CARRY_CAP, 0.0).astype(np.float32)
    cv2.setRNGSeed(RANSAC_SEED)
    guess = frontend.pnp_guess(d0, weight, fl, K, np.eye(4))
    if not guess.ok:
        cover, score = photometric_check(rgb, d0, c0)
        return Verdict(w2c, guess.inliers, cover, score, False)
    w2c_r = guess.T_rt @ w2c
    d1, c1 = render(w2c_r)
    cover, score = photometric_check(rgb, d1, c1)
    ok = cover >= min_cover and guess.inliers >= min_inliers and score >= min_zncc
    return Verdict(w2c_r, guess.inliers, cover, score, ok, agreeing_depth(d1, c1, rgb, preset=preset, dis=dis) if ok else d1)


def agreeing_depth(depth: np.ndarray, colour: np.ndarray, rgb: np.ndarray, *, preset: str, dis=None) -> np.ndarray:
    """The map's depth at a pose where its render agrees with the frame: the flow from the
    render to the frame passes its forward-backward check and moves less than AGREE_PX (x the
    width / 320). Seen from far off the views it was built from, a monocular map is smeared
    (TUM teddy 27 degrees off: the bear stretched across the frame); its depth there is wrong,
    and a keyframe resuming the tracking on it shrank the trajectory after it by 40 %."""
    fl = flowmod.flow_with_check(colour, rgb, preset=preset, dis=dis)
    px = AGREE_PX * depth.shape[1] / 320.0
    still = np.sum(np.square(fl.flow), axis=-1) < px * px
    return np.where(fl.valid & still & (depth > 0), depth, 0.0).astype(np.float32)


def check_settings(r: dict) -> None:
    """Absurd reloc.* values -> InputError naming the key."""
    def need(ok, key, what):
        if not ok:
            raise InputError(f"config reloc.{key} = {r[key]!r}: expected {what}")
    need(0 <= r["min_contrast"] <= 255, "min_contrast", "a grey level in [0, 255]")
    need(0 <= r["min_sharpness"] < 1, "min_sharpness", "a fraction in [0, 1)")
    need(-1 <= r["min_zncc"] <= 1, "min_zncc", "a correlation in [-1, 1]")
    need(0 <= r["min_cover"] <= 1, "min_cover", "a fraction in [0, 1]")
    need(0 <= r["candidates"] <= 64, "candidates", "an integer in 0..64")
    need(100 <= r["orb_features"] <= 20000, "orb_features", "an integer in 100..20000")
    need(6 <= r["orb_min_inliers"] <= 10000, "orb_min_inliers", "an integer >= 6")
    need(6 <= r["min_inliers"] <= 100000, "min_inliers", "an integer >= 6")
