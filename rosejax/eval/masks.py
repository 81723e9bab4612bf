"""Dynamic-mask metrics: IoU, precision and recall of predicted against GT masks.

Per frame, with P the predicted and G the GT dynamic pixels (True = dynamic):
``IoU = |P & G| / |P | G|``, ``precision = |P & G| / |P|``, ``recall = |P & G| / |G|``.

Empty cases (a 0/0 ratio) are defined so that a perfect answer scores 1 and a miss scores 0:
- both masks empty (empty union): IoU = precision = recall = 1 (the frame has no dynamic
  pixels and none were predicted);
- P empty, G not: precision = 0 (predicting nothing on a frame with dynamic content is a
  failure, not vacuous precision), recall = 0, IoU = 0;
- G empty, P not: recall = 0 (predicting dynamics on a static frame is a failure), precision =
  0, IoU = 0.
Sequence means are the means of the per-frame values (every frame weighs the same); the pooled
("micro") values sum the pixel counts over all frames first.
"""

from __future__ import annotations

import numpy as np

from rosejax.errors import InputError


def _counts(pred: np.ndarray, gt: np.ndarray) -> tuple[int, int, int]:
    """-> (|P & G|, |P|, |G|)."""
    pred = np.asarray(pred, bool)
    gt = np.asarray(gt, bool)
    if pred.shape != gt.shape:
        raise InputError(f"mask shapes differ: predicted {pred.shape}, GT {gt.shape}")
    return int(np.count_nonzero(pred & gt)), int(np.count_nonzero(pred)), int(np.count_nonzero(gt))


def _ratios(inter: int, n_pred: int, n_gt: int) -> dict[str, float]:
    union = n_pred + n_gt - inter
    if union == 0:  # both empty: perfect agreement
        return {"iou": 1.0, "precision": 1.0, "recall": 1.0}
    return {"iou": inter / union,
            "precision": inter / n_pred if n_pred else 0.0,
            "recall": inter / n_gt if n_gt else 0.0}


def mask_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """IoU, precision, recall of one (H, W) predicted mask against its (H, W) GT mask."""
    return _ratios(*_counts(pred, gt))


def sequence_mask_metrics(preds, gts) -> dict:
    """Per-frame and mean metrics over paired iterables of (H, W) masks.

    -> {'per_frame': [{iou, precision, recall}, ...], 'mean_iou', 'mean_precision',
    'mean_recall', 'pooled_iou', 'pooled_precision', 'pooled_recall', 'n_frames'}."""
    per_frame, tot = [], np.zeros(3, np.int64)
    for p, g in zip(preds, gts, strict=True):
        c = _counts(p, g)
        tot += c
        per_frame.append(_ratios(*c))
    if not per_frame:
        raise InputError("mask metrics need at least one (predicted, GT) pair")
    out = {"n_frames": len(per_frame), "per_frame": per_frame}
    for k in ("iou", "precision", "recall"):
        out[f"mean_{k}"] = float(np.mean([f[k] for f in per_frame]))
    pooled = _ratios(*(int(v) for v in tot))
    out.update({f"pooled_{k}": v for k, v in pooled.items()})
    return out
