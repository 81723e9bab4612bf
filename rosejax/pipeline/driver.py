"""The whole system on an opened sequence, as the paper's pipeline: start-up, the online front
end frame by frame (flow, PnP, motion mask, the jitted slam_step), then the back end (keyframe
bundle adjustment, refinement, offline mask rounds) and the result.

Every stage is a function ``stage(ctx, state) -> state`` over the explicit :class:`RunState`
(``rosejax.pipeline.records``); with ``record`` set, each back-end stage's input is saved and can
be replayed alone (``rosejax.pipeline.replay``).
"""

from __future__ import annotations

from rosejax.io import Sequence
from rosejax.pipeline import online
from rosejax.pipeline.context import build_context
from rosejax.pipeline.outputs import RunResult, run_result
from rosejax.pipeline.replay import backend_stages, run_stage


def run_slam(seq: Sequence, cfg: dict, log=print, progress=None, record=None) -> RunResult:
    """The whole job on an opened sequence. ``progress(i, n, info)`` is called after every frame;
    ``record``: a folder where each back-end stage's input state is saved (``<stage>.pkl``)."""
    ctx = build_context(seq, cfg, log=log, progress=progress, record=record)
    s = online.start(ctx)
    for t in range(s.front.kf + 1, ctx.n):
        s = online.process_frame(ctx, s, t)
    s = online.finish(ctx, s)
    for name, args in backend_stages(ctx):  # bundle_adjust, refine, mask_round_1..N, result
        s = run_stage(ctx, name, s, *args)
    return run_result(ctx, s)
