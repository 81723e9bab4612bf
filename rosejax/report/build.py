"""The report's sections: each a pure function of a :class:`RunDir` returning an HTML fragment
(images inlined as data URIs), and :func:`build_html` that assembles the page."""

from __future__ import annotations

import base64
import html
from pathlib import Path

import cv2
import numpy as np

from rosejax.report import plots
from rosejax.report.rundir import RunDir

#: frames in the mask strip / keyframes in the keyframe table (evenly chosen beyond that)
STRIP_FRAMES = 12
KEYFRAME_ROWS = 10
#: the GIF's frames and width: a GIF of photos costs ~40 KB per 240 px frame
ANIMATION_FRAMES = 36
TILE_WIDTH = 240
ANIMATION_WIDTH = 240
#: timing keys are seconds; these log-line words are about the intrinsics
INTRINSICS_WORDS = ("calibrat", "focal", "intrinsic")
FOCAL_SOURCES = {"calibration": "given: the sequence's calibration file (or data.calibration)",
                 "self-calibrated": "self-calibrated from the video (focal length; principal point at the "
                                    "image centre), then refined by the bundle adjustment where enabled"}


def data_uri(data: bytes, mime: str = "image/png") -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def img_tag(data: bytes, alt: str, mime: str = "image/png", cls: str = "plot") -> str:
    return f'<img class="{cls}" alt="{html.escape(alt)}" src="{data_uri(data, mime)}">'


def esc(x) -> str:
    return html.escape(str(x))


def table(rows: list[tuple[str, str]]) -> str:
    body = "".join(f"<tr><th>{esc(k)}</th><td>{esc(v)}</td></tr>" for k, v in rows)
    return f'<table class="kv">{body}</table>'


def evenly(items: list, n: int) -> list:
    """At most ``n`` of ``items``, evenly spaced, first and last included."""
    if len(items) <= n:
        return list(items)
    return [items[i] for i in np.unique(np.linspace(0, len(items) - 1, n).round().astype(int))]


def read_rgb(path: Path | None) -> np.ndarray | None:
    if path is None:
        return None
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return None if img is None else img[..., ::-1]


def read_mask(path: Path | None) -> np.ndarray | None:
    if path is None:
        return None
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    return None if img is None else img > 127


# --- sections --------------------------------------------------------------------------------


def summary_section(run: RunDir) -> str:
    m = run.metrics
    n, tracked = m.get("frames", len(run.frames)), m.get("frames_tracked", sum(r.tracked for r in run.frames))
    rows = [("sequence", run.source.get("path", run.name)), ("mode", m.get("mode", "?")),
            ("frames tracked", f"{tracked} / {n}"), ("keyframes", m.get("keyframes", len(run.keyframes))),
            ("Gaussians", m.get("gaussians", "?")), ("tracking failures", m.get("tracking_failures", 0)),
            ("seconds per frame", m.get("seconds_per_frame", "?")), ("warnings", len(run.warnings))]
    if "ate_sim3_cm" in m:
        rows.insert(3, ("ATE (Sim(3), RMSE)", f"{m['ate_sim3_cm']} cm over {m.get('ate_pairs', '?')} frames"))
    if "mask_mean_iou" in m:
        rows.append(("mask IoU / precision / recall",
                     f"{m['mask_mean_iou']} / {m.get('mask_mean_precision', '?')} / {m.get('mask_mean_recall', '?')}"))
    ok = tracked == n and not m.get("tracking_failures") and not run.warnings
    verdict = ("every frame tracked, no warnings" if ok else
               f"{n - tracked} frame(s) untracked, {m.get('tracking_failures', 0)} tracking failure(s), "
               f"{len(run.warnings)} warning(s): see below")
    cls = "ok" if ok else "warn"
    return f'<section id="summary"><h2>Summary</h2><p class="{cls}">{esc(verdict)}</p>{table(rows)}</section>'


def gt_alignment(run: RunDir):
    """(AteResult, est positions aligned onto the GT (N, 3)) or None without ground truth."""
    if run.groundtruth is None:
        return None
    from rosejax.eval import compute_ate
    from rosejax.eval.ate import apply_sim3

    r = compute_ate(run.groundtruth, run.trajectory, align="sim3")
    return r, apply_sim3(run.trajectory.positions, r.rotation, r.translation, r.scale)


def trajectory_section(run: RunDir) -> str:
    traj = run.trajectory
    kf = np.array([k.index for k in run.keyframes if 0 <= k.index < len(traj)], int)
    kf_t = traj.timestamps[kf] if len(kf) else np.zeros(0)
    aligned = gt_alignment(run)
    parts = ['<section id="trajectory"><h2>Trajectory</h2>']
    if aligned is None:
        note = ("no ground truth in the run folder" if "ate_sim3_cm" not in run.metrics else
                f"the run measured ATE {run.metrics['ate_sim3_cm']} cm, but groundtruth.txt is not in the folder")
        parts.append(f"<p>Estimated camera centres (camera-to-world, the run's own frame and scale); {esc(note)}.</p>")
        est, gt, gt_t = traj.positions, None, None
        title = "top view (estimate)"
    else:
        r, est = aligned
        gt, gt_t = run.groundtruth.positions, run.groundtruth.timestamps
        parts.append(f"<p>The estimate aligned onto the ground truth by Sim(3) (scale {r.scale:.4g}); "
                     f"ATE RMSE {r.rmse_m * 100:.3f} cm over {r.n_pairs} frames, max {r.errors_m.max() * 100:.3f} cm.</p>")
        title = "top view (ground-truth frame, metres)"
    parts.append('<div class="row">' + img_tag(plots.trajectory_top_png(est, gt, kf, title), "trajectory top view")
                 + img_tag(plots.trajectory_axes_png(traj.timestamps, est, gt_t, gt), "trajectory per axis") + "</div>")
    if aligned is not None:
        r = aligned[0]
        parts.append("<h3>ATE per frame</h3>" + img_tag(
            plots.ate_png(traj.timestamps[r.est_index], r.errors_m * 100, kf_t), "ATE per frame"))
    return "".join(parts) + "</section>"


def intrinsics_section(run: RunDir) -> str:
    c = run.calibration
    src = run.metrics.get("focal_source", "unknown")
    rows = [("fx, fy", f"{c.fx:.3f}, {c.fy:.3f} px"), ("cx, cy", f"{c.cx:.3f}, {c.cy:.3f} px (pixel centres at integers)"),
            ("image size", f"{c.width} x {c.height} (the input resolution)"),
            ("source", FOCAL_SOURCES.get(src, src))]
    if c.has_distortion:
        rows.append(("distortion k1 k2 p1 p2 k3", " ".join(f"{v:g}" for v in c.dist)))
    lines = [ln for ln in run.log_lines if any(w in ln.lower() for w in INTRINSICS_WORDS) and not ln.startswith("mask ")]
    log = f"<pre>{esc(chr(10).join(lines))}</pre>" if lines else ""
    return f'<section id="intrinsics"><h2>Intrinsics</h2>{table(rows)}{log}</section>'


def mask_tiles(run: RunDir, rows, width: int) -> list[np.ndarray]:
    """Masks tinted over the preview input (grey where the input was not kept), labelled."""
    size = plots.tile_size(run.calibration.size, width)
    tiles = []
    for r in rows:
        m = read_mask(run.mask_path(r.stem))
        if m is None:
            continue
        tile = plots.overlay_mask(read_rgb(run.preview_path("input", r.stem)), m, size)
        tiles.append(plots.label(tile, f"frame {r.index}  {100 * m.mean():.1f}%"))
    return tiles


def mask_overview(run: RunDir) -> np.ndarray | None:
    """STRIP_FRAMES masks spread over the run, over the input frames the run kept (others where
    it kept none: grey), as one mosaic (RUN/masks_overlay.jpg and the report's strip); None
    without masks."""
    with_mask = [r for r in run.frames if run.mask_path(r.stem) is not None]
    if not with_mask:
        return None
    previewed = [r for r in with_mask if run.preview_path("input", r.stem) is not None] or with_mask
    return plots.mask_strip(mask_tiles(run, evenly(previewed, STRIP_FRAMES), TILE_WIDTH))


def masks_section(run: RunDir) -> str:
    with_mask = [r for r in run.frames if run.mask_path(r.stem) is not None]
    if not with_mask:
        return '<section id="masks"><h2>Motion masks</h2><p>No masks/ folder in the run.</p></section>'
    parts = ['<section id="masks"><h2>Motion masks</h2>',
             "<p>Final motion masks (red, yellow outline) over the input frames; grey where the run kept no "
             "input picture. Label: frame index and the fraction of the frame that is masked.</p>"]
    parts.append(img_tag(plots.image_jpg(mask_overview(run)), "mask strip", "image/jpeg", cls="mosaic"))
    previewed = [r for r in with_mask if run.preview_path("input", r.stem) is not None] or with_mask
    anim = mask_tiles(run, evenly(previewed, ANIMATION_FRAMES), ANIMATION_WIDTH)
    if len(anim) > 1:
        gif, mime = plots.animation_gif(anim)
        parts.append(f"<h3>Animation ({len(anim)} frames)</h3>" + img_tag(gif, "mask animation", mime, cls="anim"))
    dyn = np.array([read_mask(run.mask_path(r.stem)).mean() for r in with_mask])
    parts.append("<h3>Masked fraction per frame</h3>" + img_tag(
        plots.mask_dynamic_png(np.array([r.timestamp for r in with_mask]), dyn), "masked fraction per frame"))
    return "".join(parts) + "</section>"


def keyframe_row(run: RunDir, stem: str, index: int, size: tuple[int, int]) -> list[np.ndarray] | None:
    """input | render | depth | semantic PCA | mask, the pictures the run kept for one keyframe."""
    named = [("input", read_rgb(run.preview_path("input", stem))), ("render", read_rgb(run.preview_path("render", stem))),
             ("rendered depth", read_rgb(run.preview_path("depth", stem))),
             ("semantic PCA", read_rgb(run.file("semantics", f"{stem}.png") if run.file("semantics", f"{stem}.png").is_file()
                                       else None))]
    m = read_mask(run.mask_path(stem))
    if m is not None:
        named.append(("mask", plots.overlay_mask(named[0][1], m, size)))
    tiles = [plots.label(cv2.resize(img, size, interpolation=cv2.INTER_AREA), f"{name} (kf {index})")
             for name, img in named if img is not None]
    return tiles if tiles else None


def keyframes_section(run: RunDir) -> str:
    size = plots.tile_size(run.calibration.size, TILE_WIDTH)
    rows = [t for t in (keyframe_row(run, k.stem, k.index, size) for k in evenly(run.keyframes, KEYFRAME_ROWS)) if t]
    head = '<section id="keyframes"><h2>Keyframes: inputs, renders, semantics</h2>'
    if not rows:
        return head + "<p>The run folder holds no keyframe pictures (preview/, semantics/).</p></section>"
    note = (f"<p>{len(rows)} of {len(run.keyframes)} keyframes: the input frame, the final map rendered at the "
            "keyframe's pose (colour, inverse depth), the PCA picture of the rendered semantic features, the mask.</p>")
    blank = np.full_like(rows[0][0], 255)
    width = max(len(r) for r in rows)
    mosaic = plots.grid([r + [blank] * (width - len(r)) for r in rows])
    return head + note + img_tag(plots.image_jpg(mosaic), "keyframe inputs and renders", "image/jpeg", cls="mosaic") + "</section>"


def timings_section(run: RunDir) -> str:
    t = run.metrics.get("timings") or {}
    if not t:
        return '<section id="timings"><h2>Time per stage</h2><p>metrics.json has no timings.</p></section>'
    extra = [(k, run.metrics[k]) for k in ("seconds_total", "seconds_per_frame", "mask_ms_median") if k in run.metrics]
    return ('<section id="timings"><h2>Time per stage</h2>' + img_tag(plots.timings_png(t), "time per stage")
            + table(extra) + "</section>")


def warnings_section(run: RunDir) -> str:
    w = run.warnings
    body = "<p>None.</p>" if not w else "<ul>" + "".join(f"<li><code>{esc(x)}</code></li>" for x in w) + "</ul>"
    return f'<section id="warnings"><h2>Warnings ({len(w)})</h2>{body}</section>'


def config_section(run: RunDir) -> str:
    cfg = run.config_text or "(no config.yaml in the run folder)"
    log = "\n".join(ln for ln in run.log_lines if not ln.startswith("mask "))
    return (f'<section id="config"><h2>Resolved configuration</h2><details open><summary>config.yaml</summary>'
            f"<pre>{esc(cfg)}</pre></details><details><summary>log.txt (without the per-frame mask lines)</summary>"
            f"<pre>{esc(log)}</pre></details></section>")


SECTIONS = (summary_section, trajectory_section, intrinsics_section, masks_section, keyframes_section,
            timings_section, warnings_section, config_section)

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0 auto;max-width:1200px;padding:16px 24px;
color:#222;background:#fafafa}
h1{font-size:1.5em;margin:.2em 0}h2{border-bottom:2px solid #ddd;padding-bottom:4px;margin-top:1.6em}
section{background:#fff;border:1px solid #e4e4e4;border-radius:6px;padding:8px 16px 14px;margin:12px 0}
table.kv{border-collapse:collapse;margin:8px 0}table.kv th{text-align:left;padding:3px 14px 3px 0;color:#555;
font-weight:600;vertical-align:top}table.kv td{padding:3px 0}
img.plot{max-width:100%;margin:4px 8px 4px 0}img.mosaic,img.anim{max-width:100%;display:block;margin:6px 0}
.row{display:flex;flex-wrap:wrap;align-items:flex-start}.row img.plot{max-width:49%;height:auto}
pre{background:#f4f4f4;padding:8px;overflow:auto;max-height:420px;font-size:12px}
p.ok{color:#1a7f37;font-weight:600}p.warn{color:#b35900;font-weight:600}nav a{margin-right:12px}
"""


def build_html(run: RunDir) -> str:
    """The whole self-contained page."""
    nav = " ".join(f'<a href="#{s}">{s}</a>' for s in
                   ("summary", "trajectory", "intrinsics", "masks", "keyframes", "timings", "warnings", "config"))
    body = "\n".join(section(run) for section in SECTIONS)
    return (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>rosejax run: {esc(run.name)}</title>'
            f"<style>{CSS}</style></head><body><h1>rosejax run: {esc(run.name)}</h1><nav>{nav}</nav>\n{body}\n"
            "</body></html>\n")
