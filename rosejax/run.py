"""Monocular (or RGB-D) Gaussian-splatting SLAM on a video.

    python -m rosejax.run SEQ_DIR [--config FILE.yaml] [--out DIR] [--set key=value ...]
    python -m rosejax.run --demo [--out DIR]
    python -m rosejax.run SEQ_DIR --out DIR --resume      (continue a stopped run, same arguments)

SEQ_DIR: a TUM / Bonn / Wild-SLAM folder, an image folder or a video file. Outputs (default
``runs/<sequence name>/``), all written into a temporary folder that is renamed at the end:
trajectory.txt (TUM, camera-to-world, every input frame), intrinsics.json (input resolution),
gaussians.ply, keyframes.txt, frames.txt, masks/<stem>.png (255 = dynamic), masks_overlay.jpg, mesh.ply,
config.yaml, log.txt, metrics.json (ATE when the sequence has ground truth).

Stop and resume: SIGINT (Ctrl-C) or SIGTERM stops the run at the next frame with a checkpoint
of its whole state in the hidden sibling ``.<DIR name>.checkpoint/`` (also written every
``run.checkpoint_every`` keyframes and before each back-end stage) and exits with 130 / 143,
writing no output folder; ``--resume`` continues from the checkpoint (refused, exit 2, when it
was made with another sequence, config or code) to the outputs an uninterrupted run writes. A
second signal aborts at once. See rosejax/pipeline/checkpoint.py.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from rosejax.config import load_config, save_config
from rosejax.errors import InputError, cli_main
from rosejax.io.atomic import atomic_directory

DEMO_FRAMES = 48
#: the mesh fuses rendered depth up to this multiple of the median keyframe depth
MESH_MAX_DEPTH = 4.0
#: attempts at doubling the TSDF voxel when the volume would be too large
MESH_RETRIES = 4


def _progress_bar(enabled: bool):
    if not enabled:
        return None, lambda: None
    from tqdm import tqdm

    bar = {"bar": None, "loss": float("nan")}

    def update(i, n, info):
        if bar["bar"] is None:
            bar["bar"] = tqdm(total=n, initial=i, unit="frame", dynamic_ncols=True, file=sys.stderr)
        bar["bar"].n = i + 1
        if info["loss"] == info["loss"]:  # frames without photometric tracking report NaN: keep the last
            bar["loss"] = info["loss"]
        bar["bar"].set_postfix(loss=f"{bar['loss']:.4f}", kf=info["keyframes"], gs=info["gaussians"], refresh=False)
        bar["bar"].refresh()

    def close():
        if bar["bar"] is not None:
            bar["bar"].close()

    return update, close


def write_outputs(result, cfg: dict, out: Path, log_lines: list[str], extra: dict | None = None, log=None) -> dict:
    """Write every output into a temporary sibling of ``out`` and rename it into place. The
    writing is timed into the run's time budget (write_mesh, write_files, write_report; the total
    with it), whose line ``log`` gets (default: appended to ``log_lines``)."""
    from rosejax.io import Trajectory, write_tum_trajectory
    from rosejax.io.calibration import Calibration, write_calibration_json
    from rosejax.backend.mesh import tsdf_fusion
    from rosejax.io.ply import write_gaussians_ply
    from rosejax.pipeline.outputs import frame_status, loss_metrics
    import jax

    from rosejax.pipeline.context import budget_table

    seq = result.sequence
    out = Path(out)
    written: dict[str, float] = {}  # the writing's seconds per part
    t_part = time.perf_counter()

    def part_done(name: str) -> None:
        nonlocal t_part
        now = time.perf_counter()
        written[name] = written.get(name, 0.0) + now - t_part
        t_part = now

    def budget() -> tuple[dict, str]:
        timings = {**result.timings, **written, "total": result.timings["total"] + sum(written.values())}
        return budget_table(timings, len(seq), "time budget with the outputs written")

    with atomic_directory(out) as tmp:
        n = len(seq)
        # every input frame gets a pose: a frame that could not be read takes its predecessor's
        c2w_all = np.tile(np.eye(4), (n, 1, 1))
        ok_idx = np.flatnonzero(result.frame_ok)
        for k, i in enumerate(ok_idx):
            c2w_all[i] = result.trajectory.c2w[k]
        last = c2w_all[ok_idx[0]]
        for i in range(n):
            if result.frame_ok[i]:
                last = c2w_all[i]
            else:
                c2w_all[i] = last
        write_tum_trajectory(tmp / "trajectory.txt", Trajectory(seq.timestamps, c2w_all))
        nw, nh = seq.native_size
        cam = result.camera.scaled(nw, nh)
        write_calibration_json(tmp / "intrinsics.json", Calibration(float(cam.fx), float(cam.fy), float(cam.cx),
                                                                    float(cam.cy), nw, nh))
        pool = result.pool
        idx = np.flatnonzero(np.asarray(pool.active))
        g = jax.tree_util.tree_map(lambda x: x[idx], pool.gaussians)
        write_gaussians_ply(tmp / "gaussians.ply", g)
        (tmp / "keyframes.txt").write_text(
            "# frame_index timestamp stem\n"
            + "".join(f"{k} {seq.timestamps[k]:.6f} {seq.stems[k]}\n" for k in result.keyframes))
        status = frame_status(result)  # tracked / relocalised / lost / unread
        (tmp / "frames.txt").write_text(
            "# frame_index timestamp stem tracked status\n"
            + "".join(f"{i} {seq.timestamps[i]:.6f} {seq.stems[i]} {int(result.frame_ok[i])} {status[i]}\n"
                      for i in range(n)))
        (tmp / "masks").mkdir()
        for i, stem in enumerate(seq.stems):
            m = result.masks.get(i)
            img = np.zeros((nh, nw), np.uint8) if m is None else cv2.resize(
                m.astype(np.uint8) * 255, (nw, nh), interpolation=cv2.INTER_NEAREST)
            cv2.imwrite(str(tmp / "masks" / f"{stem}.png"), img)
        if result.semantics:
            (tmp / "semantics").mkdir()
            for k, pic in zip(result.keyframes, result.semantics):
                big = cv2.resize(pic, (nw, nh), interpolation=cv2.INTER_NEAREST)
                cv2.imwrite(str(tmp / "semantics" / f"{seq.stems[k]}.png"), cv2.cvtColor(big, cv2.COLOR_RGB2BGR))
        part_done("write_files")
        if cfg["mesh"]["enabled"]:
            valid = result.kf_depths > 0
            med = float(np.median(result.kf_depths[valid])) if valid.any() else 1.0
            voxel = cfg["mesh"]["voxel"] * med
            for _ in range(MESH_RETRIES):
                try:
                    mesh = tsdf_fusion(result.kf_depths, result.kf_c2w, np.asarray(result.camera.K, np.float64),
                                       voxel_size=voxel, max_depth=MESH_MAX_DEPTH * med)
                    break
                except InputError as err:  # a scene far larger than its median depth: coarser voxels
                    if "exceeds" not in str(err):
                        raise
                    voxel *= 2
            else:
                raise InputError(f"mesh: the scene is too large for a TSDF at {voxel:.3g} voxels; set mesh.enabled=false")
            mesh.export(tmp / "mesh.ply")
            part_done("write_mesh")
        save_config(cfg, tmp / "config.yaml")
        metrics = dict(mode=result.mode, focal_source=result.focal_source, frames=n,
                       frames_tracked=int(result.frame_ok.sum()), keyframes=len(result.keyframes),
                       gaussians=int(len(idx)), tracking_failures=len(result.failures), **loss_metrics(result),
                       fx=float(cam.fx), fy=float(cam.fy), models=result.models,
                       timings={k: round(v, 2) for k, v in result.timings.items()})
        if seq.has_gt:
            from rosejax.eval import compute_ate

            gt = seq.gt_trajectory()
            ok = np.asarray(result.frame_ok, bool)  # the tracked frames: a lost frame has no pose
            r = compute_ate(gt, Trajectory(seq.timestamps[ok], c2w_all[ok]), align="sim3")
            metrics["ate_sim3_cm"] = round(float(np.sqrt(np.mean(r.errors_m**2)) * 100), 3)
            metrics["ate_pairs"] = int(len(r.errors_m))
            metrics["ate_scale"] = round(r.scale, 5)
            if not ok.all():  # also over every frame, an untracked one at the last tracked pose (trajectory.txt)
                r_all = compute_ate(gt, Trajectory(seq.timestamps, c2w_all), align="sim3")
                metrics["ate_sim3_cm_all_frames"] = round(float(np.sqrt(np.mean(r_all.errors_m**2)) * 100), 3)
        metrics["feature_provider"] = result.feature_provider
        dyn = [result.masks[i].mean() for i in range(n) if i in result.masks]
        metrics["mask_mean_dynamic"] = round(float(np.mean(dyn)), 4) if dyn else 0.0
        if result.frame_ms.get("mask"):
            metrics["mask_ms_median"] = round(float(np.median(result.frame_ms["mask"])), 1)
        if seq.has_gt_masks:
            from rosejax.eval.masks import sequence_mask_metrics

            pairs = [(result.masks[i], seq.load_mask(i)) for i in range(n) if i in result.masks]
            pairs = [(p, g) for p, g in pairs if g is not None]
            if pairs:
                mm = sequence_mask_metrics([p for p, _ in pairs], [g for _, g in pairs])
                metrics.update({f"mask_{k}": round(mm[k], 4) for k in ("mean_iou", "mean_precision", "mean_recall")})
        metrics.update(extra or {})
        mask_lines = ["", "# motion masks per frame: frame dynamic_fraction evidence track long_term_keyframe refs "
                      "backfilled ms"]
        mask_lines += [f"mask {d['frame']} {d['dynamic']:.4f} {d.get('evidence', 0):.4f} {d.get('track', 0):.4f} "
                       f"{d.get('long_term', -1)} {d.get('refs', 0)} {d.get('backfilled', 0)} {d['ms']:.1f}"
                       for d in result.mask_log]

        def finish_metrics() -> None:  # the budget so far: metrics.json, the log's last line, log.txt
            part_done("write_files")
            table, line = budget()
            metrics.update(seconds_total=table["total"]["s"], seconds_per_frame=round(table["total"]["s"] / n, 3),
                           time_budget=table)
            (tmp / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
            (tmp / "log.txt").write_text("\n".join(log_lines + [f"{time.strftime('%H:%M:%S')} {line}"] + mask_lines)
                                         + "\n")

        finish_metrics()  # the report reads them
        from rosejax.report import finish_run  # report.html + preview/: a failure warns, never fails the run
        finish_run(tmp, result, title=out.name)
        part_done("write_report")
        finish_metrics()  # again, with the report's time
        line = budget()[1]
        (log or log_lines.append)(line)
    return metrics


def _checkpointer(args, seq, seq_dir, cfg: dict, out: Path, lines: list, log):
    """The run's Checkpointer; ``--resume``: with the checkpoint it continues from (none, or one of
    another sequence / config / code -> InputError)."""
    from rosejax.pipeline import checkpoint

    folder = checkpoint.checkpoint_dir(out)
    fp = checkpoint.Fingerprint.of(checkpoint.sequence_id(seq_dir, args.demo, len(seq)), len(seq), cfg)
    ck = checkpoint.Checkpointer(folder, fp, every=int(cfg["run"]["checkpoint_every"]), log_lines=lines)
    if args.resume:
        ck.resume = checkpoint.load_for(folder, fp)
        lines[:0] = list(ck.resume.log_lines)
    elif (folder / checkpoint.INFO_FILE).is_file():
        log(f"note: {folder} holds a checkpoint of an earlier run; this run starts over and replaces it "
            "(--resume continues it)")
    return ck


@cli_main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rosejax.run", description=__doc__.splitlines()[0])
    ap.add_argument("seq", nargs="?", help="sequence folder or video file")
    ap.add_argument("--demo", action="store_true", help="run on the embedded synthetic demo sequence")
    ap.add_argument("--config", help="YAML config (package defaults + inherit_from)")
    ap.add_argument("--out", help="output folder (default runs/<sequence name>)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override one config value")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    ap.add_argument("--record", metavar="DIR", help="save each back-end stage's input state in DIR (python -m "
                    "rosejax.replay DIR/<stage>.pkl reruns one)")
    ap.add_argument("--resume", action="store_true", help="continue a stopped or killed run into --out from its "
                    "checkpoint (the same sequence, --config and --set)")
    ap.add_argument("--viz", choices=("rerun",), help="also record OUT/run.rrd for rerun's viewer "
                    "(pip install 'rosejax[viz]'; python -m rosejax.viz OUT --connect URL streams one)")
    args = ap.parse_args(argv)
    from rosejax import heap

    heap.limit_arenas()  # before JAX and onnxruntime start their threads
    from rosejax import xla_cache

    # compiled programs from the last run on this host (ROSEJAX_XLA_CACHE=0: off); with them on
    # disk, the back end drops each stage's programs from memory before the next (heap.release_compiled)
    cached = xla_cache.enable() is not None
    if args.viz:  # before the run, not after it: a missing extra is one line, at once
        from rosejax.viz import require_rerun

        require_rerun()
    if args.demo == bool(args.seq):
        raise InputError("expected a sequence folder or --demo (not both)")
    cfg = load_config(args.config, args.set)
    from rosejax.config.validate import validate_config
    from rosejax.pipeline import checkpoint
    from rosejax.pipeline.context import open_configured
    from rosejax.pipeline.driver import run_slam

    validate_config(cfg)
    lines: list[str] = []

    def log(msg: str) -> None:
        stamp = time.strftime("%H:%M:%S")
        lines.append(f"{stamp} {msg}")
        print(msg, file=sys.stderr, flush=True)

    tmpdir = None
    try:
        if args.demo:
            from rosejax.data.synthetic import generate_to_dir

            tmpdir = tempfile.mkdtemp(prefix="rosejax-demo-")
            seq_dir = Path(tmpdir) / "demo"
            generate_to_dir(seq_dir, "demo", frames=DEMO_FRAMES, size=tuple(cfg["data"]["size"] or (320, 240)))
            log(f"generated the synthetic demo sequence ({DEMO_FRAMES} frames) in {seq_dir}")
        else:
            seq_dir = Path(args.seq)
            if not seq_dir.exists():
                raise InputError(f"{seq_dir}: no such file or folder")
        seq = open_configured(seq_dir, cfg)
        log(f"sequence {seq.name}: {len(seq)} frames, {seq.native_size[0]}x{seq.native_size[1]} "
            f"-> working {seq.size[0]}x{seq.size[1]}, format {seq.format}"
            + (", calibration given" if seq.calibration is not None else ", no calibration (self-calibrating)"))
        out = Path(args.out) if args.out else Path("runs") / seq.name
        ckpt = _checkpointer(args, seq, seq_dir, cfg, out, lines, log)
        update, close = _progress_bar(not args.quiet and sys.stderr.isatty())
        with checkpoint.StopSignals(log) as ckpt.stop:
            try:
                result = run_slam(seq, cfg, log=log, progress=update, record=args.record, checkpoints=ckpt,
                                  release_compiled=cached)
            except checkpoint.Stopped as stop:
                close()
                again = "python -m rosejax.run " + shlex.join([a for a in (sys.argv[1:] if argv is None else argv)
                                                               if a != "--resume"] + ["--resume"])
                print(f"{stop}; continue with: {again if len(again) <= 300 else 'the same command and --resume'}",
                      file=sys.stderr, flush=True)
                return stop.exit_code
            finally:
                close()
            ckpt.stop.abort_on_signal()  # while the outputs are written: a signal aborts (nothing is left)
            metrics = write_outputs(result, cfg, out, lines, log=log)
        ckpt.remove()
    finally:
        if tmpdir is not None:
            shutil.rmtree(tmpdir, ignore_errors=True)
    if args.viz:
        from rosejax.viz import record_run

        print(f"wrote {record_run(out)} (open with: rerun {out}/run.rrd)")
    summary = ", ".join(f"{k} {metrics[k]}" for k in ("frames_tracked", "keyframes", "gaussians", "fx",
                                                        "seconds_per_frame", "ate_sim3_cm") if k in metrics)
    print(f"wrote {out}/ ({summary})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
