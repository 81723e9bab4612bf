"""Replay one recorded back-end stage of a run with settings overridden.

    python -m rosejax.replay DIR/<stage>.pkl [--set key=value ...] [--out RUN_DIR]

DIR is the ``--record`` folder of ``python -m rosejax.run``. Without ``--out`` the stage runs
alone and a summary of its result is printed (keyframes, Gaussians, masked share, focal); with
``--out`` the later stages run too and the run's outputs are written to RUN_DIR.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from rosejax.errors import InputError, cli_main


@cli_main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rosejax.replay", description=__doc__.splitlines()[0])
    ap.add_argument("recording", help="a <stage>.pkl written by python -m rosejax.run --record DIR")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override one config value")
    ap.add_argument("--out", help="run the later stages too and write the outputs here")
    args = ap.parse_args(argv)
    from rosejax.pipeline.outputs import run_result
    from rosejax.pipeline.replay import backend_stages, load, replay_context, run_stage
    from rosejax.run import write_outputs

    if not Path(args.recording).is_file():
        raise InputError(f"{args.recording}: no such recording")
    rec = load(args.recording)
    lines: list[str] = []

    def log(msg: str) -> None:
        lines.append(f"{time.strftime('%H:%M:%S')} {msg}")
        print(msg, file=sys.stderr, flush=True)

    ctx = replay_context(rec, args.set, log)
    name = Path(args.recording).stem
    s = run_stage(ctx, name, rec.state, *rec.args)
    if args.out:
        stages = backend_stages(ctx)
        names = [n for n, _ in stages]
        if name not in names:
            raise InputError(f"{args.recording}: stage {name} is not one of this config's stages ({', '.join(names)})")
        for stage, stage_args in stages[names.index(name) + 1:]:
            s = run_stage(ctx, stage, s, *stage_args)
        metrics = write_outputs(run_result(ctx, s), ctx.cfg, Path(args.out), lines)
        print(f"wrote {args.out}/ (keyframes {metrics['keyframes']}, gaussians {metrics['gaussians']}"
              + (f", ate_sim3_cm {metrics['ate_sim3_cm']}" if "ate_sim3_cm" in metrics else "") + ")")
        return 0
    dyn = [m.mean() for m in s.masks.values()]
    print(f"{name}: keyframes {len(s.keyframes)}, gaussians {int(s.pool.active.sum())}, "
          f"mean dynamic {100 * float(np.mean(dyn)) if dyn else 0.0:.2f} %, fx {float(s.camera.fx):.2f} px")
    return 0


if __name__ == "__main__":
    sys.exit(main())
