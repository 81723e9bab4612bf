"""Memory on long clips: peak RSS, RSS along the clip and where the host memory goes.

    python benchmarks/bench_memory.py SEQ [SEQ ...] [--set key=value ...] [--every 100] [--json OUT]

Runs the pipeline's stages as ``rosejax.pipeline.driver.run_slam`` does (start-up, the online
loop, the back-end stages, the result) on each sequence, one process per sequence is best
(``ru_maxrss`` is the process's peak): a sampler thread reads VmRSS every 0.2 s, and every
``--every`` frames (and after each back-end stage) the bytes held by each part of the run's
state are summed (numpy and JAX arrays reachable from it, each counted once):

- ``keyframes``: the keyframe store (image, pseudo-depth, confidence, static mask per keyframe);
- ``masks``: the per-frame mask store (the masker's online masks, then the rounds');
- ``masker``: the masker's history (long-term candidates, window, backfill flows / Lab images);
- ``front``: the front end (the bundle adjustment's non-keyframe observations, carving views);
- ``slam``: the step's pytree (the Gaussian pool and the keyframe ring);
- ``views``: the refinement's decoded non-keyframe images (Context._views).

Prints one line per checkpoint and a summary row: frames, keyframes, peak RSS (MiB), RSS at frame
500 and at the end of the online loop, s/frame, and the load average (``os.getloadavg``).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import threading
import time
from pathlib import Path

import numpy as np


def rss_mib() -> float:
    """The process's resident set now (VmRSS), MiB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class Sampler(threading.Thread):
    """VmRSS every ``period`` seconds: (seconds since start, MiB) samples and the max."""

    def __init__(self, period: float = 0.2):
        super().__init__(daemon=True)
        self.period, self.samples, self.max = period, [], 0.0
        self._halt, self.t0 = threading.Event(), time.perf_counter()

    def run(self):
        while not self._halt.is_set():
            r = rss_mib()
            self.max = max(self.max, r)
            self.samples.append((round(time.perf_counter() - self.t0, 2), round(r, 1)))
            self._halt.wait(self.period)

    def stop(self):
        self._halt.set()
        self.join()


def nbytes(obj, seen: set | None = None) -> int:
    """Bytes of the numpy / JAX arrays reachable from ``obj`` (dataclasses, dicts, lists, tuples,
    objects' __dict__), each array counted once (packed stores report their own ``nbytes``)."""
    import jax

    seen = set() if seen is None else seen
    if id(obj) in seen:
        return 0
    seen.add(id(obj))
    if isinstance(obj, np.ndarray):
        return int(obj.nbytes) if obj.base is None or id(obj.base) not in seen else 0
    if isinstance(obj, jax.Array):
        return int(obj.nbytes)
    if hasattr(obj, "memory_bytes") and callable(obj.memory_bytes):
        return int(obj.memory_bytes())
    if isinstance(obj, dict):
        return sum(nbytes(k, seen) + nbytes(v, seen) for k, v in obj.items())
    if isinstance(obj, (list, tuple, set, frozenset)):
        return sum(nbytes(v, seen) for v in obj)
    if isinstance(obj, (str, bytes, int, float, bool, type(None))):
        return 0
    d = getattr(obj, "__dict__", None)
    if d is not None:
        return nbytes(d, seen)
    slots = getattr(type(obj), "__slots__", ())
    return sum(nbytes(getattr(obj, k, None), seen) for k in slots)


def breakdown(ctx, s) -> dict:
    """MiB held by each part of the run's state (see the module doc)."""
    mib = 1 << 20
    parts = dict(keyframes=s.keyframes, masks=s.masks, masker=getattr(s.masker, "state", s.masker), front=s.front,
                 slam=s.slam, views=ctx._views)
    return {k: round(nbytes(v) / mib, 1) for k, v in parts.items()}


def run(path: Path, overrides: list[str], every: int, log, record: str | None = None) -> dict:
    from rosejax.config import load_config
    from rosejax.io import open_sequence
    from rosejax.pipeline import online
    from rosejax.pipeline.context import build_context, calibration_arg
    from rosejax.pipeline.outputs import run_result
    from rosejax.pipeline.replay import backend_stages, run_stage

    cfg = load_config(None, overrides)
    d = cfg["data"]
    seq = open_sequence(path, size=tuple(d["size"]) if d["size"] else None,
                        calibration=calibration_arg(d["calibration"]))
    sampler = Sampler()
    sampler.start()
    t0 = time.perf_counter()
    ctx = build_context(seq, cfg, log=lambda m: None, record=record)
    points = []

    def point(label, s, frame=None):
        p = dict(at=label, frame=frame, rss_mib=round(rss_mib(), 1), peak_mib=round(peak_mib(), 1),
                 n_kf=len(s.keyframes), s=round(time.perf_counter() - t0, 1), load=round(os.getloadavg()[0], 2),
                 capacity=int(s.capacity), gaussians=int(np.asarray(s.pool.active).sum()),
                 pool_capacity=int(s.pool.capacity), refine_views=int(s.refine_views),
                 **breakdown(ctx, s))
        points.append(p)
        log(json.dumps(p))

    s = online.start(ctx)
    rss_at = {}
    for t in range(s.front.kf + 1, ctx.n):
        s = online.process_frame(ctx, s, t)
        rss_at[t] = rss_mib()
        if (t + 1) % every == 0:
            point("online", s, t + 1)
    s = online.finish(ctx, s)
    t_online = time.perf_counter() - t0
    point("finish", s, ctx.n)
    for name, args in backend_stages(ctx):
        s = run_stage(ctx, name, s, *args)
        point(name, s)
    r = run_result(ctx, s)
    wall = time.perf_counter() - t0
    sampler.stop()
    n = len(seq)
    frames = sorted(rss_at)
    mid = [rss_at[t] for t in frames if t >= min(500, n // 3)]
    row = dict(sequence=str(path), frames=n, keyframes=len(r.keyframes), peak_rss_mib=round(peak_mib(), 1),
               sampled_max_mib=round(sampler.max, 1),
               rss_online_at_500=round(rss_at.get(min(500, frames[-1]), float("nan")), 1),
               rss_online_end=round(rss_at[frames[-1]], 1),
               rss_online_growth=round(max(mid) / min(mid) - 1, 3) if mid else None,
               wall_s=round(wall, 1), s_per_frame=round(wall / n, 3), online_s_per_frame=round(t_online / n, 3),
               refine_views=s.refine_views, gaussians=int(np.asarray(r.pool.active).sum()),
               loadavg=[round(x, 2) for x in os.getloadavg()], overrides=overrides, points=points,
               rss_samples=sampler.samples[:: max(1, len(sampler.samples) // 400)])
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seq", nargs="+", help="sequence folders (e.g. python -m rosejax.data.synthetic --frames 1500)")
    ap.add_argument("--set", action="append", default=[], help="config override")
    ap.add_argument("--every", type=int, default=100, help="state breakdown every this many frames")
    ap.add_argument("--json", help="write the rows (with the RSS samples) here")
    ap.add_argument("--record", help="save each back-end stage's input here (python -m rosejax.replay; one sequence)")
    args = ap.parse_args()
    rows = []
    for p in args.seq:
        r = run(Path(p), args.set, args.every, lambda m: print(m, flush=True), args.record)
        rows.append(r)
        print(f"{Path(p).name}: {r['frames']} frames, {r['keyframes']} keyframes, peak RSS {r['peak_rss_mib']:.0f} MiB "
              f"(online: {r['rss_online_at_500']:.0f} MiB at frame 500, {r['rss_online_end']:.0f} at the end, growth "
              f"{r['rss_online_growth']}), {r['s_per_frame']:.3f} s/frame ({r['wall_s']:.0f} s), "
              f"{r['refine_views']} refinement views, load {r['loadavg']}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
