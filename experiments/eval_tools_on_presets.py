"""Exercise the evaluation CLI on every synthetic preset (the numbers in issue 3's note).

For each preset: write it with the generator CLI; ATE of a known-error estimate (GT positions
plus 1 cm Gaussian noise per axis, then mapped by a Sim(3) with scale 0.5: the Sim(3)-aligned
ATE must come out a little under sqrt(3) x 1 cm = 1.73 cm, the scale near 2);
reconstruction of a TSDF mesh fused from the GT depth off the dynamic masks against
static_cloud.ply; mask metrics of the GT masks dilated by 2 px against the GT masks.

    python experiments/eval_tools_on_presets.py [--out /tmp/presets]
"""

import argparse
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from rosejax.io import read_tum_trajectory, write_tum_trajectory
from rosejax.io.trajectory import Trajectory
from rosejax.backend.mesh import tsdf_fusion

PY = sys.executable


def run(*args):
    out = subprocess.run([PY, "-m", *args], capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed:\n{out.stderr}")
    return out.stdout


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="/tmp/rosejax_presets")
    ap.add_argument("--presets", nargs="*", default=["static", "walker", "moved", "crowd", "demo"])
    args = ap.parse_args()
    root = Path(args.out)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for preset in args.presets:
        seq = root / preset
        if not seq.exists():
            run("rosejax.data.synthetic", str(seq), "--preset", preset)
        gt = read_tum_trajectory(seq / "groundtruth.txt")
        # a known-error estimate: Sim(3) of GT (scale 0.5) with 1 cm noise in GT units
        noisy = gt.c2w.copy()
        noisy[:, :3, 3] += rng.normal(0, 0.01, noisy[:, :3, 3].shape)
        a = np.radians(30)
        R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        S = np.eye(4)
        S[:3, :3], S[:3, 3] = 0.5 * R, [1.0, -2.0, 0.3]
        est = S @ noisy
        est[:, :3, :3] /= 0.5  # keep rotations orthonormal
        write_tum_trajectory(root / f"{preset}_est.txt", Trajectory(gt.timestamps, est))
        ate = json.loads(run("rosejax.eval", "ate", str(seq / "groundtruth.txt"), str(root / f"{preset}_est.txt"), "--json"))
        # reconstruction: TSDF of GT depth off the masks, every 4th frame, 2 cm voxels
        frames = sorted((seq / "depth").glob("*.png"))[::4]
        stems = [f.stem for f in frames]
        depth = np.stack([cv2.imread(str(f), cv2.IMREAD_UNCHANGED) / 5000.0 for f in frames])
        masks = np.stack([cv2.imread(str(seq / "masks" / f"{s}.png"), cv2.IMREAD_GRAYSCALE) > 127 for s in stems])
        meta = json.loads((seq / "meta.json").read_text())
        K = np.array(meta["intrinsics"]["K"]) if "K" in meta["intrinsics"] else None
        if K is None:
            i = meta["intrinsics"]
            K = np.array([[i["fx"], 0, i["cx"]], [0, i["fy"], i["cy"]], [0, 0, 1]])
        idx = [list(np.round(gt.timestamps, 6)).index(round(float(s), 6)) for s in stems]
        mesh = tsdf_fusion(depth, gt.c2w[idx], K, 0.02, valid=~masks)
        mesh.export(root / f"{preset}_mesh.ply")
        rec = json.loads(run("rosejax.eval", "recon", str(seq / "static_cloud.ply"), str(root / f"{preset}_mesh.ply"),
                             "--json"))
        # masks: GT dilated by 2 px vs GT
        pred = root / f"{preset}_masks_dilated"
        pred.mkdir(exist_ok=True)
        for m in sorted((seq / "masks").glob("*.png")):
            cv2.imwrite(str(pred / m.name), cv2.dilate(cv2.imread(str(m), cv2.IMREAD_GRAYSCALE), np.ones((5, 5), np.uint8)))
        mk = json.loads(run("rosejax.eval", "masks", str(seq / "masks"), str(pred), "--json"))
        print(f"{preset:7s} ATE rmse {ate['rmse_m'] * 100:.2f} cm (n={ate['n_pairs']}, scale {ate['scale']:.4f}) | "
              f"TSDF mesh acc {rec['accuracy_cm']:.2f} cm comp {rec['completion_cm']:.2f} cm "
              f"ratio {rec['completion_ratio_pct']:.1f} % | dilated-mask IoU {mk.get('mean_iou', mk.get('iou', float('nan'))):.3f}",
              flush=True)


if __name__ == "__main__":
    main()
