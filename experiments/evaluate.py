"""Evaluations done on a finished run's folder, in the worker that ran it (:data:`EVALUATORS`).

Each takes (RunSpec, run folder) and returns a dict merged into the run's metrics. ATE needs no
evaluator: ``rosejax.run`` already writes ``ate_sim3_cm`` into metrics.json when the sequence
has ground truth (:func:`rosejax.eval.compute_ate`, Sim(3), evo's association).
"""

from __future__ import annotations

import os
import platform
from pathlib import Path


#: metrics.json ``mode`` of runs whose map has the sensor's (metric) scale (rosejax.pipeline.context.MODES)
METRIC_MODE = "RGB-D"


def _reconstruction_file(run_dir: Path) -> Path:
    """mesh.ply (the TSDF mesh, NICE-SLAM's protocol samples it) when the run wrote one, else
    the Gaussian centres of gaussians.ply as a point cloud."""
    mesh = run_dir / "mesh.ply"
    return mesh if mesh.is_file() else run_dir / "gaussians.ply"


def recon(spec, run_dir: Path) -> dict:
    """:func:`recon_metrics`; a failure of the evaluation alone (no GT cloud, ...) is returned as
    ``recon_error`` (one line) so that the run's ATE still counts."""
    from experiments.runner import one_line

    try:
        return recon_metrics(spec, run_dir)
    except Exception as err:  # reported in the reconstruction cells only
        return {"recon_error": one_line(f"{type(err).__name__}: {err}" if not isinstance(err, FileNotFoundError)
                                        else str(err))}


def recon_metrics(spec, run_dir: Path) -> dict:
    """Accuracy / completion (cm) / completion ratio (%) of the run's map against the GT cloud
    ``spec.eval_options["gt_cloud"]`` (NICE-SLAM's protocol, :mod:`rosejax.eval.recon`): the map
    (in the frame of the run's trajectory.txt) mapped by the Sim(3) that aligns the estimated
    camera poses onto GT's (:func:`rosejax.eval.recon.map_alignment`); the GT cloud culled to
    what the GT cameras see (the sequence's calibration, else the run's estimated intrinsics).
    An RGB-D run (metrics.json ``mode``) is metric: aligned with scale 1."""
    import json

    from rosejax.eval.recon import evaluate_reconstruction
    from rosejax.io import open_sequence, read_calibration, read_tum_trajectory

    opts = spec.eval_options
    gt_cloud = opts.get("gt_cloud")
    if not gt_cloud or not Path(gt_cloud).is_file():
        raise FileNotFoundError(f"reconstruction: no ground-truth cloud ({gt_cloud or 'none given'})")
    seq = open_sequence(spec.sequence)
    gt = seq.gt_trajectory()
    if gt is None:
        raise ValueError(f"reconstruction: {spec.sequence} has no ground-truth trajectory")
    est = read_tum_trajectory(run_dir / "trajectory.txt")
    calib = seq.calibration or read_calibration(run_dir / "intrinsics.json")
    metrics_file = run_dir / "metrics.json"
    metric = metrics_file.is_file() and json.loads(metrics_file.read_text()).get("mode") == METRIC_MODE
    rec_file = _reconstruction_file(run_dir)
    res = evaluate_reconstruction(gt_cloud, rec_file, samples=int(opts.get("samples", 200_000)),
                                  threshold=float(opts.get("threshold", 0.05)), cull_trajectory=gt,
                                  intrinsics=calib, align_poses=(gt, est), align_scale=not metric)
    return {"recon_accuracy_cm": res.accuracy_cm, "recon_completion_cm": res.completion_cm,
            "recon_completion_ratio_pct": res.completion_ratio_pct, "recon_source": rec_file.name,
            "recon_gt_points": res.n_gt, "recon_points": res.n_rec, "recon_sim3_scale": res.sim3[2]}


def device(spec, run_dir: Path) -> dict:
    """Where the run ran: JAX's default device, the host and its CPU count."""
    import jax

    d = jax.devices()[0]
    return {"device": f"{d.platform}:{getattr(d, 'device_kind', '?')}", "host": platform.node(),
            "cpus": os.cpu_count()}


EVALUATORS = {"recon": recon, "device": device}
