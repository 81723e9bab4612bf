"""experiments/: the runner (pool, Ray, cache, failures) and the tables.

Real rosejax runs on two tiny synthetic sequences (12 frames, 96 x 72, --quick settings): the
ablation variant (a) on each, once by the local pool (with a missing sequence beside them) and
once on a local Ray; the rest of the tests build tables from made-up outcomes.
"""

import csv
import json
import sys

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
