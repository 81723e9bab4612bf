"""A run's poses, intrinsics, map and masks for the tools people train and view 3DGS with:
``python -m rosejax.export RUN_DIR --format colmap|nerfstudio`` (:mod:`rosejax.export.colmap`,
:mod:`rosejax.export.nerfstudio`). The input frames are copied from the run's source sequence
(source.json, or ``--seq``) when it can still be read."""

from __future__ import annotations

from pathlib import Path

FORMATS = ("colmap", "nerfstudio")


def export_run(run_dir: str | Path, fmt: str, out: str | Path | None = None, frames: str = "tracked",
               seq_path: str | Path | None = None) -> tuple[Path, dict]:
    """Write ``fmt`` into ``out`` (default RUN_DIR/<fmt>/) -> (out, counts)."""
    from rosejax.errors import InputError
    from rosejax.export.colmap import write_colmap
    from rosejax.export.frames import export_frames, open_source
    from rosejax.export.nerfstudio import write_nerfstudio

    if fmt not in FORMATS:
        raise InputError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    ex = export_frames(run_dir, frames)
    out = Path(out) if out is not None else ex.run.path / fmt
    seq = open_source(ex.run, seq_path)
    counts = (write_colmap if fmt == "colmap" else write_nerfstudio)(ex, out, seq)
    return out, counts
