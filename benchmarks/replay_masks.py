"""Replay the masker of one offline mask round from a recorded run: a change to the masks is
judged in a minute or two instead of a whole run per sequence.

    python -m rosejax.run SEQ_DIR --record REC_DIR        # once: records every back-end stage's input
    python benchmarks/replay_masks.py REC_DIR/mask_round_3.pkl SEQ_DIR [--set key=value ...]

The recorded state (the refined map, the final poses, the keyframes) goes to
``rosejax.backend.rounds.remask_with_map`` with the round's mask preset (``masks`` +
``masks_rounds``, with any ``--set masks.X=...`` / ``masks_rounds.X=...`` applied); prints, against
SEQ_DIR's GT masks where there are any, the share of frames where >= 50 % of the GT is masked
(the `moved` criterion), the mean IoU over frames with a GT file, and the mean masked share.
The masker alone is replayed (not the round's refinement); ``python -m rosejax.replay`` reruns
the whole stage.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_dynamic import MOVED_COVER  # noqa: E402  (the `moved` criterion)


def replay(rec_path: str, seq_dir: str, sets: list[str], out: str | None = None) -> int:
    from rosejax.backend.rounds import remask_with_map
    from rosejax.io import open_sequence
    from rosejax.pipeline.offline import round_veto
    from rosejax.pipeline.replay import load, replay_context

    rec = load(rec_path)
    if rec.stage != "mask_round":
        raise SystemExit(f"replay_masks: {rec_path} records stage {rec.stage}, not a mask round")
    ctx = replay_context(rec, sets, log=lambda _: None)
    s, (r,) = rec.state, rec.args
    mcfg = dataclasses.replace(ctx.mcfg_rounds, map_veto=round_veto(ctx, r))
    masks = remask_with_map(s.poses.tracked(), ctx.cache.rgb, s.poses.c2w, s.keyframes.frames, s.pool, s.camera, mcfg,
                            ctx.person)
    if out is not None:  # as a run folder's masks/ (benchmarks/bench_masks_real.py reads them)
        (Path(out) / "masks").mkdir(parents=True, exist_ok=True)
        for i, stem in enumerate(ctx.seq.stems):
            m = masks.get(i, np.zeros(ctx.size[::-1], bool))
            cv2.imwrite(str(Path(out) / "masks" / f"{stem}.png"), m.astype(np.uint8) * 255)
    size = ctx.size
    seq = open_sequence(seq_dir, size=size)
    ious, hits, visible, share = [], 0, 0, []
    for i in range(len(seq)):
        if i not in masks:
            continue
        m = masks[i]
        share.append(m.mean())
        gt = seq.load_mask(i)
        if gt is None:
            continue
        if gt.shape != m.shape:
            gt = cv2.resize(gt.astype(np.uint8), m.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
        if gt.any():
            visible += 1
            hits += (m & gt).sum() >= MOVED_COVER * gt.sum()
        union = (m | gt).sum()
        ious.append((m & gt).sum() / union if union else 1.0)
    cover = f"{hits / visible:.3f} ({hits}/{visible})" if visible else "n/a"
    iou = f"{np.mean(ious):.3f}" if ious else "n/a"
    print(f"frames masked (>= {MOVED_COVER:.0%} of GT) {cover}  mean IoU {iou}  masked {100 * np.mean(share):.2f} %")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rec", help="REC_DIR/mask_round_<r>.pkl of a run with --record REC_DIR")
    ap.add_argument("seq", help="the sequence folder (its GT masks)")
    ap.add_argument("--set", action="append", default=[], help="config override key=value")
    ap.add_argument("--out", help="also write the masks to OUT/masks/<stem>.png")
    args = ap.parse_args()
    return replay(args.rec, args.seq, args.set, args.out)


if __name__ == "__main__":
    sys.exit(main())
