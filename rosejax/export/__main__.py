"""Export a run for 3DGS / NeRF trainers and viewers.

    python -m rosejax.export RUN_DIR --format colmap|nerfstudio [--out DIR] [--frames tracked|keyframes|all]
                             [--seq SEQ_DIR]

colmap: DIR/sparse/0/{cameras,images,points3D}.txt, DIR/images/, DIR/masks/ (graphdeco's
gaussian-splatting, gsplat, COLMAP's GUI). nerfstudio: DIR/transforms.json with per-image masks,
DIR/sparse_pc.ply, DIR/images/ (ns-train splatfacto --data DIR). Default DIR: RUN_DIR/<format>.
The input frames are read from the run's sequence (RUN_DIR/source.json, or --seq).
"""

from __future__ import annotations

import argparse
import sys

from rosejax.errors import cli_main


@cli_main
def main(argv=None) -> int:
    from rosejax.export import FORMATS, export_run
    from rosejax.export.frames import FRAME_SETS

    ap = argparse.ArgumentParser(prog="python -m rosejax.export", description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", help="output folder of python -m rosejax.run")
    ap.add_argument("--format", required=True, choices=FORMATS)
    ap.add_argument("--out", help="output folder (default RUN_DIR/<format>)")
    ap.add_argument("--frames", choices=FRAME_SETS, default="tracked", help="which frames become images")
    ap.add_argument("--seq", help="the run's input sequence, when it moved (default: RUN_DIR/source.json)")
    args = ap.parse_args(argv)
    out, c = export_run(args.run_dir, args.format, args.out, args.frames, args.seq)
    note = "" if c["image_files"] else " (no image files: the source sequence is gone; pass --seq SEQ_DIR)"
    print(f"wrote {out}/ ({c['images']} images, {c['points']} points, {c['masks']} masks){note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
