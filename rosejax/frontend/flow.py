"""Dense optical flow (OpenCV DIS) with a forward-backward consistency check.

Host-side numpy on purpose: DIS is OpenCV C++ code, which JAX cannot trace, and its output is an
*input* of the jitted SLAM step (flows to the chosen keyframes are computed in the host loop, see
DESIGN.md). Everything downstream of the flow field (Sampson maps, warps, triangulation) is JAX.

Conventions
-----------
``flow[v, u] = (du, dv)``: the pixel whose centre is at image coordinates ``(u, v)`` in the first
image moves to ``(u + du, v + dv)`` in the second. Images are RGB uint8 ``(H, W, 3)`` or grey
uint8 ``(H, W)``.

Forward-backward check: for every pixel p, ``fb_error(p) = |f_fw(p) + f_bw(p + f_fw(p))|``
(pixels), with ``f_bw`` sampled bilinearly at the forward target. A pixel is *valid* when its
forward target lies inside the second image and ``fb_error < fb_threshold``. Its *confidence* is
``exp(-(fb_error / fb_threshold)^2)`` on valid pixels and 0 elsewhere, a smooth weight that the
triangulation and the mapping losses can multiply with other cues.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from rosejax.errors import InputError
from rosejax.geometry.warp import inside_image

#: DIS presets by name; MEDIUM is the accuracy/speed point measured in MODELS.md (0.17 px, ~39 ms
#: at 640x480 on 2 cores), FAST/ULTRAFAST trade accuracy for 3-6x speed
PRESETS: dict[str, int] = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}
DEFAULT_PRESET: str = "medium"
#: forward-backward error (px) below which a flow vector counts as consistent; ~1 px keeps the
#: textured static background and drops occlusion boundaries and untextured drift
FB_THRESHOLD_PX: float = 1.0


@dataclass(frozen=True)
class FlowResult:
    """Flow from image 0 to image 1 with its forward-backward check (all at image size H x W)."""

    flow: np.ndarray  # (H, W, 2) float32, forward flow 0 -> 1, (du, dv)
    flow_bw: np.ndarray  # (H, W, 2) float32, backward flow 1 -> 0
    fb_error: np.ndarray  # (H, W) float32 px, inf where the forward target leaves image 1
    valid: np.ndarray  # (H, W) bool, target inside image 1 and fb_error < threshold
    confidence: np.ndarray  # (H, W) float32 in [0, 1]


def to_gray(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) RGB or (H, W) grey uint8 -> (H, W) grey uint8 (DIS works on one channel)."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise InputError(f"image: expected uint8, got {image.dtype}")
    if image.ndim == 2:
        return np.ascontiguousarray(image)  # DIS asserts continuous buffers (crops are views)
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    raise InputError(f"image: expected shape (H, W, 3) or (H, W), got {image.shape}")


def make_dis(preset: str = DEFAULT_PRESET) -> cv2.DISOpticalFlow:
    """A DIS flow object for ``preset`` ('ultrafast' | 'fast' | 'medium')."""
    if preset not in PRESETS:
        raise InputError(f"preset: expected one of {', '.join(PRESETS)}, got {preset!r}")
    return cv2.DISOpticalFlow_create(PRESETS[preset])


def dense_flow(image0: np.ndarray, image1: np.ndarray, preset: str = DEFAULT_PRESET,
               dis: cv2.DISOpticalFlow | None = None) -> np.ndarray:
    """Dense flow 0 -> 1, (H, W, 2) float32 (du, dv). ``dis`` reuses a DIS object (saves setup)."""
    g0, g1 = to_gray(image0), to_gray(image1)
    if g0.shape != g1.shape:
        raise InputError(f"images: expected equal sizes, got {g0.shape} and {g1.shape}")
    dis = make_dis(preset) if dis is None else dis
    return dis.calc(g0, g1, None).astype(np.float32)


@functools.lru_cache(maxsize=8)
def _grid(height: int, width: int) -> np.ndarray:
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    g = np.stack([u, v], axis=-1)
    g.flags.writeable = False
    return g


def pixel_grid(height: int, width: int) -> np.ndarray:
    """(H, W, 2) float32 pixel-centre coordinates (u, v) = (column, row); read-only, cached (the
    masks and the frontend ask for it several times per frame)."""
    return _grid(int(height), int(width))


def sample_bilinear(field: np.ndarray, coords: np.ndarray) -> np.ndarray:
    """Sample an (H, W, C) field at (..., 2) (u, v) coordinates, bilinear, border-replicated."""
    return cv2.remap(field, coords[..., 0].astype(np.float32), coords[..., 1].astype(np.float32),
                     interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def fb_error(flow_fw: np.ndarray, flow_bw: np.ndarray) -> np.ndarray:
    """(H, W, 2) forward and backward flows -> (H, W) float32 |f_fw(p) + f_bw(p + f_fw(p))| px.

    Pixels whose forward target falls outside the image (where f_bw is undefined) get inf.
    """
    h, w = flow_fw.shape[:2]
    target = pixel_grid(h, w) + flow_fw  # (H, W, 2)
    back = sample_bilinear(flow_bw, target) + flow_fw  # (H, W, 2)
    # numpy, not cv2.magnitude: OpenCV's IPP kernel rounds the last bit by the arrays' memory
    # alignment, i.e. by the heap's state, and runs then diverged through the flow confidence
    err = np.sqrt(np.square(back[..., 0]) + np.square(back[..., 1]))
    return np.where(inside_image(target, (w, h)), err, np.float32(np.inf))


def fb_confidence(err: np.ndarray, threshold: float = FB_THRESHOLD_PX
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) fb error -> (valid (H, W) bool, confidence (H, W) float32 in [0, 1])."""
    valid = err < threshold
    conf = np.where(valid, np.exp(-np.square(np.where(valid, err, 0.0) / threshold)), 0.0)
    return valid, conf.astype(np.float32)


def flow_with_check(image0: np.ndarray, image1: np.ndarray, preset: str = DEFAULT_PRESET,
                    fb_threshold: float = FB_THRESHOLD_PX,
                    dis: cv2.DISOpticalFlow | None = None) -> FlowResult:
    """Forward and backward DIS flow between two images plus the consistency check."""
    if not fb_threshold > 0:
        raise InputError(f"fb_threshold: expected a positive number of pixels, "
                         f"got {fb_threshold!r}")
    dis = make_dis(preset) if dis is None else dis
    fw = dense_flow(image0, image1, dis=dis)
    bw = dense_flow(image1, image0, dis=dis)
    err = fb_error(fw, bw)
    valid, conf = fb_confidence(err, fb_threshold)
    return FlowResult(fw, bw, err, valid, conf)


def compose_flows(flow_ab: np.ndarray, flow_bc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flows a -> b and b -> c (H, W, 2) -> (flow a -> c (H, W, 2) float32, inside (H, W) bool).

    ``f_ac(p) = f_ab(p) + f_bc(p + f_ab(p))``, f_bc sampled bilinearly; ``inside``: p's target in
    b lies inside b (elsewhere f_bc is undefined and the result is meaningless).
    """
    h, w = flow_ab.shape[:2]
    target = pixel_grid(h, w) + flow_ab
    return ((flow_ab + sample_bilinear(np.asarray(flow_bc, np.float32), target)).astype(np.float32),
            inside_image(target, (w, h)))


def compose_flows_reference(flow_ab: np.ndarray, flow_bc: np.ndarray) -> np.ndarray:
    """Slow per-pixel reference of :func:`compose_flows`'s flow (bilinear, border-replicated)."""
    h, w = flow_ab.shape[:2]
    out = np.zeros((h, w, 2), np.float64)
    for v in range(h):
        for u in range(w):
            x = min(max(u + float(flow_ab[v, u, 0]), 0.0), w - 1.0)
            y = min(max(v + float(flow_ab[v, u, 1]), 0.0), h - 1.0)
            x0, y0 = min(int(np.floor(x)), w - 2), min(int(np.floor(y)), h - 2)
            ax, ay = x - x0, y - y0
            s = ((1 - ax) * (1 - ay) * flow_bc[y0, x0] + ax * (1 - ay) * flow_bc[y0, x0 + 1]
                 + (1 - ax) * ay * flow_bc[y0 + 1, x0] + ax * ay * flow_bc[y0 + 1, x0 + 1])
            out[v, u] = flow_ab[v, u] + s
    return out


def chain_flows(step: FlowResult, earlier: FlowResult, fb_threshold: float = FB_THRESHOLD_PX) -> FlowResult:
    """The flow a -> c (with its forward-backward check) chained from ``step`` a -> b and
    ``earlier`` b -> c.

    Why: a direct flow over several frames aliases on periodic texture that moves about a period
    between its ends (measured on the synthetic `moved` preset, seed 4: a ~5 px plaid moving
    ~4 px/frame, DIS medium off by a median 15 px three frames back, against 0.3 px chained from
    frame-to-frame flows). The forward flows and the backward flows are composed separately, so
    the check of the chained pair fails where either link failed (an occlusion in between).
    """
    fw, inside_fw = compose_flows(step.flow, earlier.flow)
    bw, inside_bw = compose_flows(earlier.flow_bw, step.flow_bw)
    h, w = fw.shape[:2]
    # the backward chain's own broken links are the backward flow's, seen at the forward target
    broken_bw = sample_bilinear((~inside_bw).astype(np.float32)[..., None], pixel_grid(h, w) + fw) > 0
    err = np.where(inside_fw & ~broken_bw.reshape(h, w), fb_error(fw, bw), np.float32(np.inf))
    valid, conf = fb_confidence(err, fb_threshold)
    return FlowResult(fw, bw, err.astype(np.float32), valid, conf)
