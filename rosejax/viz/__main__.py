"""Record a run folder for rerun's viewer, or stream it to one.

    python -m rosejax.viz RUN_DIR [--out FILE.rrd | --connect URL | --spawn]

Default: RUN_DIR/run.rrd (open with ``rerun RUN_DIR/run.rrd``). --connect streams to a running
viewer (e.g. rerun+http://127.0.0.1:9876/proxy); --spawn starts one. Needs rerun-sdk
(pip install "rosejax[viz]").
"""

from __future__ import annotations

import argparse
import sys

from rosejax.errors import cli_main


@cli_main
def main(argv=None) -> int:
    from rosejax.viz import record_run

    ap = argparse.ArgumentParser(prog="python -m rosejax.viz", description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", help="output folder of python -m rosejax.run")
    dest = ap.add_mutually_exclusive_group()
    dest.add_argument("--out", help="recording to write (default RUN_DIR/run.rrd)")
    dest.add_argument("--connect", metavar="URL", help="stream to the viewer at URL")
    dest.add_argument("--spawn", action="store_true", help="start a viewer and stream to it")
    args = ap.parse_args(argv)
    path = record_run(args.run_dir, args.out, args.connect, args.spawn)
    print(f"wrote {path}" if path else "streamed the run to the viewer")
    return 0


if __name__ == "__main__":
    sys.exit(main())
