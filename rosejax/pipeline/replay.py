"""Record and replay the back-end stages.

A run with ``record=DIR`` (``python -m rosejax.run SEQ --record DIR``) saves each stage's input
as ``DIR/<stage>.pkl``: the stage's name and arguments, the whole :class:`RunState`, the
resolved config and how the sequence was opened. ``replay(path, overrides)`` reopens the
sequence, applies ``--set``-style overrides to the recorded config and runs that stage alone;
``python -m rosejax.replay DIR/<stage>.pkl [--set key=value ...] [--out RUN_DIR]`` does the same
from the command line (``--out``: the later stages run too and the outputs are written).

Stages: bundle_adjust, refine (the first refinement), mask_round_<r> (r = 1..), result.
"""

from __future__ import annotations

import io
import os
import pickle
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2

from rosejax.errors import InputError
from rosejax.pipeline.records import RunState

#: recordings of another layout of RunState can't be replayed: bump when it changes
FORMAT_VERSION: int = 1
#: DIS flow parameters that define a DIS object (it has no other state between calls)
_DIS_PARAMS = ("FinestScale", "PatchSize", "PatchStride", "GradientDescentIterations",
               "VariationalRefinementIterations", "VariationalRefinementAlpha", "VariationalRefinementDelta",
               "VariationalRefinementGamma", "UseMeanNormalization", "UseSpatialPropagation")


@dataclass(frozen=True)
class Recording:
    stage: str  # a name of STAGES (mask rounds: mask_round)
    args: tuple  # the stage's arguments after (ctx, state)
    state: RunState
    cfg: dict
    seq_path: str
    version: int = FORMAT_VERSION


def _dis(params: dict) -> cv2.DISOpticalFlow:
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    for k, v in params.items():
        getattr(dis, f"set{k}")(v)
    return dis


class _Pickler(pickle.Pickler):
    def reducer_override(self, obj):
        if isinstance(obj, cv2.DISOpticalFlow):
            return _dis, ({k: getattr(obj, f"get{k}")() for k in _DIS_PARAMS},)
        return NotImplemented


def stage_functions() -> dict:
    from rosejax.pipeline import offline

    return {"bundle_adjust": offline.bundle_adjust, "refine": offline.refine_first,
            "mask_round": offline.mask_round, "result": lambda ctx, s: s}


def backend_stages(ctx) -> list[tuple[str, tuple]]:
    """The run's back-end stages in order: (name, arguments after (ctx, state))."""
    from rosejax.pipeline import offline

    rounds = [(f"mask_round_{r + 1}", (r,)) for r in range(offline.mask_rounds(ctx))]
    return [("bundle_adjust", ()), ("refine", ())] + rounds + [("result", ())]


def stage_name(name: str) -> str:
    return "mask_round" if name.startswith("mask_round_") else name


def run_stage(ctx, name: str, s: RunState, *args) -> RunState:
    """Run back-end stage ``name`` (``mask_round_<r>`` for round r), recording its input first
    when the run records."""
    fn = stage_functions()[stage_name(name)]
    if ctx.record is not None:
        ctx.record.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        try:
            _Pickler(buf, protocol=pickle.HIGHEST_PROTOCOL).dump(
                Recording(stage=stage_name(name), args=args, state=s, cfg=ctx.cfg, seq_path=str(ctx.seq.path)))
        except (pickle.PicklingError, TypeError) as err:
            raise InputError(f"record: stage {name} can't be recorded ({err})") from None
        tmp = ctx.record / f".{name}.pkl.tmp"
        tmp.write_bytes(buf.getvalue())
        os.replace(tmp, ctx.record / f"{name}.pkl")
    return fn(ctx, s, *args)


def load(path: str | os.PathLike) -> Recording:
    path = Path(path)
    try:
        with open(path, "rb") as f:
            rec = pickle.load(f)
    except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ModuleNotFoundError) as err:
        raise InputError(f"{path}: not a readable stage recording ({err})") from None
    if not isinstance(rec, Recording) or rec.version != FORMAT_VERSION:
        raise InputError(f"{path}: a recording of another rosejax version; record the run again")
    return rec


def replay_context(rec: Recording, overrides=(), log=print, record=None):
    """The recorded run's context with ``overrides`` (``key=value`` strings) applied."""
    from rosejax.config import load_config, save_config
    from rosejax.pipeline.context import build_context, open_configured

    with tempfile.TemporaryDirectory(prefix="rosejax-replay-") as tmp:
        save_config(rec.cfg, Path(tmp) / "recorded.yaml")
        cfg = load_config(Path(tmp) / "recorded.yaml", list(overrides))
    if not Path(rec.seq_path).exists():
        raise InputError(f"{rec.seq_path}: the recorded sequence is gone; a replay reads its frames again")
    return build_context(open_configured(rec.seq_path, cfg), cfg, log=log, record=record)


def replay(path, overrides=(), log=print):
    """Run the recorded stage alone. -> (context, recorded input state, output state)."""
    rec = load(path)
    ctx = replay_context(rec, overrides, log)
    return ctx, rec.state, stage_functions()[rec.stage](ctx, rec.state, *rec.args)
