"""The whole system on an opened sequence, as the paper's pipeline: start-up, the online front
end frame by frame (flow, PnP, motion mask, the jitted slam_step), then the back end (keyframe
bundle adjustment, refinement, offline mask rounds) and the result.

Every stage is a function ``stage(ctx, state) -> state`` over the explicit :class:`RunState`
(``rosejax.pipeline.records``); with ``record`` set, each back-end stage's input is saved and can
be replayed alone (``rosejax.pipeline.replay``). With ``checkpoints`` (a
:class:`rosejax.pipeline.checkpoint.Checkpointer`) the state is checkpointed between frames and
between back-end stages, a stop request is honoured there, and a run resumes from a checkpoint.
"""

from __future__ import annotations

from rosejax import heap
from rosejax.io import Sequence
from rosejax.pipeline import online
from rosejax.pipeline.context import build_context
from rosejax.pipeline.outputs import RunResult, run_result
from rosejax.pipeline.replay import backend_stages, run_stage


def run_slam(seq: Sequence, cfg: dict, log=print, progress=None, record=None, checkpoints=None,
             release_compiled: bool = False) -> RunResult:
    """The whole job on an opened sequence. ``progress(i, n, info)`` is called after every frame;
    ``record``: a folder where each back-end stage's input state is saved (``<stage>.pkl``);
    ``checkpoints``: a Checkpointer (its ``resume``: the checkpoint to continue from). A stop
    request -> :class:`rosejax.pipeline.checkpoint.Stopped` once the state is checkpointed.
    ``release_compiled``: JAX's compiled programs are dropped before each back-end stage
    (:func:`rosejax.heap.release_compiled`: less memory, it empties the caller's caches too)."""
    ctx = build_context(seq, cfg, log=log, progress=progress, record=record)
    ck = checkpoints
    if ck is not None and ck.resume is not None:
        ctx, s, t0, done = ck.restore(ctx)
    else:
        s = online.start(ctx)
        t0, done = s.front.kf + 1, None
        if ck is not None:
            ck.boundary(ctx, s, t0, None)
    if done is None:
        for t in range(t0, ctx.n):
            n_kf = len(s.keyframes)
            s = online.process_frame(ctx, s, t)
            added = len(s.keyframes) > n_kf
            if ck is not None:
                ck.boundary(ctx, s, t + 1, None, keyframe_added=added)
            if added:  # the keyframe's mapping (and checkpoint) freed their buffers, many on XLA's threads
                heap.trim()
        s = online.finish(ctx, s)
        done = 0
    stages = backend_stages(ctx)  # bundle_adjust, refine, mask_round_1..N, result
    for k in range(done, len(stages)):
        name, args = stages[k]
        if ck is not None:  # ("result" only renders: no periodic checkpoint before it)
            ck.boundary(ctx, s, ctx.n, k, periodic=name != "result")
        if release_compiled:
            heap.release_compiled()
        s = run_stage(ctx, name, s, *args)
        heap.trim()
    return run_result(ctx, s)
