"""Many independent rosejax runs (sequences x configs x seeds): cached, in parallel, on Ray.

A run is a :class:`RunSpec`: one sequence folder, one config (a YAML file and ``--set``
overrides), one seed, and the evaluations to do on its outputs. :func:`run_all` executes a list
of them and returns one :class:`Outcome` per spec, in order:

- each run is ``python -m rosejax.run SEQ --out RUN_DIR --quiet [--config F] [--set K=V ...]``
  in its own subprocess (a crash, an exception or a JAX error stays in that run), followed by the
  spec's evaluations (:data:`EVALUATORS`) on RUN_DIR;
- backends: ``jobs <= 1``: one after another; ``jobs = N``: a local pool of N worker processes;
  ``ray_address``: a Ray cluster (``"local"`` starts one on this machine, ``"auto"`` joins the
  running one, ``"ray://host:10001"`` connects a client; an already initialised Ray is used as
  it is). The Ray backend needs the optional extra (``pip install 'rosejax[ray]'``); without it
  the error is one line. Ray workers must see the sequences and the cache folder at the same
  paths (one machine, or a shared file system) and have rosejax importable;
  ``ray_upload=True`` ships this repository to them as Ray's working_dir;
- a failed run (non-zero exit, a missing sequence, a failed evaluation, a timeout) becomes an
  Outcome with ``status = "failed"`` and a one-line ``error``; the others still run;
- cache: ``CACHE/runs/<key>/result.json`` (the outcome) beside ``CACHE/runs/<key>/run/`` (the
  run folder), ``key`` = sha256 of (sequence fingerprint, resolved config, seed, evaluations,
  code version). A spec whose result.json exists is not run again (``Outcome.cached``); failures
  are not cached, so a re-run retries exactly what is missing or failed.

Code version (:func:`code_version`): the git commit of the rosejax package's work tree plus a
hash of its uncommitted changes (``git diff HEAD`` of rosejax/ and its untracked files), or,
outside git, the package version plus a hash of the package's .py / .yaml files. Any edit of the
library therefore invalidates the cache; editing experiments/ does not (the tables are rebuilt
from the cached results every time).

The persistent JAX compilation cache (``CACHE/jax``) is shared by the runs unless the caller's
environment sets ``JAX_COMPILATION_CACHE_DIR``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable

REPO_ROOT = Path(__file__).resolve().parents[1]
#: the longest error line kept in a table cell
ERROR_CHARS = 160
RESULT_FILE = "result.json"
RUN_SUBDIR = "run"


class ExperimentError(Exception):
    """A problem of the experiment as a whole (bad arguments, no Ray): one line for the user."""


# --- specs and outcomes ------------------------------------------------------------------------


@dataclass(frozen=True)
class RunSpec:
    """One run. sequence: a sequence folder (or video); label / variant: its row and column in
    the experiment's table; config_file + overrides: the config (``--config`` / ``--set``);
    seed: ``features.seed`` (the one seed of the pipeline's config); evaluate: names in
    :data:`EVALUATORS`, with their options in ``eval_options`` (a JSON-ready dict)."""

    sequence: str
    label: str
    variant: str = "default"
    config_file: str | None = None
    overrides: tuple[str, ...] = ()
    seed: int = 0
    evaluate: tuple[str, ...] = ()
    eval_options: dict = field(default_factory=dict, hash=False, compare=False)
    timeout_s: float | None = None

    def all_overrides(self) -> list[str]:
        return list(self.overrides) + [f"features.seed={int(self.seed)}"]


@dataclass
class Outcome:
    """What became of one spec. status: ok / failed; metrics: metrics.json of the run plus the
    evaluations' numbers; error: one line when failed; cached: taken from the cache."""

    spec: RunSpec
    key: str
    status: str
    metrics: dict = field(default_factory=dict)
    error: str = ""
    seconds: float = 0.0
    cached: bool = False
    run_dir: str = ""

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def one_line(text: str, limit: int = ERROR_CHARS) -> str:
    """The last meaningful line of an error text (tracebacks end with the exception), shortened."""
    lines = [ln.strip() for ln in str(text).splitlines() if ln.strip()]
    line = lines[-1] if lines else "no error message"
    line = line.replace("|", "/")  # a markdown cell must not split
    return line if len(line) <= limit else line[: limit - 3] + "..."


# --- the cache key ------------------------------------------------------------------------------


def _sha(data: bytes | str) -> str:
    return hashlib.sha256(data.encode() if isinstance(data, str) else data).hexdigest()


def _git(args: list[str], cwd: Path) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=cwd, capture_output=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.decode("utf-8", "replace") if out.returncode == 0 else None


#: set this environment variable to pin the code version of the cache keys (e.g. to reuse the
#: results across an edit known not to change them; the tests pin it against concurrent edits)
CODE_VERSION_ENV = "ROSEJAX_EXPERIMENTS_CODE_VERSION"


def code_version(package_dir: str | os.PathLike | None = None) -> str:
    """``<commit>+<dirty hash>`` of the rosejax package (``+clean`` without changes), or
    ``<version>+<files hash>`` outside a git work tree (see the module docstring);
    ``$ROSEJAX_EXPERIMENTS_CODE_VERSION`` when set."""
    import rosejax

    if os.environ.get(CODE_VERSION_ENV):
        return os.environ[CODE_VERSION_ENV]

    pkg = Path(package_dir) if package_dir else Path(rosejax.__file__).resolve().parent
    commit = _git(["rev-parse", "HEAD"], pkg)
    if commit:
        top = Path(_git(["rev-parse", "--show-toplevel"], pkg).strip())
        rel = os.path.relpath(pkg, top)
        diff = _git(["diff", "HEAD", "--binary", "--", rel], top) or ""
        untracked = (_git(["ls-files", "--others", "--exclude-standard", "--", rel], top) or "").split()
        h = hashlib.sha256(diff.encode())
        for name in sorted(untracked):
            p = top / name
            if p.is_file():
                h.update(name.encode() + b"\0" + p.read_bytes())
        dirty = "clean" if not diff and not untracked else "dirty-" + h.hexdigest()[:12]
        return f"{commit.strip()[:12]}+{dirty}"
    h = hashlib.sha256()
    for p in sorted(pkg.rglob("*")):
        if p.suffix in (".py", ".yaml") and "__pycache__" not in p.parts:
            h.update(str(p.relative_to(pkg)).encode() + b"\0" + p.read_bytes())
    return f"{getattr(rosejax, '__version__', '0')}+files-{h.hexdigest()[:12]}"


def sequence_fingerprint(path: str) -> str:
    """The resolved path, and the size and mtime of the file that lists the frames (rgb.txt),
    or of the path itself: a replaced or edited sequence gets a new key."""
    p = Path(path).resolve()
    if not p.exists():
        return f"missing:{p}"
    probe = p / "rgb.txt" if (p / "rgb.txt").is_file() else p
    st = probe.stat()
    return f"{p}:{st.st_size}:{st.st_mtime_ns}"


def resolved_config(spec: RunSpec) -> dict:
    """The config the run will use (package defaults, the file, the overrides); raises the
    loader's InputError for a bad file or override."""
    from rosejax.config import load_config

    return load_config(spec.config_file, spec.all_overrides())


def spec_key(spec: RunSpec, version: str) -> str:
    """The cache key of a spec (a config that does not load gets a key from its text, so that
    its failure is reported per run and not for the whole experiment)."""
    try:
        cfg = json.dumps(resolved_config(spec), sort_keys=True, default=str)
    except Exception as err:  # reported when the run is executed
        cfg = f"unloadable:{spec.config_file}:{spec.all_overrides()}:{err}"
    payload = json.dumps({"sequence": sequence_fingerprint(spec.sequence), "config": _sha(cfg),
                          "evaluate": list(spec.evaluate), "eval_options": spec.eval_options,
                          "code": version}, sort_keys=True, default=str)
    return _sha(payload)[:20]


# --- one run (runs in a worker: a pool process, a Ray task, or the caller) -----------------------


def _evaluators() -> dict[str, Callable]:
    from experiments import evaluate

    return evaluate.EVALUATORS


def execute(spec: RunSpec, run_dir: str, python: str | None = None, env: dict | None = None) -> dict:
    """Run one spec into ``run_dir`` and evaluate it. Never raises for a failure of the run:
    returns ``{"status": "ok", "metrics": ..., "seconds": ...}`` or ``{"status": "failed",
    "error": one line, "seconds": ...}``."""
    t0 = time.time()
    out = Path(run_dir)
    try:
        if not Path(spec.sequence).exists():
            raise FileNotFoundError(f"{spec.sequence}: no such sequence folder")
        if out.exists():
            shutil.rmtree(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        cmd = [python or sys.executable, "-m", "rosejax.run", str(spec.sequence), "--out", str(out), "--quiet"]
        if spec.config_file:
            cmd += ["--config", str(spec.config_file)]
        for o in spec.all_overrides():
            cmd += ["--set", o]
        full_env = {**os.environ, **(env or {})}
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, env=full_env, timeout=spec.timeout_s,
                                  cwd=str(REPO_ROOT))
        except subprocess.TimeoutExpired:
            raise TimeoutError(f"rosejax.run took longer than {spec.timeout_s:g} s") from None
        (out.parent / "stderr.txt").write_text(proc.stderr or "")
        if proc.returncode != 0:
            raise RuntimeError(f"rosejax.run exit {proc.returncode}: {one_line(proc.stderr)}")
        metrics = json.loads((out / "metrics.json").read_text())
        evaluators = _evaluators()
        for name in spec.evaluate:
            metrics.update(evaluators[name](spec, out))
        return {"status": "ok", "metrics": metrics, "seconds": round(time.time() - t0, 2)}
    except Exception as err:  # any failure of this run is reported in its cell
        msg = err.args[0] if isinstance(err, (FileNotFoundError, RuntimeError, TimeoutError)) and err.args \
            else f"{type(err).__name__}: {err}"
        return {"status": "failed", "error": one_line(str(msg)), "seconds": round(time.time() - t0, 2)}


def _execute_tuple(args) -> dict:
    return execute(*args)


# --- the cache --------------------------------------------------------------------------------


class Cache:
    """``root/runs/<key>/`` per run: result.json (the outcome of a successful run) and run/."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root).resolve()
        (self.root / "runs").mkdir(parents=True, exist_ok=True)

    def folder(self, key: str) -> Path:
        return self.root / "runs" / key

    def result_path(self, key: str) -> Path:
        return self.folder(key) / RESULT_FILE

    def load(self, key: str) -> dict | None:
        p = self.result_path(key)
        if not p.is_file():
            return None
        try:
            data = json.loads(p.read_text())
        except (OSError, ValueError):
            return None
        return data if data.get("status") == "ok" else None

    def store(self, key: str, spec: RunSpec, result: dict, version: str) -> None:
        folder = self.folder(key)
        folder.mkdir(parents=True, exist_ok=True)
        record = {**result, "spec": asdict(spec), "code_version": version,
                  "finished": time.strftime("%Y-%m-%d %H:%M:%S")}
        name = RESULT_FILE if result["status"] == "ok" else "failed.json"  # failures are retried
        tmp = folder / (name + ".tmp")
        tmp.write_text(json.dumps(record, indent=2, default=str) + "\n")
        os.replace(tmp, folder / name)
        if result["status"] == "ok" and (folder / "failed.json").exists():
            (folder / "failed.json").unlink()


# --- all runs -----------------------------------------------------------------------------------


def _ray_module():
    try:
        import ray
    except ImportError:
        raise ExperimentError("--ray needs the optional extra: pip install 'rosejax[ray]' (ray is not installed)") \
            from None
    return ray


def _run_env(cache: Cache) -> dict:
    env = {}
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        env["JAX_COMPILATION_CACHE_DIR"] = str(cache.root / "jax")
    # rosejax and experiments importable in every worker (the repository may not be installed)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])
    return env


def _run_ray(todo, cache: Cache, env: dict, address: str | None, jobs: int, upload: bool, finish, log) -> None:
    ray = _ray_module()
    started = False
    if not ray.is_initialized():
        kwargs = dict(include_dashboard=False, log_to_driver=False)
        if address in (None, "local"):
            kwargs["num_cpus"] = max(1, jobs) if jobs and jobs > 1 else None
        else:
            kwargs["address"] = address
        if upload:
            kwargs["runtime_env"] = {"working_dir": str(REPO_ROOT),
                                     "excludes": [".git", ".venv", "runs", str(cache.root)]}
        ray.init(**{k: v for k, v in kwargs.items() if v is not None})
        started = True
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(execute)
        runtime_env = {"env_vars": env}
        refs = {}
        for key, spec in todo:
            ref = remote.options(runtime_env=runtime_env).remote(spec, str(cache.folder(key) / RUN_SUBDIR), None, None)
            refs[ref] = (key, spec)
        log(f"submitted {len(refs)} runs to Ray ({ray.cluster_resources().get('CPU', 0):g} CPUs)")
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            key, spec = refs[done[0]]
            try:
                result = ray.get(done[0])
            except Exception as err:  # the task itself died (worker crash, lost node)
                result = {"status": "failed", "error": one_line(f"ray: {type(err).__name__}: {err}"), "seconds": 0.0}
            finish(key, spec, result)
    finally:
        if started:
            ray.shutdown()


def run_all(specs: Iterable[RunSpec], cache_dir: str | os.PathLike, *, jobs: int = 1,
            ray_address: str | None = None, use_ray: bool = False, ray_upload: bool = False,
            version: str | None = None, log: Callable[[str], None] = print,
            on_run: Callable[[RunSpec], None] | None = None) -> list[Outcome]:
    """Execute (or take from the cache) every spec; one Outcome per spec, in order.
    use_ray or ray_address: the Ray backend (see the module docstring); else ``jobs`` local
    worker processes. version: the code version of the keys (default :func:`code_version`).
    on_run(spec) is called in this process for every spec that is actually executed."""
    specs = list(specs)
    if use_ray or ray_address:
        _ray_module()  # a missing extra is one line, before anything runs
    cache = Cache(cache_dir)
    version = version or code_version()
    keys = [spec_key(s, version) for s in specs]
    outcomes: dict[str, Outcome] = {}
    todo: list[tuple[str, RunSpec]] = []
    for key, spec in zip(keys, specs):
        if key in outcomes or any(k == key for k, _ in todo):
            continue  # the same run twice in one experiment: run it once
        hit = cache.load(key)
        if hit is not None:
            outcomes[key] = Outcome(spec, key, "ok", hit.get("metrics", {}), "", hit.get("seconds", 0.0), True,
                                    str(cache.folder(key) / RUN_SUBDIR))
        else:
            todo.append((key, spec))
    log(f"{len(specs)} runs: {len(outcomes)} from the cache {cache.root}, {len(todo)} to run "
        f"(code {version})")
    env = _run_env(cache)

    def finish(key: str, spec: RunSpec, result: dict) -> None:
        cache.store(key, spec, result, version)
        outcomes[key] = Outcome(spec, key, result["status"], result.get("metrics", {}), result.get("error", ""),
                                result.get("seconds", 0.0), False, str(cache.folder(key) / RUN_SUBDIR))
        n_done = sum(1 for o in outcomes.values() if not o.cached)
        state = "ok" if result["status"] == "ok" else f"FAILED: {result.get('error', '')}"
        log(f"[{n_done}/{len(todo)}] {spec.label} / {spec.variant} / seed {spec.seed}: {state} "
            f"({result.get('seconds', 0):.0f} s)")

    for _, spec in todo:
        if on_run is not None:
            on_run(spec)
    if todo:
        if use_ray or ray_address:
            _run_ray(todo, cache, env, ray_address, jobs, ray_upload, finish, log)
        elif jobs <= 1 or len(todo) == 1:
            for key, spec in todo:
                finish(key, spec, execute(spec, str(cache.folder(key) / RUN_SUBDIR), None, env))
        else:
            import multiprocessing

            with ProcessPoolExecutor(max_workers=min(jobs, len(todo)),
                                     mp_context=multiprocessing.get_context("spawn")) as pool:
                futs = {pool.submit(_execute_tuple, (spec, str(cache.folder(key) / RUN_SUBDIR), None, env)): (key, spec)
                        for key, spec in todo}
                for fut in as_completed(futs):
                    key, spec = futs[fut]
                    try:
                        result = fut.result()
                    except Exception as err:  # the worker process died
                        result = {"status": "failed", "error": one_line(f"worker: {type(err).__name__}: {err}"),
                                  "seconds": 0.0}
                    finish(key, spec, result)
    return [Outcome(**{**outcomes[k].__dict__, "spec": s}) for k, s in zip(keys, specs)]
