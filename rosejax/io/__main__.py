"""Command line: inspect a sequence the way the SLAM will read it.

  python -m rosejax.io info SEQ [--fps F] [--size WxH] [--max-diff S] [--format F] [--check] [--json]

Prints the detected format, frame count, size, calibration, timestamps rule, and the number of
frames with depth / GT pose (within --max-diff, default 0.02 s) / GT mask. ``--check`` also
decodes every frame (RGB, depth, mask), so that an unreadable file is reported (exit code 2,
one line naming the file).
"""

from __future__ import annotations

import argparse
import json
import sys

from rosejax.errors import cli_main
from rosejax.io.sequence import DEFAULT_MAX_DIFF, FORMATS, open_sequence


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None


@cli_main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rosejax.io", description="inspect a sequence")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("info", help="sequence metadata")
    p.add_argument("seq")
    p.add_argument("--fps", type=float, default=None)
    p.add_argument("--size", type=_size, default=None, metavar="WxH")
    p.add_argument("--max-diff", type=float, default=DEFAULT_MAX_DIFF)
    p.add_argument("--format", choices=("auto", *FORMATS), default="auto")
    p.add_argument("--check", action="store_true", help="decode every frame")
    p.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    seq = open_sequence(a.seq, fps=a.fps, size=a.size, max_diff=a.max_diff, format=a.format)
    if a.check:
        for i in range(len(seq)):
            seq[i]
    info = seq.summary()
    if len(seq):
        info["first_timestamp"] = float(seq.timestamps[0])
        info["last_timestamp"] = float(seq.timestamps[-1])
    if a.json:
        print(json.dumps(info))
        return 0
    c = seq.calibration
    print(f"{seq.name}: {seq.format}, {len(seq)} frames, {seq.size[0]}x{seq.size[1]}"
          f" (native {seq.native_size[0]}x{seq.native_size[1]})")
    print("  calibration: " + ("none (the SLAM estimates it)" if c is None else
                               f"fx {c.fx:.6g} fy {c.fy:.6g} cx {c.cx:.6g} cy {c.cy:.6g}"))
    if seq.distortion is not None:
        print(f"  distortion (removed: {info['undistorted']}): {list(seq.distortion)}")
    print(f"  timestamps: {seq.timestamps_from}; within {seq.max_diff:g} s: depth {seq.n_depth}, "
          f"GT pose {seq.n_gt}; GT masks {seq.n_gt_masks}")
    for note in seq.notes:
        print(f"  note: {note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
