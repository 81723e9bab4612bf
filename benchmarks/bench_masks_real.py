"""Motion masks of finished runs on real footage, against the masks issue's targets.

    python benchmarks/bench_masks_real.py static RUN_DIR [--from 20]
    python benchmarks/bench_masks_real.py person RUN_DIR SEQ_DIR [--clean 0-170] [--person 195-239]

``static`` (a scene where nothing moves, e.g. tum_fr3_teddy): the mean masked share of the frames
from ``--from`` on, the worst frame, and how many frames mask more than 1 % and 5 %.

``person`` (a walker in front of a static scene, e.g. m3dgr_dynamic_person): a reference person
mask is made per frame with the selfie segmenter (``rosejax.features.person``); over the
``--person`` frames, the recall of the run's mask inside that reference eroded by 7 px and the
share of the image masked outside it dilated by 25 px (both at 640 wide, scaled); over the
``--clean`` frames (no person in view), the mean masked share. Also writes RUN_DIR-relative
overlays with ``--overlay OUT.png`` (every 8th person frame).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np


def read_masks(run: Path) -> dict[int, np.ndarray]:
    """frame index (order of frames.txt's stems) -> (H, W) bool mask of RUN/masks/<stem>.png."""
    files = sorted((run / "masks").glob("*.png"))
    if not files:
        sys.exit(f"error: {run / 'masks'}: no mask files (a finished rosejax run folder expected)")
    return {i: cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) > 127 for i, f in enumerate(files)}


def frame_range(text: str) -> range:
    a, b = (int(x) for x in text.split("-"))
    return range(a, b + 1)


def static_report(masks: dict[int, np.ndarray], first: int) -> None:
    share = np.array([masks[i].mean() for i in sorted(masks) if i >= first])
    worst = int(np.argmax(share)) + first
    print(f"frames {first}-{max(masks)}: mean masked {100 * share.mean():.2f} %, worst frame {worst} "
          f"{100 * share.max():.2f} %, frames > 1 %: {(share > 0.01).sum()}, > 5 %: {(share > 0.05).sum()} "
          f"of {share.size}")


def disc(r: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2)


def person_report(masks, seq_dir: str, clean: range, person: range, overlay: str | None) -> None:
    from rosejax.features.person import make_person_segmenter
    from rosejax.io import open_sequence

    seg = make_person_segmenter(log=print)
    if seg is None:
        sys.exit("error: the selfie segmenter is unavailable (python -m rosejax.models fetch selfie)")
    seq = open_sequence(seq_dir)
    clean_share = [masks[i].mean() for i in clean if i in masks]
    print(f"frames {clean.start}-{clean.stop - 1} (no person): mean masked {100 * np.mean(clean_share):.2f} %, "
          f"max {100 * np.max(clean_share):.2f} %")
    rec, outside, tiles = [], [], []
    for i in person:
        if i not in masks:
            continue
        m = masks[i]
        h, w = m.shape
        rgb = cv2.resize(seq.load_rgb(i), (w, h), interpolation=cv2.INTER_AREA)
        ref = seg(rgb) >= 0.5
        s = w / 640
        inner = cv2.erode(ref.astype(np.uint8), disc(max(1, round(7 * s)))) > 0
        outer = cv2.dilate(ref.astype(np.uint8), disc(max(1, round(25 * s)))) > 0
        if inner.sum() > 0.01 * m.size:
            rec.append((m & inner).sum() / inner.sum())
        outside.append((m & ~outer).mean())
        if overlay and (i - person.start) % 8 == 0:
            o = rgb[:, :, ::-1].copy()
            o[m] = (0.5 * o[m] + (0, 0, 127)).astype(np.uint8)
            o[ref & ~m] = (0.6 * o[ref & ~m] + (100, 0, 0)).astype(np.uint8)
            cv2.putText(o, str(i), (5, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
            tiles.append(o)
    print(f"frames {person.start}-{person.stop - 1}: recall inside the eroded person mask "
          f"{np.mean(rec):.3f} (min {np.min(rec):.3f}, {len(rec)} frames); masked outside the dilated "
          f"person mask {100 * np.mean(outside):.2f} % mean, {100 * np.max(outside):.2f} % worst")
    if overlay and tiles:
        while len(tiles) % 3:
            tiles.append(np.zeros_like(tiles[0]))
        rows = [np.hstack(tiles[k:k + 3]) for k in range(0, len(tiles), 3)]
        cv2.imwrite(overlay, np.vstack(rows))
        print(f"overlay (red: masked, blue: the reference person not masked): {overlay}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("case", choices=("static", "person"))
    ap.add_argument("run")
    ap.add_argument("seq", nargs="?")
    ap.add_argument("--from", dest="first", type=int, default=20)
    ap.add_argument("--clean", default="0-170")
    ap.add_argument("--person", default="195-239")
    ap.add_argument("--overlay")
    a = ap.parse_args()
    masks = read_masks(Path(a.run))
    if a.case == "static":
        static_report(masks, a.first)
    else:
        if a.seq is None:
            sys.exit("error: person needs SEQ_DIR (the frames the run was made on)")
        person_report(masks, a.seq, frame_range(a.clean), frame_range(a.person), a.overlay)
    return 0


if __name__ == "__main__":
    sys.exit(main())
