"""A run folder's frame lists: frames.txt and keyframes.txt (written by ``python -m rosejax.run``,
:func:`rosejax.run.write_outputs`).

One row per frame, ``#`` lines are comments::

    frames.txt     frame_index timestamp stem tracked status  (every input frame; tracked 0 / 1;
                                                          status: tracked, relocalised, lost, unread)
    keyframes.txt  frame_index timestamp stem                     (the keyframes)

A frames.txt of an earlier version has no status column: its status is ``tracked`` or ``unread``.

The one reader of both (the report's :mod:`rosejax.report.rundir`, the renderer's
``python -m rosejax.raster``). A missing file or a malformed row raises a one-line
:class:`rosejax.errors.InputError` naming the file (and the line).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from rosejax.errors import InputError

FRAMES_FILE = "frames.txt"
KEYFRAMES_FILE = "keyframes.txt"
HINT = "expected the output folder of python -m rosejax.run"


@dataclass(frozen=True)
class FrameRow:
    index: int
    timestamp: float
    stem: str
    tracked: bool = True  # keyframes.txt has no column: True
    status: str = "tracked"  # frames.txt's fifth column (tracked, relocalised, lost, unread)


def read_frame_rows(path: str | os.PathLike) -> list[FrameRow]:
    """The rows of a frames.txt / keyframes.txt (``tracked`` read where the row has it)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: missing ({HINT})")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        try:
            tracked = bool(int(parts[3])) if len(parts) > 3 else True
            status = parts[4] if len(parts) > 4 else ("tracked" if tracked else "unread")
            rows.append(FrameRow(int(parts[0]), float(parts[1]), parts[2], tracked, status))
        except (ValueError, IndexError):
            raise InputError(f"{path}:{n}: expected 'frame_index timestamp stem ...', got {line[:60]!r}") from None
    return rows


def read_run_frames(run_dir: str | os.PathLike, n_poses: int) -> list[FrameRow]:
    """RUN_DIR/frames.txt, which lists every input frame: one row per pose of trajectory.txt."""
    path = Path(run_dir) / FRAMES_FILE
    rows = read_frame_rows(path)
    if len(rows) != n_poses:
        raise InputError(f"{path}: lists {len(rows)} frames but trajectory.txt has {n_poses} poses; "
                         "rerun python -m rosejax.run")
    return rows
