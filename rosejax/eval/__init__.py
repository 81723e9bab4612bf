"""Evaluation: trajectory error (evo / TUM semantics), reconstruction, masks, render quality.

Library functions below; the command line is ``python -m rosejax.eval`` (see
:mod:`rosejax.eval.__main__`). Semantics: :mod:`rosejax.eval.ate` (evo 1.38.1's association
and Umeyama, TUM's evaluate_ate.py mode), :mod:`rosejax.eval.recon` (NICE-SLAM's protocol),
:mod:`rosejax.eval.masks` (IoU / precision / recall, empty cases), :mod:`rosejax.eval.render_metrics`
(PSNR / SSIM), :mod:`rosejax.eval.plot` (OpenCV trajectory plots).
"""

from rosejax.eval.ate import (AteResult, align_trajectory, apply_sim3, associate_evo,
                              associate_tum, compute_ate, matching_time_indices, umeyama)
from rosejax.eval.masks import mask_metrics, sequence_mask_metrics
from rosejax.eval.plot import draw_trajectories, save_png
from rosejax.eval.recon import (ReconResult, evaluate_reconstruction, load_points, recon_metrics,
                                visible_mask)
from rosejax.eval.render_metrics import psnr, ssim

__all__ = [
    "AteResult", "ReconResult", "align_trajectory", "apply_sim3", "associate_evo",
    "associate_tum", "compute_ate", "draw_trajectories", "evaluate_reconstruction",
    "load_points", "mask_metrics", "matching_time_indices", "psnr", "recon_metrics", "save_png",
    "sequence_mask_metrics", "ssim", "umeyama", "visible_mask",
]
