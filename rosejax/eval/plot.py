"""Trajectory plots drawn with OpenCV (no matplotlib): a top-down view and x / y / z over time.

The estimate is drawn after the alignment that the ATE uses (every estimated pose mapped by the
same Sim(3) / SE(3)); GT is drawn whole. The top-down panel has equal axis scales (metres).
"""

from __future__ import annotations

import math
import os

import cv2
import numpy as np

from rosejax.errors import InputError

WHITE = (255, 255, 255)
GRID = (225, 225, 225)
AXIS = (90, 90, 90)
TEXT = (30, 30, 30)
GT_COLOR = (60, 60, 60)  # BGR dark grey
EST_COLOR = (20, 110, 240)  # BGR orange
FONT = cv2.FONT_HERSHEY_SIMPLEX
PLANES = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}
AXIS_NAMES = "xyz"
#: canvas height (px); the width is twice that (top-down square + time panels)
CANVAS_SIZE: int = 720
MARGIN: int = 60


def nice_ticks(lo: float, hi: float, n: int = 5) -> np.ndarray:
    """About ``n`` round tick values (1, 2, 5 x 10^k steps) inside [lo, hi]."""
    if not hi > lo:
        hi = lo + 1.0
    raw = (hi - lo) / max(n, 1)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1.0, 2.0, 5.0, 10.0) if m * mag >= raw)
    start = math.ceil(lo / step) * step
    return np.arange(start, hi + 1e-9 * step, step)


def _fmt(v: float) -> str:
    return f"{v:.3g}" if abs(v) >= 1e-9 else "0"


class _Panel:
    """A plotting rectangle mapping data (x, y) to pixels."""

    def __init__(self, img, x0, y0, w, h, xlim, ylim, equal=False):
        self.img, self.x0, self.y0, self.w, self.h = img, x0, y0, w, h
        (xa, xb), (ya, yb) = _pad(xlim), _pad(ylim)
        if equal:  # same metres per pixel on both axes
            sx, sy = (xb - xa) / w, (yb - ya) / h
            s = max(sx, sy)
            cx, cy = (xa + xb) / 2, (ya + yb) / 2
            xa, xb = cx - s * w / 2, cx + s * w / 2
            ya, yb = cy - s * h / 2, cy + s * h / 2
        self.xlim, self.ylim = (xa, xb), (ya, yb)

    def px(self, x, y) -> np.ndarray:
        """(N,) data -> (N, 2) int32 pixel coordinates."""
        (xa, xb), (ya, yb) = self.xlim, self.ylim
        u = self.x0 + (np.asarray(x) - xa) / (xb - xa) * self.w
        v = self.y0 + self.h - (np.asarray(y) - ya) / (yb - ya) * self.h
        return np.stack([u, v], axis=-1).round().astype(np.int32)

    def frame(self, xlabel: str, ylabel: str, title: str) -> None:
        img = self.img
        for t in nice_ticks(*self.xlim):
            (u, _), = self.px([t], [self.ylim[0]])
            cv2.line(img, (int(u), self.y0), (int(u), self.y0 + self.h), GRID, 1)
            cv2.putText(img, _fmt(t), (int(u) - 14, self.y0 + self.h + 18), FONT, 0.4, TEXT, 1,
                        cv2.LINE_AA)
        for t in nice_ticks(*self.ylim):
            (_, v), = self.px([self.xlim[0]], [t])
            cv2.line(img, (self.x0, int(v)), (self.x0 + self.w, int(v)), GRID, 1)
            cv2.putText(img, _fmt(t), (self.x0 - 48, int(v) + 4), FONT, 0.4, TEXT, 1, cv2.LINE_AA)
        cv2.rectangle(img, (self.x0, self.y0), (self.x0 + self.w, self.y0 + self.h), AXIS, 1)
        cv2.putText(img, xlabel, (self.x0 + self.w // 2 - 20, self.y0 + self.h + 38), FONT, 0.5,
                    TEXT, 1, cv2.LINE_AA)
        cv2.putText(img, ylabel, (self.x0 - 55, self.y0 - 8), FONT, 0.5, TEXT, 1, cv2.LINE_AA)
        cv2.putText(img, title, (self.x0 + 4, self.y0 - 8), FONT, 0.5, TEXT, 1, cv2.LINE_AA)

    def line(self, x, y, color, thickness=2) -> None:
        if len(x) == 0:
            return
        pts = self.px(x, y).reshape(-1, 1, 2)
        cv2.polylines(self.img, [pts], False, color, thickness, cv2.LINE_AA)
        if len(x) == 1:
            cv2.circle(self.img, tuple(int(v) for v in pts[0, 0]), 3, color, -1, cv2.LINE_AA)


def _pad(lim, frac=0.05):
    a, b = float(lim[0]), float(lim[1])
    if not b > a:
        a, b = a - 0.5, b + 0.5
    d = (b - a) * frac
    return a - d, b + d


def draw_trajectories(gt_t: np.ndarray, gt_xyz: np.ndarray, est_t: np.ndarray,
                      est_xyz: np.ndarray, *, plane: str = "xy", title: str = "") -> np.ndarray:
    """(H, W, 3) uint8 BGR image: top-down panel (``plane``) + x, y, z over time.
    gt_t (N,), gt_xyz (N, 3), est_t (M,), est_xyz (M, 3) (already aligned onto GT)."""
    if plane not in PLANES:
        raise InputError(f"plane: expected one of {', '.join(PLANES)}, got {plane!r}")
    h = CANVAS_SIZE
    img = np.full((h, 2 * h, 3), 255, np.uint8)
    a, b = PLANES[plane]
    both = np.concatenate([gt_xyz, est_xyz])
    side = h - 2 * MARGIN
    top = _Panel(img, MARGIN, MARGIN, side, side, (both[:, a].min(), both[:, a].max()),
                 (both[:, b].min(), both[:, b].max()), equal=True)
    top.frame(f"{AXIS_NAMES[a]} [m]", f"{AXIS_NAMES[b]} [m]", "top-down")
    top.line(gt_xyz[:, a], gt_xyz[:, b], GT_COLOR)
    top.line(est_xyz[:, a], est_xyz[:, b], EST_COLOR)

    t0 = float(min(gt_t.min(), est_t.min()))
    tl = (0.0, float(max(gt_t.max(), est_t.max())) - t0)
    x0 = h + MARGIN
    ph = (h - 2 * MARGIN - 2 * 30) // 3
    for k in range(3):
        y0 = MARGIN + k * (ph + 30)
        p = _Panel(img, x0, y0, h - MARGIN - 30, ph, tl, (both[:, k].min(), both[:, k].max()))
        p.frame("t [s]" if k == 2 else "", f"{AXIS_NAMES[k]} [m]", "")
        p.line(gt_t - t0, gt_xyz[:, k], GT_COLOR)
        p.line(est_t - t0, est_xyz[:, k], EST_COLOR)

    cv2.putText(img, "GT", (MARGIN + 10, h - 12), FONT, 0.55, GT_COLOR, 2, cv2.LINE_AA)
    cv2.putText(img, "estimate (aligned)", (MARGIN + 60, h - 12), FONT, 0.55, EST_COLOR, 2,
                cv2.LINE_AA)
    if title:
        cv2.putText(img, title, (MARGIN, 24), FONT, 0.55, TEXT, 1, cv2.LINE_AA)
    return img


def save_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write a BGR uint8 image as PNG (through a temporary file + os.replace)."""
    path = os.fspath(path)
    if not path.lower().endswith(".png"):
        raise InputError(f"{path}: expected a .png output path")
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise InputError(f"{path}: PNG encoding failed")
    folder = os.path.dirname(path) or "."
    if not os.path.isdir(folder):
        raise InputError(f"{path}: folder {folder} does not exist")
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "wb") as fh:
        fh.write(buf.tobytes())
    os.replace(tmp, path)
