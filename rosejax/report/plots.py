"""The report's pictures, as PNG / GIF bytes: matplotlib (Agg) for plots, numpy + OpenCV for
image mosaics. Pure functions of arrays; nothing here reads files."""

from __future__ import annotations

import io

import cv2
import matplotlib

matplotlib.use("Agg")  # no display: the report is written on servers and in CI
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

AXES = "xyz"
EST_COLOR, GT_COLOR, KF_COLOR = "#d62728", "#1f77b4", "#2ca02c"
#: mask tint (RGB) and its weight over the frame
MASK_RGB, MASK_ALPHA = np.array([255, 40, 40]), 0.55
DPI = 110


def figure_png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def image_png(rgb: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB -> PNG bytes."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


def image_jpg(rgb: np.ndarray, quality: int = 85) -> bytes:
    """(H, W, 3) uint8 RGB -> JPEG bytes (photo mosaics: a tenth of their PNG size)."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def top_view_axes(xyz: np.ndarray) -> tuple[int, int]:
    """The two world axes the camera moves most along (a 'top view' without knowing gravity:
    OpenCV-frame runs have y down, TUM ground truth has z up)."""
    ext = np.ptp(xyz, axis=0) if len(xyz) else np.ones(3)
    a, b = sorted(np.argsort(ext)[-2:])
    return int(a), int(b)


def trajectory_top_png(est: np.ndarray, gt: np.ndarray | None, kf: np.ndarray, title: str) -> bytes:
    """est: (N, 3) positions, gt: (K, 3) or None (same frame as est), kf: (M,) rows of est."""
    a, b = top_view_axes(gt if gt is not None else est)
    fig, ax = plt.subplots(figsize=(5.6, 4.6))
    if gt is not None:
        ax.plot(gt[:, a], gt[:, b], "-", color=GT_COLOR, lw=2, label="ground truth")
    ax.plot(est[:, a], est[:, b], "-", color=EST_COLOR, lw=1.5, label="estimate")
    if len(kf):
        ax.plot(est[kf, a], est[kf, b], "o", ms=4, color=KF_COLOR, label="keyframes")
    ax.plot(est[:1, a], est[:1, b], "k^", ms=7, label="start")
    ax.set_xlabel(f"{AXES[a]} [m]")
    ax.set_ylabel(f"{AXES[b]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    ax.set_title(title, fontsize=10)
    return figure_png(fig)


def trajectory_axes_png(t: np.ndarray, est: np.ndarray, gt_t: np.ndarray | None, gt: np.ndarray | None) -> bytes:
    """x, y, z over time. t: (N,) s, est: (N, 3); gt_t: (K,), gt: (K, 3)."""
    fig, axs = plt.subplots(3, 1, figsize=(7.2, 5.4), sharex=True)
    t0 = t[0] if len(t) else 0.0
    for k, ax in enumerate(axs):
        if gt is not None:
            ax.plot(gt_t - t0, gt[:, k], "-", color=GT_COLOR, lw=2, label="ground truth")
        ax.plot(t - t0, est[:, k], "-", color=EST_COLOR, lw=1.3, label="estimate")
        ax.set_ylabel(f"{AXES[k]} [m]")
        ax.grid(alpha=0.3)
    axs[0].legend(fontsize=8, loc="best")
    axs[-1].set_xlabel("time [s]")
    return figure_png(fig)


def ate_png(t: np.ndarray, errors_cm: np.ndarray, kf_t: np.ndarray) -> bytes:
    """ATE per frame. t: (K,) s of the associated pairs, errors_cm: (K,), kf_t: keyframe times."""
    fig, ax = plt.subplots(figsize=(7.2, 2.6))
    t0 = t[0] if len(t) else 0.0
    ax.plot(t - t0, errors_cm, "-", color=EST_COLOR, lw=1.3)
    rmse = float(np.sqrt(np.mean(errors_cm ** 2))) if len(errors_cm) else float("nan")
    ax.axhline(rmse, color="k", ls="--", lw=1, label=f"RMSE {rmse:.3f} cm")
    for tk in kf_t:
        ax.axvline(tk - t0, color=KF_COLOR, lw=0.6, alpha=0.5)
    ax.set_xlabel("time [s]  (green: keyframes)")
    ax.set_ylabel("ATE [cm]")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    return figure_png(fig)


def timings_png(timings: dict[str, float]) -> bytes:
    """Horizontal bars, seconds per stage (``total`` is the title, not a bar)."""
    stages = sorted(((k, float(v)) for k, v in timings.items() if k != "total"), key=lambda kv: kv[1])
    fig, ax = plt.subplots(figsize=(7.2, 0.9 + 0.32 * max(len(stages), 1)))
    names, secs = [k for k, _ in stages], [v for _, v in stages]
    bars = ax.barh(names, secs, color="#4c72b0")
    for bar, s in zip(bars, secs):
        ax.text(bar.get_width(), bar.get_y() + bar.get_height() / 2, f" {s:.1f} s", va="center", fontsize=8)
    total = timings.get("total")
    ax.set_title(f"time per stage (total {float(total):.1f} s)" if total is not None else "time per stage", fontsize=10)
    ax.set_xlabel("seconds")
    ax.margins(x=0.15)
    ax.grid(axis="x", alpha=0.3)
    return figure_png(fig)


def mask_dynamic_png(t: np.ndarray, dynamic: np.ndarray) -> bytes:
    """Fraction of each frame that is masked. t: (N,), dynamic: (N,) in [0, 1]."""
    fig, ax = plt.subplots(figsize=(7.2, 2.2))
    t0 = t[0] if len(t) else 0.0
    ax.fill_between(t - t0, 100 * dynamic, color="#dd8452", alpha=0.7)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("masked [%]")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    return figure_png(fig)


# --- image mosaics ---------------------------------------------------------------------------


def overlay_mask(rgb: np.ndarray | None, mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) frame (None: grey) and (h, w) bool mask -> (size[1], size[0], 3) uint8, mask tinted."""
    w, h = size
    base = np.full((h, w, 3), 90, np.uint8) if rgb is None else cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
    m = cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
    out = base.astype(np.float64)
    out[m] = (1 - MASK_ALPHA) * out[m] + MASK_ALPHA * MASK_RGB
    # the outline keeps the mask's edge readable over red-ish scenes
    edge = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)).astype(bool)
    out[edge] = (255, 255, 0)
    return out.astype(np.uint8)


def label(img: np.ndarray, text: str) -> np.ndarray:
    """``img`` with ``text`` on a dark band at the top-left."""
    out = img.copy()
    scale = max(0.35, img.shape[1] / 640)
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(out, (0, 0), (tw + 6, th + 8), (0, 0, 0), -1)
    cv2.putText(out, text, (3, th + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def tile_size(native: tuple[int, int], width: int) -> tuple[int, int]:
    w, h = native
    return width, max(1, int(round(h * width / w)))


def grid(rows: list[list[np.ndarray]], gap: int = 3) -> np.ndarray:
    """Same-size (h, w, 3) tiles -> one mosaic with ``gap`` white pixels between tiles."""
    h, w = rows[0][0].shape[:2]
    ncol = max(len(r) for r in rows)
    out = np.full((len(rows) * (h + gap) - gap, ncol * (w + gap) - gap, 3), 255, np.uint8)
    for i, r in enumerate(rows):
        for j, tile in enumerate(r):
            out[i * (h + gap):i * (h + gap) + h, j * (w + gap):j * (w + gap) + w] = tile
    return out


def mask_strip(tiles: list[np.ndarray], per_row: int = 6) -> np.ndarray:
    rows = [tiles[i:i + per_row] for i in range(0, len(tiles), per_row)]
    blank = np.full_like(tiles[0], 255)
    return grid([r + [blank] * (per_row - len(r)) for r in rows])


def animation_gif(frames: list[np.ndarray], fps: float = 6.0) -> tuple[bytes, str]:
    """(H, W, 3) uint8 frames -> (bytes, mime) of a looping GIF (imageio, else PIL)."""
    try:
        import imageio.v3 as iio

        return iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=1000 / fps, loop=0), "image/gif"
    except ImportError:
        from PIL import Image

        buf = io.BytesIO()
        pics = [Image.fromarray(f) for f in frames]
        pics[0].save(buf, format="GIF", save_all=True, append_images=pics[1:], duration=int(1000 / fps), loop=0)
        return buf.getvalue(), "image/gif"
