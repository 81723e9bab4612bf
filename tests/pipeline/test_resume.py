"""Stop and resume (rosejax.pipeline.checkpoint): a stopped run's checkpoint, the refusal of one
made with another sequence or config, the atomic write, and a resumed run that ends where an
uninterrupted one does."""

import json
import os
import signal

import numpy as np
import pytest

from rosejax.errors import InputError
from rosejax.pipeline import checkpoint
from rosejax.pipeline.checkpoint import Checkpoint, Fingerprint


def _ck(fp: Fingerprint, frame: int = 5, state=None) -> Checkpoint:
    return Checkpoint(fingerprint=fp, frame=frame, stage=None, state={"x": np.arange(4)} if state is None else state)


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    fp = Fingerprint("/seq", 24, "c0ffee", "0.1.0+abc")
    folder = tmp_path / ".run.checkpoint"
    assert checkpoint.read(folder) is None
    checkpoint.write(folder, _ck(fp, 5))
    info = json.loads((folder / checkpoint.INFO_FILE).read_text())
    assert info["frame"] == 5 and info["frames"] == 24
    # a kill while the next one is written (here: the rename fails) leaves the previous one whole
    real_replace = os.replace

    def fail(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(checkpoint.os, "replace", fail)
    with pytest.raises(OSError):
        checkpoint.write(folder, _ck(fp, 9))
    monkeypatch.setattr(checkpoint.os, "replace", real_replace)
    assert checkpoint.read(folder).frame == 5
    assert sorted(p.name for p in folder.iterdir()) == sorted([checkpoint.STATE_FILE, checkpoint.INFO_FILE])
    # a temporary file that a killed writer left is ignored; the next write replaces the checkpoint
    (folder / f".{checkpoint.STATE_FILE}.tmp-999").write_bytes(b"\x80half")
    checkpoint.write(folder, _ck(fp, 9))
    ck = checkpoint.read(folder)
    assert ck.frame == 9 and np.array_equal(ck.state["x"], np.arange(4))
    # a damaged checkpoint: one line, not a traceback
    (folder / checkpoint.STATE_FILE).write_bytes(b"not a pickle")
    with pytest.raises(InputError, match="unreadable checkpoint"):
        checkpoint.read(folder)


def test_resume_refuses_another_sequence_or_config(tmp_path):
    cfg = {"data": {"size": [160, 120]}, "mapping": {"iters": 10}, "run": {"checkpoint_every": 10}}
    fp = Fingerprint.of("/data/seq_a", 24, cfg)
    # how often to checkpoint is not part of the config's hash; anything else is
    assert Fingerprint.of("/data/seq_a", 24, {**cfg, "run": {"checkpoint_every": 0}}) == fp
    folder = tmp_path / ("deep" * 30) / ".run.checkpoint"  # a long path: the message still fits
    with pytest.raises(InputError, match="no checkpoint") as err:
        checkpoint.load_for(folder, fp)
    assert len(str(err.value)) <= checkpoint.MAX_MESSAGE
    checkpoint.write(folder, _ck(fp))
    assert checkpoint.load_for(folder, fp).frame == 5
    other_cfg = {**cfg, "mapping": {"iters": 11}}
    cases = {"sequence": Fingerprint.of("/data/seq_b", 24, cfg), "frame count": Fingerprint.of("/data/seq_a", 25, cfg),
             "config": Fingerprint.of("/data/seq_a", 24, other_cfg),
             "code": Fingerprint("/data/seq_a", 24, fp.config, "0.0.9+0000")}
    for what, other in cases.items():
        with pytest.raises(InputError) as err:
            checkpoint.load_for(folder, other)
        msg = f"error: {err.value}"  # as cli_main prints it
        assert what in msg and "\n" not in msg and len(msg) <= 200, msg


def test_the_first_signal_asks_for_a_stop_and_the_second_aborts():
    lines = []
    before, before_int = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    with checkpoint.StopSignals(lines.append) as stop:
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.requested == signal.SIGTERM and "SIGTERM" in lines[0]
        with pytest.raises(SystemExit) as exc:
            os.kill(os.getpid(), signal.SIGTERM)
        assert exc.value.code == 143
    assert signal.getsignal(signal.SIGTERM) is before  # the handlers are given back
    with checkpoint.StopSignals(lines.append) as stop:
        stop.abort_on_signal()  # the outputs are being written: no boundary left
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
    # given back as it was (default_int_handler; SIG_IGN in a job that a shell started in the background)
    assert signal.getsignal(signal.SIGINT) is before_int
    err = checkpoint.Stopped(signal.SIGINT, "frame 15 of 24", "/x/.run.checkpoint")
    assert err.exit_code == 130 and str(err).startswith("stopped by SIGINT before frame 15 of 24")


def test_resume_from_the_command_line_refuses_a_checkpoint_of_another_config(tmp_path, capsys):
    from rosejax.config import load_config
    from rosejax.data.synthetic import generate_to_dir
    from rosejax.run import main

    seq = tmp_path / "static"
    generate_to_dir(seq, "static", frames=6, size=(64, 48))
    out = tmp_path / "run"
    assert main([str(seq), "--out", str(out), "--quiet", "--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err[-1]) <= 200 and "no checkpoint" in err[-1]
    cfg = load_config(None, ["mapping.iters=3"])
    fp = Fingerprint.of(checkpoint.sequence_id(seq), 6, cfg)
    checkpoint.write(checkpoint.checkpoint_dir(out), _ck(fp, 3))
    assert main([str(seq), "--out", str(out), "--quiet", "--resume", "--set", "mapping.iters=4"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err[-1]) <= 200 and "config" in err[-1] and not out.exists()
    assert checkpoint.read(checkpoint.checkpoint_dir(out)).frame == 3  # left as it was


# --- the whole run, stopped and resumed (compiled, small) ----------------------------------------

FRAMES = 24
SMALL = ["data.size=[160,120]", "mapping.iters=10", "mapping.init_iters=40", "refine.iters=20",
         "refine.remask_iters=10", "refine.final_iters=10", "tracking.iters=[5]", f"init.calib_frames={FRAMES}",
         "mesh.enabled=false", "run.checkpoint_every=1"]


@pytest.fixture(scope="module")
def walker_dir(tmp_path_factory):
    from rosejax.data.synthetic import generate_to_dir

    out = tmp_path_factory.mktemp("seq") / "demo"
    generate_to_dir(out, "demo", frames=FRAMES, size=(160, 120))
    return out


def _stop_at(monkeypatch, frame: int, how):
    """After online frame ``frame``: ``how`` (send a signal to this process, or raise)."""
    from rosejax.pipeline import online

    real = online.process_frame

    def hooked(ctx, s, t):
        s = real(ctx, s, t)
        if t == frame:
            how()
        return s

    monkeypatch.setattr(online, "process_frame", hooked)


@pytest.mark.compiled
def test_a_stopped_and_resumed_run_ends_as_an_uninterrupted_one(walker_dir, tmp_path, monkeypatch, capsys):
    from rosejax.io import read_tum_trajectory
    from rosejax.run import main

    def run(out, *extra):
        args = [str(walker_dir), "--out", str(out), "--quiet", *extra]
        for s in SMALL:
            args += ["--set", s]
        return main(args)

    full, resumed = tmp_path / "full", tmp_path / "resumed"
    assert run(full) == 0
    assert not checkpoint.checkpoint_dir(full).exists()  # a finished run leaves no checkpoint
    # SIGINT after frame 14 (~60 %): the state is checkpointed at the frame boundary, no output
    # folder, exit 130, and a one-line message that says where it stopped and how to go on
    folder = checkpoint.checkpoint_dir(resumed)
    with monkeypatch.context() as m:
        _stop_at(m, 14, lambda: os.kill(os.getpid(), signal.SIGINT))
        assert run(resumed) == 130
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "stopped by SIGINT before frame 15 of 24" in last and last.endswith("--resume")
    assert not resumed.exists() and not list(tmp_path.glob(".resumed-*"))
    info = json.loads((folder / checkpoint.INFO_FILE).read_text())
    assert (info["frame"], info["reason"]) == (15, "SIGINT")
    # resumed, then killed outright after frame 19 (no clean stop): the periodic checkpoint of
    # the last keyframe stays
    with monkeypatch.context() as m:
        def crash():
            raise RuntimeError("killed")

        _stop_at(m, 19, crash)
        with pytest.raises(RuntimeError, match="killed"):
            run(resumed, "--resume")
    info = json.loads((folder / checkpoint.INFO_FILE).read_text())
    assert 15 < info["frame"] <= 20 and info["reason"] == "periodic"
    assert not resumed.exists()
    # resumed again: the outputs of the uninterrupted run
    assert run(resumed, "--resume") == 0
    assert not folder.exists()
    a, b = read_tum_trajectory(full / "trajectory.txt"), read_tum_trajectory(resumed / "trajectory.txt")
    path = np.sum(np.linalg.norm(np.diff(a.positions, axis=0), axis=1))
    assert len(a) == len(b) == FRAMES and path > 0
    assert np.abs(a.positions - b.positions).max() <= 1e-4 * path
    for name in ("frames.txt", "keyframes.txt"):
        assert (full / name).read_text() == (resumed / name).read_text()
    ma, mb = json.loads((full / "metrics.json").read_text()), json.loads((resumed / "metrics.json").read_text())
    assert ma["gaussians"] == mb["gaussians"] and ma["ate_sim3_cm"] == pytest.approx(mb["ate_sim3_cm"], abs=1e-3)
    log = (resumed / "log.txt").read_text()
    assert "resuming before frame 15 of 24" in log and "first keyframe" in log  # the log of every part
