"""One self-contained HTML page per run: ``python -m rosejax.report RUN_DIR`` (also written by
``python -m rosejax.run`` at the end as RUN_DIR/report.html).

- :func:`write_report` reads a run folder (:mod:`rosejax.report.rundir`) and writes the page:
  trajectory (top view, per axis, against the ground truth with the ATE per frame when the
  folder has groundtruth.txt), intrinsics and their source, a strip and an animation of the
  masks over the frames, inputs beside renders and semantic PCA pictures at the keyframes, the
  time per stage, the warnings and the resolved config. Images are inlined (base64 PNG / GIF).
- :func:`finish_run` is what the run calls: it first saves what only the run's memory holds
  (:mod:`rosejax.report.extras`: input frames, keyframe renders, the ground truth), then
  masks_overlay.jpg (:func:`write_mask_overview`) and the page; any failure becomes a one-line
  warning, never a failed run.
"""

from __future__ import annotations

import sys
from pathlib import Path

REPORT_FILE = "report.html"
MASK_OVERVIEW_FILE = "masks_overlay.jpg"


def write_report(run_dir: str | Path, out: str | Path | None = None, title: str = "") -> Path:
    """Write the report of ``run_dir`` to ``out`` (default RUN_DIR/report.html) atomically;
    ``title``: the run's name (default the folder's)."""
    from rosejax.io.trajectory import atomic_write_text
    from rosejax.report.build import build_html
    from rosejax.report.rundir import read_run_dir

    run = read_run_dir(run_dir, title)
    out = Path(out) if out is not None else run.path / REPORT_FILE
    atomic_write_text(out, build_html(run))
    out.chmod(0o644)  # the atomic writer's temporary file is private (mkstemp): a report is for sharing
    return out


def write_mask_overview(run_dir: str | Path) -> Path | None:
    """RUN/masks_overlay.jpg: the masks over frames spread over the run (what was masked, at a
    glance); None when the run has no masks."""
    import cv2

    from rosejax.report.build import mask_overview
    from rosejax.report.rundir import read_run_dir

    pic = mask_overview(read_run_dir(run_dir))
    if pic is None:
        return None
    out = Path(run_dir) / MASK_OVERVIEW_FILE
    cv2.imwrite(str(out), cv2.cvtColor(pic, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 88])
    return out


def finish_run(run_dir: str | Path, result, warn=None, title: str = "") -> Path | None:
    """Save the run's previews and write its report; a failure is one warning line, not an error."""
    from rosejax.report.extras import save_previews

    warn = warn or (lambda msg: print(msg, file=sys.stderr, flush=True))
    try:
        save_previews(run_dir, result)
    except Exception as err:  # noqa: BLE001 - the outputs are written; a missing preview only thins the report
        warn(f"warning: report previews not saved ({err.__class__.__name__}: {str(err)[:120]})")
    try:
        write_mask_overview(run_dir)
    except Exception as err:  # noqa: BLE001 - as the previews
        warn(f"warning: {MASK_OVERVIEW_FILE} not written ({err.__class__.__name__}: {str(err)[:120]})")
    try:
        return write_report(run_dir, title=title)
    except Exception as err:  # noqa: BLE001 - never fail a finished run over its report
        warn(f"warning: report.html not written ({err.__class__.__name__}: {str(err)[:120]}); "
             f"retry with python -m rosejax.report {run_dir}")
        return None
