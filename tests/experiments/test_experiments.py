"""experiments/: the runner (pool, Ray, cache, failures) and the tables.

Real rosejax runs on two tiny synthetic sequences (12 frames, 96 x 72, --quick settings): the
ablation variant (a) on each, once by the local pool (with a missing sequence beside them) and
once on a local Ray; the rest of the tests build tables from made-up outcomes.
"""

import csv
import json
import sys

import numpy as np
import pytest

from experiments import ablation, common, paper
from experiments.datasets import Sequence, cut_sequence, find_sequences
from experiments.runner import CODE_VERSION_ENV, Outcome, RunSpec, code_version, one_line, spec_key
from experiments.tables import Table, average, cell, write_tables

FRAMES, SIZE = 12, (96, 72)


@pytest.fixture(scope="module")
def seqs(tmp_path_factory):
    from rosejax.data.synthetic import generate_to_dir

    root = tmp_path_factory.mktemp("seqs")
    generate_to_dir(root / "static", "static", frames=FRAMES, size=SIZE)
    generate_to_dir(root / "walker", "walker", frames=FRAMES, size=SIZE)
    return root


@pytest.fixture(scope="module")
def pinned_version():
    # other engineers edit rosejax/ while the tests run: pin the code version of the keys
    mp = pytest.MonkeyPatch()
    mp.setenv(CODE_VERSION_ENV, code_version())
    yield
    mp.undo()


def _read_csv(path):
    with open(path, newline="") as f:
        return list(csv.reader(f))


def _ablation_args(seqs, cache, out, *names, extra=()):
    args = ["--quick", "--variants", "a", "--cache", str(cache), "--out", str(out), *extra]
    for n in names:
        args += ["--sequence", f"{n}={seqs / n}"]
    return args


@pytest.fixture(scope="module")
def pool_run(seqs, pinned_version, tmp_path_factory):
    """The pool's ablation table over static, walker and a missing folder (2 real runs)."""
    base = tmp_path_factory.mktemp("pool")
    cache, out = base / "cache", base / "out"
    argv = _ablation_args(seqs, cache, out, "static", "walker", "ghost", extra=["--jobs", "2"])
    assert ablation.main(argv) == 0
    return cache, out, argv


@pytest.mark.compiled
def test_pool_writes_the_table_and_reports_the_failed_run(pool_run):
    cache, out, _ = pool_run
    rows = _read_csv(out / "ablation.csv")
    assert rows[0] == ["Variant", "static", "walker", "ghost", "Avg. (ours)", "Avg. (paper)"]
    assert len(rows) == 2 and rows[1][0] == ablation.VARIANTS["a"][0]
    static, walker, ghost, avg, published = rows[1][1:]
    float(static), float(walker)  # numbers (ATE in cm)
    assert ghost.startswith("failed:") and "no such sequence folder" in ghost
    assert avg.endswith("(2 of 3)") and published == "n/a"
    md = (out / "ablation.md").read_text()
    assert "| (a) w/o long-term keyframe" in md and "failed:" in md and paper.SOURCE in md
    assert len(list((cache / "runs").glob("*/result.json"))) == 2
    assert len(list((cache / "runs").glob("*/failed.json"))) == 1


@pytest.mark.compiled
def test_second_invocation_takes_every_run_from_the_cache(pool_run, capsys):
    cache, out, argv = pool_run
    before = {p: p.stat().st_mtime_ns for p in (cache / "runs").glob("*/result.json")}
    table = (out / "ablation.csv").read_text()
    capsys.readouterr()
    assert ablation.main(argv) == 0
    err = capsys.readouterr().err
    assert "3 runs: 2 from the cache" in err and "1 to run" in err  # only the failed one is retried
    after = {p: p.stat().st_mtime_ns for p in (cache / "runs").glob("*/result.json")}
    assert after == before
    assert (out / "ablation.csv").read_text() == table


@pytest.mark.compiled
def test_local_ray_gives_the_same_table_as_the_pool(seqs, pool_run, tmp_path):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        argv = _ablation_args(seqs, tmp_path / "cache", tmp_path / "out", "static", "walker", "ghost",
                              extra=["--ray", "local"])
        assert ablation.main(argv) == 0
    finally:
        ray.shutdown()
    _, pool_out, _ = pool_run
    assert (tmp_path / "out" / "ablation.csv").read_text() == (pool_out / "ablation.csv").read_text()
    assert (tmp_path / "out" / "ablation.md").read_text() == (pool_out / "ablation.md").read_text()
    assert len(list((tmp_path / "cache" / "runs").glob("*/result.json"))) == 2


def test_ray_missing_is_one_line(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    argv = ["--quick", "--ray", "local", "--cache", str(tmp_path / "c"), "--out", str(tmp_path / "o"),
            "--sequence", f"x={tmp_path}"]
    assert ablation.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "pip install 'rosejax[ray]'" in err
    assert not (tmp_path / "o").exists()


# --- the Bonn reconstruction -------------------------------------------------------------------


def _sim3_run_folder(seq_dir, run_dir, r, t, s, mode="monocular", noise_m=0.0, noise_deg=0.0, seed=0):
    """A run folder as rosejax.run leaves it (trajectory.txt, gaussians.ply, intrinsics.json,
    metrics.json) whose trajectory and map are the sequence's GT poses (plus tracking noise) and
    GT cloud in the estimate's frame p_est = R^T (p_gt - t) / s."""
    import equinox as eqx
    import jax.numpy as jnp
    from scipy.spatial.transform import Rotation

    from rosejax.eval import load_points
    from rosejax.io import open_sequence, write_tum_trajectory
    from rosejax.io.calibration import write_calibration_json
    from rosejax.io.ply import write_gaussians_ply
    from rosejax.io.trajectory import Trajectory
    from tests.helpers import random_gaussians

    seq = open_sequence(seq_dir)
    gt = seq.gt_trajectory()
    rng = np.random.default_rng(seed)
    c2w = gt.c2w.copy()
    c2w[:, :3, 3] += noise_m * rng.normal(size=(len(gt), 3))
    c2w[:, :3, :3] = (Rotation.from_rotvec(np.radians(noise_deg) * rng.normal(size=(len(gt), 3)) / np.sqrt(3))
                      * Rotation.from_matrix(c2w[:, :3, :3])).as_matrix()
    est = c2w.copy()
    est[:, :3, :3] = r.T @ c2w[:, :3, :3]
    est[:, :3, 3] = (c2w[:, :3, 3] - t) @ r / s
    run_dir.mkdir(parents=True)
    write_tum_trajectory(run_dir / "trajectory.txt", Trajectory(gt.timestamps, est))
    cloud = (load_points(seq_dir / "static_cloud.ply") - t) @ r / s
    g = eqx.tree_at(lambda x: x.means, random_gaussians(len(cloud)), jnp.asarray(cloud, jnp.float32))
    write_gaussians_ply(run_dir / "gaussians.ply", g)
    write_calibration_json(run_dir / "intrinsics.json", seq.calibration)
    (run_dir / "metrics.json").write_text(json.dumps({"mode": mode}))
    return RunSpec(str(seq_dir), "walker", evaluate=("recon",),
                   eval_options={"gt_cloud": str(seq_dir / "static_cloud.ply"), "samples": 0})


def test_recon_of_a_run_whose_map_is_a_sim3_of_the_gt_cloud(seqs, tmp_path):
    """The Bonn stand-ins' 481 cm: the synthetic walker's 12-frame path is nearly a line, and the
    ATE's alignment (positions only) turned the map about it. A run folder whose map and poses are
    a known Sim(3) of GT (exact, then with a few mm of tracking noise) must score ~0."""
    from scipy.spatial.transform import Rotation

    from experiments import evaluate

    r = Rotation.from_euler("zyx", [30, -50, 110], degrees=True).as_matrix()
    t, s = np.array([0.7, -1.1, 1.9]), 0.4
    res = evaluate.recon_metrics(_sim3_run_folder(seqs / "walker", tmp_path / "exact", r, t, s), tmp_path / "exact")
    assert res["recon_accuracy_cm"] < 0.05 and res["recon_completion_cm"] < 0.05  # float32 PLY, TUM text
    assert res["recon_completion_ratio_pct"] == 100.0 and res["recon_sim3_scale"] == pytest.approx(s)
    spec = _sim3_run_folder(seqs / "walker", tmp_path / "noisy", r, t, s, noise_m=0.002, noise_deg=0.2, seed=3)
    res = evaluate.recon(spec, tmp_path / "noisy")
    assert res["recon_accuracy_cm"] < 5.0 and res["recon_completion_ratio_pct"] > 80.0, res
    # an RGB-D run is metric: aligned with scale 1 (a scale fitted to a 15 cm path is off by tens of %)
    spec = _sim3_run_folder(seqs / "walker", tmp_path / "rgbd", r, t, 1.0, mode="RGB-D", noise_m=0.002, seed=3)
    res = evaluate.recon(spec, tmp_path / "rgbd")
    assert res["recon_sim3_scale"] == 1.0 and res["recon_accuracy_cm"] < 2.0, res


@pytest.mark.compiled
def test_bonn_on_a_tiny_rgbd_walker_gives_a_plausible_reconstruction(seqs, pinned_version, tmp_path):
    """A real run (12 frames, 96 x 72, --quick, the sensor's depth) through experiments.bonn: its
    Gaussian centres are within a few cm of the walker's static cloud."""
    from experiments import bonn

    argv = ["--quick", "--set", "prior.depth=sensor", "--sequence", f"walker={seqs / 'walker'}",
            "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "out")]
    assert bonn.main(argv) == 0
    rows = {r[0]: r[1:] for r in _read_csv(tmp_path / "out" / "bonn_recon.csv")}
    acc, comp, ratio = (float(x) for x in rows["rosejax: walker"])
    assert acc < 6.0 and comp < 8.0 and ratio > 50.0, (acc, comp, ratio)


# --- keys, sequences, tables (no runs) ---------------------------------------------------------


def test_keys_follow_sequence_config_seed_and_code(seqs):
    s = RunSpec(str(seqs / "static"), "static", overrides=("mapping.iters=5",))
    k = spec_key(s, "v1")
    assert spec_key(s, "v1") == k
    assert spec_key(RunSpec(str(seqs / "static"), "other label", overrides=("mapping.iters=5",)), "v1") == k
    assert spec_key(s, "v2") != k
    assert spec_key(RunSpec(str(seqs / "static"), "static", overrides=("mapping.iters=6",)), "v1") != k
    assert spec_key(RunSpec(str(seqs / "static"), "static", overrides=("mapping.iters=5",), seed=1), "v1") != k
    assert spec_key(RunSpec(str(seqs / "walker"), "static", overrides=("mapping.iters=5",)), "v1") != k
    cfg = str(ablation.ABLATION_DIR / "no_long_term.yaml")
    assert spec_key(RunSpec(str(seqs / "static"), "static", config_file=cfg, overrides=("mapping.iters=5",)),
                    "v1") != k
    v = code_version()
    assert "+" in v and v == code_version()


def test_find_and_cut_sequences(seqs, tmp_path):
    root = tmp_path / "root"
    for name in ("rgbd_dataset_freiburg3_walking_xyz", "x/rgbd_dataset_freiburg3_sitting_static", "rgbd_bonn_crowd"):
        (root / name).mkdir(parents=True)
        (root / name / "rgb.txt").write_text("# rgb\n")
    from experiments import bonn, tum

    found = find_sequences(root, tum.SEQUENCES)
    assert set(found) == {"walking_xyz", "sitting_static"}
    assert set(find_sequences(root, bonn.SEQUENCES)) == {"crowd"}
    cut = cut_sequence(seqs / "walker", 5, tmp_path / "cache")
    assert cut.name == "walker" and cut_sequence(seqs / "walker", 5, tmp_path / "cache") == cut
    from rosejax.io import open_sequence

    seq = open_sequence(cut)
    assert len(seq) == 5 and seq.has_gt and seq.n_gt == 5 and seq.has_depth
    # --quick's spread: one frame in 2 of the first 10; a sequence of exactly N frames is kept whole
    every2 = open_sequence(cut_sequence(seqs / "walker", 5, tmp_path / "cache", spread=2))
    full = open_sequence(seqs / "walker")
    assert list(every2.stems) == list(full.stems[:10:2]) and every2.has_gt and every2.has_depth
    assert cut_sequence(seqs / "walker", FRAMES, tmp_path / "cache", spread=2) == \
        cut_sequence(seqs / "walker", FRAMES, tmp_path / "cache")


def _outcome(label, variant="default", ate=None, error="", seed=0, **metrics):
    spec = RunSpec(f"/x/{label}", label, variant, seed=seed)
    if error:
        return Outcome(spec, "k", "failed", {}, error)
    return Outcome(spec, "k", "ok", {"ate_sim3_cm": ate, **metrics} if ate is not None else dict(metrics))


def test_cells_average_seeds_and_report_failures():
    assert cell([_outcome("s", ate=1.0), _outcome("s", ate=3.0, seed=1)], "ate_sim3_cm")[0] == "2.00 ± 1.41"
    assert cell([_outcome("s", ate=1.0), _outcome("s", error="boom")], "ate_sim3_cm")[0] == "1.00 (1 of 2 failed)"
    assert cell([_outcome("s", error="boom")], "ate_sim3_cm") == ("failed: boom", None)
    assert cell([_outcome("s")], "ate_sim3_cm")[0] == "n/a (no GT)"
    assert average([1.0, None, 2.0]) == "1.50 (2 of 3)" and average([None]) == "n/a"
    assert one_line("Traceback\n  x\nValueError: a | b\n") == "ValueError: a / b"


def test_tum_table_has_the_papers_layout_and_numbers(tmp_path):
    from experiments import tum

    seqs = [Sequence(n, f"/x/{n}") for n in tum.SEQUENCES]
    outs = [_outcome("walking_xyz", ate=1.5), _outcome("walking_rpy", error="rosejax.run exit 2: bad")]
    t = common.ate_table(tum.TITLE, seqs, outs, paper.TUM_ATE_CM, paper.TUM_ATE_AVG_CM, ["note"], [0])
    assert t.columns == ["Method"] + list(tum.SEQUENCES) + ["Avg."]
    published = dict(zip(t.columns, t.rows[0]))
    assert published["walking_xyz"] == "1.20" and published["walking_rpy"] == "2.70"
    assert published["walking_halfsphere"] == "n/a" and published["Avg."] == "1.30"
    ours = dict(zip(t.columns, t.rows[1]))
    assert ours["walking_xyz"] == "1.50" and ours["walking_rpy"] == "failed: rosejax.run exit 2: bad"
    assert ours["sitting_rpy"] == "n/a" and ours["Avg."] == "1.50 (1 of 8)"
    paths = write_tables(tmp_path, "tum", [t], ["# pre"])
    assert [p.name for p in paths] == ["tum.md", "tum.csv"]
    assert _read_csv(tmp_path / "tum.csv")[0] == t.columns


def test_bonn_recon_table_beside_the_papers_numbers(tmp_path):
    from experiments import bonn

    seqs = [Sequence("a", "/x/a", "stand-in"), Sequence("b", "/x/b", "stand-in")]
    outs = [_outcome("a (stand-in)", ate=1.0, recon_accuracy_cm=2.0, recon_completion_cm=3.0,
                     recon_completion_ratio_pct=50.0),
            _outcome("b (stand-in)", ate=2.0, recon_error="reconstruction: no ground-truth cloud")]
    t = bonn.recon_table(seqs, outs, [])
    assert t.rows[0][1:] == ["7.54", "12.87", "43.68"]
    assert t.rows[1] == ["rosejax: a (stand-in)", "2.00", "3.00", "50.00"]
    assert t.rows[2][1].startswith("failed: reconstruction: no ground-truth cloud")
    assert t.rows[3][1] == "2.00 (1 of 2)"
    ate = common.ate_table("ATE", seqs, outs, paper.BONN_ATE_CM, None, [], [0], slug="ate")
    paths = write_tables(tmp_path, "bonn", [ate, t])
    assert [p.name for p in paths] == ["bonn.md", "bonn_ate.csv", "bonn_recon.csv"]
    assert ate.rows[0][1:] == ["n/a", "n/a", "n/a"] and ate.rows[1][-1] == "1.50"


def test_table_markdown_escapes_pipes():
    md = Table("T", ["a", "b"], [["x|y", "1"]], ["note"]).markdown()
    assert "| x/y | 1 |" in md and "> note" in md
