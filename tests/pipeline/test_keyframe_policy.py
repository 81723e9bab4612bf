"""The keyframe policy (pipeline.online.keyframe_due): flow, gap, PnP failure, the last frame,
and a blurred frame's deferral (keyframes.blur_defer)."""

from types import SimpleNamespace

import numpy as np

from rosejax.config.load import load_config
from rosejax.frontend.flow import FlowResult
from rosejax.pipeline.online import BLUR_FLOW_LIMIT, keyframe_due


def _flow(px: float) -> FlowResult:
    h, w = 24, 32
    f = np.zeros((h, w, 2), np.float32)
    f[..., 0] = px
    return FlowResult(f, -f, np.zeros((h, w), np.float32), np.ones((h, w), bool), np.ones((h, w), np.float32))


def _ctx(n: int = 100):
    return SimpleNamespace(cfg=load_config(None), px=1.0, n=n)


def test_flow_gap_failure_and_last_frame_make_keyframes():
    ctx = _ctx()
    limit = ctx.cfg["keyframes"]["flow_px"]
    assert not keyframe_due(ctx, 10, 12, _flow(0.9 * limit), True)
    assert keyframe_due(ctx, 10, 12, _flow(1.1 * limit), True)
    assert keyframe_due(ctx, 10, 10 + ctx.cfg["keyframes"]["max_gap"], _flow(0.0), True)
    assert keyframe_due(ctx, 10, 12, _flow(0.0), False)
    assert keyframe_due(ctx, 10, ctx.n - 1, _flow(0.0), True)


def test_a_blurred_frame_waits_for_more_flow_but_not_forever():
    ctx = _ctx()
    limit = ctx.cfg["keyframes"]["flow_px"]
    assert not keyframe_due(ctx, 10, 12, _flow(1.1 * limit), True, blurred=True)
    assert keyframe_due(ctx, 10, 12, _flow(1.05 * BLUR_FLOW_LIMIT * limit), True, blurred=True)
    # the other reasons do not wait
    assert keyframe_due(ctx, 10, 12, _flow(0.0), False, blurred=True)
    assert keyframe_due(ctx, 10, ctx.n - 1, _flow(0.0), True, blurred=True)
