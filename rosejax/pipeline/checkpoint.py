"""Stop a run and resume it: checkpoints of the whole state, and SIGINT / SIGTERM at a frame boundary.

A checkpoint is the run's :class:`~rosejax.pipeline.records.RunState` (the step's pytree and all
the host state, the motion masker's included) with where the run stands (the next frame of the
online loop, or the back-end stages done), the Context's timings and per-frame milliseconds, the
log so far and a :class:`Fingerprint` of the sequence, the config and the code. It is pickled as
the stage recordings are (``rosejax.pipeline.replay``), into ``<out's parent>/.<out's
name>.checkpoint/state.pkl`` (the output folder itself only appears, whole, at the end: see
``rosejax.io.atomic``), written to a temporary file and renamed, so that a kill at any moment
leaves the previous checkpoint or the new one. ``info.json`` beside it says the same for people.

When: every ``run.checkpoint_every`` keyframes of the online loop and before each back-end stage
(0: never), and whenever a stop was asked for. :class:`StopSignals` turns the first SIGINT or
SIGTERM into a request that the run honours at the next frame (or stage) boundary: the checkpoint
is written and :class:`Stopped` raised (``python -m rosejax.run`` then exits with 128 + the
signal's number: 130 for SIGINT, 143 for SIGTERM). A second signal aborts at once (the last
checkpoint stays). A finished run removes its checkpoint.

``python -m rosejax.run SEQ --out DIR --resume`` reads the checkpoint back (:func:`load_for`); it
refuses one made with another sequence, config or code. What the Context holds is rebuilt from
the sequence and the config (the frame cache, the DIS flow object: no state between frames); the
semantic feature provider is rebuilt too (a DINOv2 session does not pickle), its frozen
auto-encoder comes from the checkpoint. The step's random keys derive from the frame index, the
RANSAC and GrabCut calls seed OpenCV's generator themselves: the resumed run continues exactly.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import pickle
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from rosejax.errors import InputError

#: checkpoints of another layout can't be resumed: bump when Checkpoint or RunState changes
FORMAT_VERSION: int = 1
STATE_FILE: str = "state.pkl"
INFO_FILE: str = "info.json"
#: messages to the user stay on one line of at most this many characters ("error: " makes 200)
MAX_MESSAGE: int = 192
#: the config section that says how to checkpoint: not part of the fingerprint
RUN_SECTION: str = "run"


def checkpoint_dir(out: str | os.PathLike) -> Path:
    """Where the checkpoints of a run into ``out`` go: the hidden sibling ``.<name>.checkpoint``."""
    out = Path(os.path.abspath(out))  # "--out ." has a name too
    return out.parent / f".{out.name}.checkpoint"


# --- what a checkpoint belongs to --------------------------------------------------------------


def config_hash(cfg: dict) -> str:
    """sha256 of the resolved config, the ``run`` section left out (how often to checkpoint
    changes nothing in the results)."""
    plain = {k: v for k, v in cfg.items() if k != RUN_SECTION}
    return hashlib.sha256(json.dumps(plain, sort_keys=True, default=repr).encode()).hexdigest()[:16]


def code_version() -> str:
    """The package version and a hash of its Python sources: a checkpoint is only resumed by the
    code that wrote it (another version may lay out the state differently, or compute differently)."""
    import rosejax

    root = Path(rosejax.__file__).parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    return f"{rosejax.__version__}+{h.hexdigest()[:12]}"


@dataclass(frozen=True)
class Fingerprint:
    sequence: str  # the sequence's resolved path ("demo:<frames>" for the generated demo)
    frames: int
    config: str  # config_hash
    code: str  # code_version

    @staticmethod
    def of(sequence: str, frames: int, cfg: dict) -> Fingerprint:
        return Fingerprint(sequence, int(frames), config_hash(cfg), code_version())

    def differences(self, other: Fingerprint) -> list[str]:
        """What differs, in words ([] when nothing)."""
        out = []
        if self.sequence != other.sequence:
            out.append("sequence")
        if self.frames != other.frames:
            out.append(f"frame count ({self.frames} vs {other.frames})")
        if self.config != other.config:
            out.append("config (--config / --set)")
        if self.code != other.code:
            out.append("rosejax code")
        return out


def sequence_id(seq_path, demo: bool = False, frames: int = 0) -> str:
    """The sequence's part of the fingerprint: its resolved path (the demo is generated anew into
    a temporary folder by every run: ``demo:<frames>``; its size is part of the config)."""
    return f"demo:{frames}" if demo else str(Path(seq_path).resolve())


# --- the file ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class ProviderSpec:
    """Stands for the semantic feature provider in a checkpoint (rebuilt from the config)."""

    name: str


@dataclass(frozen=True)
class Checkpoint:
    fingerprint: Fingerprint
    frame: int  # the next frame of the online loop (the sequence's length once it is done)
    stage: int | None  # None: in the online loop; k: the loop finished and k back-end stages ran
    state: object  # the RunState (its provider replaced by a ProviderSpec)
    timings: dict = field(default_factory=dict)  # the RunLog's
    frame_ms: dict = field(default_factory=dict)
    elapsed: float = 0.0  # seconds the run had taken
    log_lines: tuple = ()  # the log so far (log.txt)
    reason: str = "periodic"  # periodic / SIGINT / SIGTERM
    version: int = FORMAT_VERSION

    def where(self, n: int) -> str:
        return position(n, self.frame, self.stage)


def position(n: int, frame: int, stage: int | None) -> str:
    """Where a run stands, in words: the next frame or the next back-end stage."""
    return f"frame {frame} of {n}" if stage is None else f"back-end stage {stage + 1} (all {n} frames tracked)"


def write(folder: str | os.PathLike, ck: Checkpoint) -> Path:
    """Write ``ck`` into ``folder``/state.pkl atomically (temporary file, fsync, rename): a kill
    at any moment leaves the previous checkpoint or this one, never a part. -> the file."""
    from rosejax.pipeline.replay import _Pickler

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)

    def dump(f) -> None:  # straight into the file: an in-memory copy was the run's peak (2x the state)
        try:
            _Pickler(f, protocol=pickle.HIGHEST_PROTOCOL).dump(ck)
        except (pickle.PicklingError, TypeError, AttributeError) as err:
            raise InputError(_short(f"checkpoint: the run's state can't be saved ({err})")) from None

    _atomic_write(folder / STATE_FILE, dump)
    info = dict(frame=ck.frame, stage=ck.stage, reason=ck.reason, written=time.strftime("%Y-%m-%d %H:%M:%S"),
                **dataclasses.asdict(ck.fingerprint))
    _atomic_bytes(folder / INFO_FILE, (json.dumps(info, indent=2) + "\n").encode())
    return folder / STATE_FILE


def _atomic_bytes(path: Path, data: bytes) -> None:
    _atomic_write(path, lambda f: f.write(data))


def _atomic_write(path: Path, write_to) -> None:
    """``write_to(f)`` into a temporary sibling of ``path``, fsync, rename: ``path`` is the old file or
    the whole new one (the temporary file goes on any error)."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            write_to(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def read(folder: str | os.PathLike) -> Checkpoint | None:
    """The checkpoint in ``folder`` (None: there is none); unreadable -> InputError."""
    path = Path(folder) / STATE_FILE
    if not path.is_file():
        return None
    try:
        with open(path, "rb") as f:
            ck = pickle.load(f)
    except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ModuleNotFoundError, ImportError,
            TypeError) as err:
        msg = f"{path}: unreadable checkpoint ({type(err).__name__}); run without --resume"
        raise InputError(_short(msg)) from None
    if not isinstance(ck, Checkpoint) or ck.version != FORMAT_VERSION:
        raise InputError(_short(f"{path}: a checkpoint of another rosejax version; run without --resume"))
    return ck


def load_for(folder: str | os.PathLike, fp: Fingerprint) -> Checkpoint:
    """The checkpoint to resume a run of ``fp`` from; none, or one of another sequence, config or
    code -> InputError (one line, at most MAX_MESSAGE characters)."""
    ck = read(folder)
    if ck is None:
        raise InputError(_short(f"--resume: no checkpoint in {folder}; run without --resume"))
    diff = ck.fingerprint.differences(fp)
    if diff:
        raise InputError(_short(f"--resume: the checkpoint in {folder} is of another {', '.join(diff)}; "
                                "resume with the same arguments or run without --resume"))
    return ck


def _short(msg: str) -> str:
    """One line of at most MAX_MESSAGE characters: long paths are cut in the middle."""
    msg = " ".join(msg.split())
    if len(msg) <= MAX_MESSAGE:
        return msg
    words = sorted(msg.split(), key=len, reverse=True)
    for w in words:  # the longest words (paths) first
        if len(msg) <= MAX_MESSAGE:
            break
        keep = max(12, len(w) - (len(msg) - MAX_MESSAGE) - 3)
        if keep < len(w) - 3:
            msg = msg.replace(w, w[: keep // 2] + "..." + w[len(w) - keep // 2:], 1)
    return msg[:MAX_MESSAGE]


# --- stopping ----------------------------------------------------------------------------------


class Stopped(Exception):
    """A run that stopped on request, its state checkpointed."""

    def __init__(self, signum: int, where: str, folder: Path):
        self.signum, self.where, self.folder = signum, where, folder
        super().__init__(f"stopped by {signal.Signals(signum).name} before {where}; checkpoint in {folder}")

    @property
    def exit_code(self) -> int:
        return 128 + int(self.signum)


class StopSignals:
    """SIGINT / SIGTERM -> a stop request (``requested``: the signal's number, or None) that the
    run honours at its next boundary; a second signal aborts at once (SIGINT: KeyboardInterrupt,
    SIGTERM: SystemExit(143)), as the first does after :meth:`abort_on_signal`. Install with
    ``with StopSignals(log) as stop:`` (main thread only; elsewhere the signals keep their handlers)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, log: Callable[[str], None] = print):
        self.log = log
        self.requested: int | None = None
        self._old: dict = {}
        self._abort = False

    def abort_on_signal(self) -> None:
        """From now on the first signal aborts at once (there is no boundary left to stop at)."""
        self._abort = True

    def _handler(self, signum, frame):
        if self.requested is not None or self._abort:
            self.__exit__()
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            raise SystemExit(128 + signum)
        self.requested = signum
        self.log(f"{signal.Signals(signum).name}: stopping at the next frame (or back-end stage) with a checkpoint "
                 "(send it again to abort now)")

    def request(self, signum: int = signal.SIGINT) -> None:
        """Ask for a stop as the signal would (tests, embedding code)."""
        self.requested = signum

    def __enter__(self) -> StopSignals:
        import threading

        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._old[s] = signal.signal(s, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}


# --- the run's side ----------------------------------------------------------------------------


@dataclass
class Checkpointer:
    """What run_slam needs to checkpoint and resume: where, every how many keyframes, the run's
    fingerprint, the stop request, the log lines to save, and the checkpoint resumed from."""

    folder: Path
    fingerprint: Fingerprint
    every: int = 0
    stop: StopSignals | None = None
    log_lines: list | None = None
    resume: Checkpoint | None = None
    written: int = 0  # checkpoints written by this run

    def restore(self, ctx):
        """-> (context, state, next frame, back-end stages done) of the resumed run: the Context's
        timings, per-frame milliseconds and clock as the checkpoint left them, the provider rebuilt."""
        import cv2

        from rosejax.pipeline import online

        ck = self.resume
        ctx.log.timings.clear()
        ctx.log.timings.update(ck.timings)
        for k, v in ck.frame_ms.items():
            ctx.log.frame_ms[k] = list(v)
        ctx = dataclasses.replace(ctx, t_start=time.perf_counter() - ck.elapsed)
        cv2.setRNGSeed(online.RANSAC_SEED)  # as start() left it (every random OpenCV call seeds its own)
        s = ck.state
        if s.semantic is not None and isinstance(s.semantic[0], ProviderSpec):
            provider = feature_provider(ctx)
            if provider.name != s.semantic[0].name:
                raise InputError(_short(f"--resume: the checkpoint's feature provider was {s.semantic[0].name}, "
                                        f"now it is {provider.name}; run without --resume"))
            s = dataclasses.replace(s, semantic=(provider, s.semantic[1]))
        ctx.log(f"resuming before {ck.where(ctx.n)} from the checkpoint in {self.folder}")
        return ctx, s, ck.frame, ck.stage

    def boundary(self, ctx, s, frame: int, stage: int | None, keyframe_added: bool = False,
                 periodic: bool = True) -> None:
        """Called between frames (``frame``: the next) and between back-end stages (``stage``: how
        many ran): a checkpoint when one is due (``periodic``: one may be); when a stop was asked
        for, the checkpoint and :class:`Stopped`."""
        signum = self.stop.requested if self.stop is not None else None
        due = periodic and self.every > 0 and (
            (stage is None and keyframe_added and len(s.keyframes) % self.every == 0) or stage is not None)
        if signum is None and not due:
            return
        reason = signal.Signals(signum).name if signum is not None else "periodic"
        try:
            self.save(ctx, s, frame, stage, reason)
        except InputError as err:
            if signum is not None:
                raise
            ctx.log(f"warning: {err}; no more periodic checkpoints")  # the run goes on
            self.every = 0
        if signum is not None:
            raise Stopped(signum, position(ctx.n, frame, stage), self.folder)

    def save(self, ctx, s, frame: int, stage: int | None, reason: str) -> Path:
        if s.semantic is not None:
            s = dataclasses.replace(s, semantic=(ProviderSpec(s.semantic[0].name), s.semantic[1]))
        ck = Checkpoint(fingerprint=self.fingerprint, frame=int(frame), stage=stage, state=s,
                        timings=dict(ctx.log.timings), frame_ms={k: list(v) for k, v in ctx.log.frame_ms.items()},
                        elapsed=time.perf_counter() - ctx.t_start,
                        log_lines=tuple(self.log_lines) if self.log_lines is not None else (), reason=reason)
        with ctx.log.stage("checkpoint"):
            path = write(self.folder, ck)
        self.written += 1
        return path

    def remove(self) -> None:
        """The run finished: its checkpoint is of no more use."""
        import shutil

        shutil.rmtree(self.folder, ignore_errors=True)


def feature_provider(ctx):
    """The semantic feature provider of the run's config, as startup.semantic_model makes it."""
    from rosejax.features import make_provider

    fc = ctx.cfg["features"]
    opts = {}
    if fc["provider"] in ("auto", "dino"):
        opts = {k: v for k, v in (fc.get("dino") or {}).items() if v is not None}
    return make_provider(fc["provider"], ctx.seq, **opts)
