"""Write the HTML report of a run folder.

    python -m rosejax.report RUN_DIR [--out FILE] [--render]

--render: render the final map at the keyframes into RUN_DIR/preview/ first, when the run
folder has no renders (runs written before the report existed).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rosejax.errors import cli_main


@cli_main
def main(argv=None) -> int:
    from rosejax.report import write_report
    from rosejax.report.rundir import PREVIEW_DIR, check_run_dir

    ap = argparse.ArgumentParser(prog="python -m rosejax.report", description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", help="output folder of python -m rosejax.run")
    ap.add_argument("--out", help="HTML file to write (default RUN_DIR/report.html)")
    ap.add_argument("--render", action="store_true", help="render missing keyframe previews first (needs gaussians.ply)")
    args = ap.parse_args(argv)
    run_dir = check_run_dir(Path(args.run_dir))
    if args.render and not (run_dir / PREVIEW_DIR / "render").is_dir():
        from rosejax.report.extras import save_renders
        from rosejax.report.rundir import read_run_dir

        calib = read_run_dir(run_dir).calibration
        save_renders(check_run_dir(run_dir, ("gaussians.ply", "keyframes.txt")), calib.size)
    print(f"wrote {write_report(run_dir, args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
