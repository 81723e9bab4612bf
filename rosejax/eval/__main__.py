"""Command line: ``python -m rosejax.eval {ate,recon,plot,masks} ...``.

  ate GT EST [--align sim3|se3|none] [--max-diff S] [--assoc evo|tum] [--json] [--plot PNG]
      ATE RMSE in metres (evo 1.38.1 semantics: --align sim3 == ``evo_ape tum GT EST -as``,
      se3 == ``-a``, none == no flag; --max-diff default 0.01 s, or 0.02 s with --assoc tum).
  recon GT REC [--samples N] [--seed K] [--threshold M] [--cull-trajectory TRAJ --intrinsics F]
        [--align-trajectory EST GTTRAJ [--metric]] [--max-diff S] [--json]
      NICE-SLAM accuracy / completion (cm) and completion ratio (%); --align-trajectory maps
      REC by the Sim(3) of the camera poses (positions and orientations; --metric: scale 1).
  plot GT EST --out FILE.png [--align ...] [--max-diff S] [--assoc ...] [--plane xy|xz|yz]
      top-down and per-axis PNG of GT and the aligned estimate.
  masks GT_DIR PRED_DIR [--json]
      IoU / precision / recall of predicted masks against GT masks matched by file stem
      (a predicted mask of another size is resized to the GT's with nearest neighbour).

Bad input (missing or malformed files, no overlapping timestamps, NaN poses, ...) prints one
line ``error: FILE[:LINE]: what was expected`` and exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from rosejax.errors import InputError, cli_main
from rosejax.eval.ate import ALIGNMENTS, ASSOCIATIONS, align_trajectory, apply_sim3, compute_ate
from rosejax.eval.recon import DEFAULT_SAMPLES, DEFAULT_SEED, DEFAULT_THRESHOLD


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m rosejax.eval",
                                 description="rosejax evaluation: ATE, reconstruction, plots, masks")
    sub = ap.add_subparsers(dest="cmd", required=True)

    def add_align(p):
        p.add_argument("--align", choices=ALIGNMENTS, default="sim3",
                       help="alignment of the estimate onto GT (default sim3, for monocular runs)")
        p.add_argument("--max-diff", type=float, default=None,
                       help="max |dt| (s) for association (default 0.01, or 0.02 with --assoc tum)")
        p.add_argument("--assoc", choices=ASSOCIATIONS, default="evo",
                       help="evo: nearest timestamp, <= max-diff; tum: evaluate_ate.py greedy "
                            "one-to-one, < max-diff")

    p = sub.add_parser("ate", help="absolute trajectory error (evo semantics)")
    p.add_argument("gt")
    p.add_argument("est")
    add_align(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", metavar="PNG", help="also write a trajectory plot")

    p = sub.add_parser("recon", help="reconstruction accuracy / completion (NICE-SLAM protocol)")
    p.add_argument("gt", help="GT mesh or point cloud")
    p.add_argument("rec", help="reconstructed mesh or point cloud")
    p.add_argument("--samples", type=int, default=DEFAULT_SAMPLES,
                   help="points sampled per mesh (0: use vertices / point clouds whole)")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED)
    p.add_argument("--threshold", type=float, default=DEFAULT_THRESHOLD,
                   help="completion-ratio distance threshold in metres (strict <)")
    p.add_argument("--cull-trajectory", metavar="TRAJ",
                   help="TUM camera-to-world trajectory whose cameras cull the GT")
    p.add_argument("--intrinsics", metavar="FILE", help="calibration.txt or intrinsics.json")
    p.add_argument("--align-trajectory", nargs=2, metavar=("EST", "GT"),
                   help="map the reconstruction by the Sim(3) aligning the camera poses of EST "
                        "onto GT's (monocular; rosejax.eval.recon.map_alignment)")
    p.add_argument("--metric", action="store_true",
                   help="--align-trajectory with scale 1 (a metric estimate: RGB-D)")
    p.add_argument("--max-diff", type=float, default=None,
                   help="association limit for --align-trajectory (default 0.01 s)")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("plot", help="trajectory plot (PNG, OpenCV)")
    p.add_argument("gt")
    p.add_argument("est")
    p.add_argument("--out", required=True, metavar="FILE.png")
    add_align(p)
    p.add_argument("--plane", choices=("xy", "xz", "yz"), default="xy",
                   help="plane of the top-down panel")

    p = sub.add_parser("masks", help="dynamic-mask IoU / precision / recall")
    p.add_argument("gt_dir")
    p.add_argument("pred_dir")
    p.add_argument("--json", action="store_true")
    return ap


def _read_traj(path: str):
    from rosejax.io.trajectory import read_tum_trajectory

    return read_tum_trajectory(path)


def _plot(gt, est, out: str, align: str, max_diff, assoc: str, plane: str = "xy") -> None:
    from rosejax.eval.plot import draw_trajectories, save_png

    r, t, s, gi, _ = align_trajectory(gt, est, align=align, max_diff=max_diff, assoc=assoc)
    est_xyz = apply_sim3(est.positions, r, t, s)
    title = f"{align} aligned, scale {s:.4g}, {gi.size} pairs"
    save_png(out, draw_trajectories(gt.timestamps, gt.positions, est.timestamps, est_xyz,
                                    plane=plane, title=title))


def _cmd_ate(a) -> None:
    gt, est = _read_traj(a.gt), _read_traj(a.est)
    res = compute_ate(gt, est, align=a.align, max_diff=a.max_diff, assoc=a.assoc)
    if a.plot:
        _plot(gt, est, a.plot, a.align, a.max_diff, a.assoc)
    if a.json:
        print(json.dumps(res.to_dict()))
        return
    st = res.stats()
    name = {"sim3": "Sim(3) Umeyama", "se3": "SE(3) Umeyama", "none": "no"}[a.align]
    print(f"ATE w.r.t. translation ({name} alignment, {a.assoc} association, "
          f"max |dt| {res.max_diff:g} s): {res.n_pairs} pairs, scale {res.scale:.6g}")
    for k in ("rmse_m", "mean_m", "median_m", "std_m", "min_m", "max_m"):
        print(f"  {k[:-2]:>6} {st[k]:.6f} m")


def _cmd_recon(a) -> None:
    from rosejax.eval.recon import evaluate_reconstruction
    from rosejax.io.calibration import read_calibration

    if (a.cull_trajectory is None) != (a.intrinsics is None):
        raise InputError("--cull-trajectory and --intrinsics go together (expected both or neither)")
    cull = _read_traj(a.cull_trajectory) if a.cull_trajectory else None
    intr = read_calibration(a.intrinsics) if a.intrinsics else None
    poses = None
    if a.align_trajectory:
        est, gt = (_read_traj(p) for p in a.align_trajectory)
        poses = (gt, est)
    res = evaluate_reconstruction(a.gt, a.rec, samples=a.samples, seed=a.seed,
                                  threshold=a.threshold, cull_trajectory=cull, intrinsics=intr,
                                  align_poses=poses, align_scale=not a.metric, max_diff=a.max_diff)
    if a.json:
        print(json.dumps(res.to_dict()))
        return
    print(f"accuracy {res.accuracy_cm:.4f} cm, completion {res.completion_cm:.4f} cm, "
          f"completion ratio {res.completion_ratio_pct:.2f} % (< {res.threshold_m:g} m; "
          f"{res.n_gt} GT / {res.n_rec} reconstructed points)")


def _cmd_plot(a) -> None:
    gt, est = _read_traj(a.gt), _read_traj(a.est)
    _plot(gt, est, a.out, a.align, a.max_diff, a.assoc, a.plane)
    print(a.out)


def _cmd_masks(a) -> None:
    import cv2

    from rosejax.eval.masks import sequence_mask_metrics
    from rosejax.io.images import IMAGE_EXTENSIONS, read_mask

    def index(folder: str) -> dict[str, Path]:
        d = Path(folder)
        if not d.is_dir():
            raise InputError(f"{d}: folder not found (expected a folder of mask images)")
        out = {}
        for p in sorted(d.iterdir()):
            if p.suffix.lower() in IMAGE_EXTENSIONS:
                out.setdefault(p.stem, p)
        if not out:
            raise InputError(f"{d}: expected mask images, found none")
        return out

    gts, preds = index(a.gt_dir), index(a.pred_dir)
    stems = sorted(set(gts) & set(preds))
    if not stems:
        raise InputError(f"{a.pred_dir}: no mask has the stem of a GT mask in {a.gt_dir}")
    g_masks, p_masks = [], []
    for s in stems:
        g, p = read_mask(gts[s]), read_mask(preds[s])
        if p.shape != g.shape:
            p = cv2.resize(p.view(np.uint8), g.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
        g_masks.append(g)
        p_masks.append(p)
    res = sequence_mask_metrics(p_masks, g_masks)
    for stem, f in zip(stems, res["per_frame"]):
        f["stem"] = stem
    if a.json:
        print(json.dumps(res))
        return
    print(f"{res['n_frames']} frames: mean IoU {res['mean_iou']:.4f}, precision "
          f"{res['mean_precision']:.4f}, recall {res['mean_recall']:.4f}")


@cli_main
def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    {"ate": _cmd_ate, "recon": _cmd_recon, "plot": _cmd_plot, "masks": _cmd_masks}[a.cmd](a)
    return 0


if __name__ == "__main__":
    sys.exit(main())
