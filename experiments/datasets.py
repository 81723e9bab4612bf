"""Finding the paper's sequences under a dataset root, and the offline stand-ins.

:func:`find_sequences` walks a root (the root itself and up to three folder levels below it) for
sequence folders (ones holding ``rgb.txt``) whose name matches one of the experiment's sequence
patterns (e.g. TUM's ``rgbd_dataset_freiburg3_walking_xyz``, Bonn's ``rgbd_bonn_balloon``,
Wild-SLAM's ``ANYmal1``); the first match per sequence, in sorted path order, wins.

Stand-ins (no dataset root): the synthetic presets of :mod:`rosejax.data.synthetic`, generated
once into ``CACHE/standins/``, and the real folders of ``../shared/data`` (``tum_fr3_teddy``,
``teddy_walker_dev``; ``ROSEJAX_SHARED_DATA`` overrides where that is).

:func:`cut_sequence` makes a TUM-layout view of the first N frames (or every k-th of the first
k N) of a folder (list files cut, image folders linked) so that quick checks run on any dataset;
it keeps the folder's name, so that format detection (Bonn, Wild-SLAM) and published
calibrations still apply.
"""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass
from pathlib import Path

from experiments.runner import REPO_ROOT

#: how deep below the root sequence folders are looked for
MAX_DEPTH = 3


def shared_data() -> Path:
    return Path(os.environ.get("ROSEJAX_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))


@dataclass(frozen=True)
class Sequence:
    """A sequence of a table. name: the paper's (short) name or the stand-in's; path: its folder;
    standin: what it stands in for ("" for the real sequence)."""

    name: str
    path: str
    standin: str = ""
    gt_cloud: str | None = None

    @property
    def label(self) -> str:
        return f"{self.name} (stand-in)" if self.standin else self.name


def _candidates(root: Path) -> list[Path]:
    found = []
    level = [root]
    for _ in range(MAX_DEPTH + 1):
        nxt = []
        for d in level:
            if (d / "rgb.txt").is_file():
                found.append(d)
            try:
                nxt += sorted(p for p in d.iterdir() if p.is_dir() and not p.name.startswith("."))
            except OSError:
                continue
        level = nxt
    return sorted(set(found))


def find_sequences(root: str | os.PathLike, patterns: dict[str, str]) -> dict[str, Path]:
    """{short name: folder} for each ``patterns`` entry (short name -> regex, matched
    case-insensitively against the folder name with ``re.search``) found under ``root``."""
    root = Path(root).resolve()
    if not root.is_dir():
        from experiments.runner import ExperimentError

        raise ExperimentError(f"{root}: no such dataset folder")
    out: dict[str, Path] = {}
    cands = _candidates(root)
    for short, pat in patterns.items():
        rx = re.compile(pat, re.IGNORECASE)
        for d in cands:
            if rx.search(d.name):
                out[short] = d
                break
    return out


def synthetic_standin(cache_root: str | os.PathLike, preset: str, frames: int | None = None,
                      size: tuple[int, int] | None = None) -> Path:
    """The synthetic preset's folder under CACHE/standins/ (generated on first use)."""
    from rosejax.data.synthetic import PRESETS, generate_to_dir

    p = PRESETS[preset]
    frames = frames or p.frames
    size = tuple(size or p.size)
    out = Path(cache_root) / "standins" / f"{preset}_{frames}f_{size[0]}x{size[1]}"
    if not (out / "rgb.txt").is_file():
        generate_to_dir(out, preset, frames=frames, size=size, overwrite=True)
    return out.resolve()


def _data_lines(path: Path) -> tuple[list[str], list[tuple[float, str]]]:
    header, rows = [], []
    for line in path.read_text().splitlines():
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            header.append(line)
        else:
            rows.append((float(s.split()[0]), line))
    return header, rows


def cut_sequence(src: str | os.PathLike, frames: int, cache_root: str | os.PathLike, spread: int = 1) -> Path:
    """A TUM-layout view of ``frames`` frames of ``src`` under CACHE/cut/ (made once; its files
    are not rewritten later, so that its cache fingerprint stays put): the first ``frames``, or
    with ``spread`` k > 1 every k-th of the first k * frames (k lowered to what ``src`` holds, so
    that a sequence of ``frames`` frames is kept whole)."""
    src = Path(src).resolve()
    if frames <= 0 or not (src / "rgb.txt").is_file():
        return src
    header, rows = _data_lines(src / "rgb.txt")
    k = max(1, min(int(spread), len(rows) // frames))
    rows = rows[:frames * k:k]
    if not rows:
        return src
    key, label = (f"{src}:{frames}", f"{frames}f") if k == 1 else (f"{src}:{frames}:{k}", f"{frames}f_every{k}")
    out = Path(cache_root).resolve() / "cut" / f"{hashlib.sha256(key.encode()).hexdigest()[:10]}_{label}" / src.name
    if (out / "rgb.txt").is_file():
        return out
    tmp = out.with_name(out.name + ".tmp")
    tmp.mkdir(parents=True, exist_ok=True)
    t0, t1 = rows[0][0], rows[-1][0]
    kept = {t for t, _ in rows}
    margin = 0.1  # s: keep the depth images and GT poses just around the span
    for name in ("depth.txt", "groundtruth.txt", "associations.txt"):
        if (src / name).is_file():
            h, r = _data_lines(src / name)
            keep = [line for t, line in r if t0 - margin <= t <= t1 + margin
                    and (name != "associations.txt" or k == 1 or t in kept)]  # rows of the kept rgb frames
            (tmp / name).write_text("\n".join(h + keep) + "\n")
    for entry in src.iterdir():
        if entry.name in ("rgb.txt", "depth.txt", "groundtruth.txt", "associations.txt"):
            continue
        link = tmp / entry.name
        if not link.exists():
            link.symlink_to(entry)
    (tmp / "rgb.txt").write_text("\n".join(header + [line for _, line in rows]) + "\n")
    if out.exists():  # a concurrent maker won
        return out
    os.replace(tmp, out)
    return out
