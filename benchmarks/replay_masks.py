"""Record the offline mask rounds' inputs of a run once, then replay the masker on them: a change
to rosejax.frontend.masks is judged in a minute or two instead of a whole run per sequence.

    python benchmarks/replay_masks.py record SEQ_DIR REC.pkl [--out RUN_DIR] [--set key=value ...]
    python benchmarks/replay_masks.py replay REC.pkl SEQ_DIR [--mask field=value ...] [--const NAME=value ...]

record: runs the whole pipeline (as ``python -m rosejax.run``) and pickles what the LAST mask
round gives the masker: every frame's image, final pose and the refined map's depth and colour,
the keyframes, the camera and the round's MaskConfig (~30-90 MB per sequence).
replay: a fresh masker over the recorded frames, with MaskConfig fields (--mask) or module
constants of rosejax.frontend.masks (--const) overridden; prints, against SEQ_DIR's GT masks where there
are any, the share of frames where >= 50 % of the GT is masked (the `moved` criterion), the mean
IoU over frames with a GT file, and the mean masked share of the frame.

A replay reproduces the last round's masks, not a run's final ones: the earlier rounds' masks
shaped the map that was recorded. On `moved` (seed 1) and teddy_walker_dev the replayed figures
matched the run's own (0.511 of frames / IoU 0.726); a change that also acts in the earlier
rounds needs an end-to-end run to confirm.
"""

from __future__ import annotations

import argparse
import dataclasses
import pickle
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_dynamic import MOVED_COVER  # noqa: E402  (the `moved` criterion)


def _value(old, text: str):
    if isinstance(old, bool):
        if text.lower() not in ("true", "false"):
            raise SystemExit(f"replay_masks: {text!r}: expected true or false")
        return text.lower() == "true"
    return type(old)(text)


def record(seq_dir: str, rec: str, out: str | None, sets: list[str]) -> int:
    import rosejax.pipeline.driver as pipeline
    from rosejax.run import main as run_main

    original, map_views = pipeline.remask_with_map, pipeline._map_views

    def recording(frames, rgb_of, c2w, keyframes, pool, camera, mcfg):
        views = []

        def teed(*args):  # the round's own map renders, kept as the masker takes them
            for t, w2c, d, c in map_views(*args):
                rgb = rgb_of(t)
                if rgb is not None:
                    views.append((t, rgb, w2c, np.asarray(d, np.float32), c))
                yield t, w2c, d, c

        pipeline._map_views = teed
        try:
            out = original(frames, rgb_of, c2w, keyframes, pool, camera, mcfg)
        finally:
            pipeline._map_views = map_views
        tmp = Path(rec).with_suffix(".tmp")
        with open(tmp, "wb") as f:  # each round overwrites: the last one stays
            pickle.dump(dict(K=np.asarray(camera.K, np.float64), size=(camera.width, camera.height), mcfg=mcfg,
                             keyframes=[int(k) for k in keyframes], views=views), f)
        tmp.replace(rec)
        return out

    pipeline.remask_with_map = recording
    argv = [seq_dir, "--quiet"] + (["--out", out] if out else [])
    for s in sets:
        argv += ["--set", s]
    return run_main(argv)


def replay(rec: str, seq_dir: str, fields: list[str], consts: list[str]) -> int:
    import rosejax.frontend.masks as masks
    from rosejax.io import open_sequence

    with open(rec, "rb") as f:
        r = pickle.load(f)
    for kv in consts:
        name, _, text = kv.partition("=")
        if not hasattr(masks, name):
            raise SystemExit(f"replay_masks: rosejax.frontend.masks has no constant {name}")
        setattr(masks, name, _value(getattr(masks, name), text))
    mcfg = r["mcfg"]
    for kv in fields:
        name, _, text = kv.partition("=")
        if not hasattr(mcfg, name):
            raise SystemExit(f"replay_masks: MaskConfig has no field {name}")
        mcfg = dataclasses.replace(mcfg, **{name: _value(getattr(mcfg, name), text)})
    masker = masks.MotionMasker(r["K"], r["size"], mcfg)
    kf = set(r["keyframes"])
    for t, rgb, w2c, depth, colour in r["views"]:
        masker(t, rgb, w2c, depth, colour)
        if t in kf:
            masker.add_keyframe(t, rgb, depth, w2c)
    seq = open_sequence(seq_dir, size=r["size"])
    ious, hits, visible, share = [], 0, 0, []
    for i in range(len(seq)):
        if i not in masker.masks:
            continue
        m = masker.masks[i]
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
    sub = ap.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("record")
    a.add_argument("seq")
    a.add_argument("rec")
    a.add_argument("--out")
    a.add_argument("--set", action="append", default=[])
    b = sub.add_parser("replay")
    b.add_argument("rec")
    b.add_argument("seq")
    b.add_argument("--mask", action="append", default=[], help="MaskConfig field=value")
    b.add_argument("--const", action="append", default=[], help="rosejax.frontend.masks constant NAME=value")
    args = ap.parse_args()
    if args.cmd == "record":
        return record(args.seq, args.rec, args.out, args.set)
    return replay(args.rec, args.seq, args.mask, args.const)


if __name__ == "__main__":
    sys.exit(main())
