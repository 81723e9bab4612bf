"""JAX's persistent compilation cache for the command-line runs.

A run compiles the same programs every time: the mapping step, the renderer, the bundle
adjustment (its shapes bucketed: STAR_BUCKET, POINT_BUCKET), the refinement. XLA:CPU can write
each compiled executable to disk and load it in the next process; on teddy's bundle-adjustment
stage that took 50.2 s cold and 38.6 s from the cache, with the same poses bit for bit.

``python -m rosejax.run`` turns it on (:func:`enable`); the library itself never does (no hidden
global state). The folder is keyed by the jax and jaxlib versions and the CPU's model and
feature flags: XLA:CPU compiles for the host it runs on, and an executable from another jaxlib
or a CPU with other instructions must never be loaded (SIGILL, or a crash in the loader).
``ROSEJAX_XLA_CACHE=0`` turns it off; ``ROSEJAX_XLA_CACHE=DIR`` puts it in DIR.
"""

from __future__ import annotations

import hashlib
import os
import platform
from pathlib import Path

#: only programs that took at least this long to compile are written (JAX's default is 1 s):
#: the bundle adjustment's and the step's take 0.3-3 s each, the many small ones are cheaper
#: to compile than to read back
MIN_COMPILE_SECONDS: float = 0.3
#: what the environment variable takes to turn the cache off
_OFF = ("0", "off", "no", "false", "none")


def host_key() -> str:
    """A short hash of what an XLA:CPU executable depends on: jax and jaxlib versions, the
    machine, and the CPU's model name and feature flags (Linux: /proc/cpuinfo)."""
    import jax
    import jaxlib

    parts = [f"jax={jax.__version__}", f"jaxlib={jaxlib.__version__}", platform.machine(), platform.system()]
    try:
        with open("/proc/cpuinfo") as f:
            info = f.read().splitlines()
        keep = ("model name", "flags", "Features", "CPU part", "CPU implementer")
        parts += sorted({line.split(":", 1)[1].strip() for line in info
                         if ":" in line and line.split(":", 1)[0].strip() in keep})
    except OSError:
        parts.append(platform.processor())
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]


def cache_dir() -> Path | None:
    """Where the cache goes: $ROSEJAX_XLA_CACHE, else $XDG_CACHE_HOME (or ~/.cache)/rosejax/xla,
    in a subfolder per :func:`host_key`; None when ROSEJAX_XLA_CACHE turns it off."""
    env = os.environ.get("ROSEJAX_XLA_CACHE", "").strip()
    if env.lower() in _OFF:
        return None
    root = Path(env) if env else Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "rosejax" / "xla"
    return root.expanduser() / host_key()


def enable() -> Path | None:
    """Turn JAX's persistent compilation cache on in :func:`cache_dir` (before the first
    compile). -> the folder, or None when it is off or can't be created (a run then compiles as
    without it)."""
    path = cache_dir()
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    import jax

    try:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
        jax.config.update("jax_compilation_cache_dir", str(path))
    except (AttributeError, KeyError, ValueError):  # a jax without these options: no cache
        return None
    return path
