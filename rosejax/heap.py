"""The C heap of a long run (glibc only; elsewhere these do nothing).

glibc's malloc gives each thread that allocates its own arena (up to 8 per core) and keeps what is
freed there for reuse. XLA's worker threads allocate and free the renderer's and the solvers'
buffers on whichever thread runs them, so freed memory piles up in many arenas and in the holes of
the main heap. On a teddy run, ``malloc_trim`` handed back 0.1-0.4 GB of a 1.8-2.5 GB process.
Fewer arenas (:func:`limit_arenas`, before the first thread starts) and a trim between stages
(:func:`trim`) keep the resident set near what is live, and so does dropping the compiled
programs between stages (:func:`release_compiled`). None of them changes a result.
"""

from __future__ import annotations

import ctypes
import functools
import sys

#: mallopt's parameter for the number of arenas (malloc.h)
M_ARENA_MAX: int = -8
#: the arenas a run keeps: one for the main thread, one shared by the worker threads
ARENAS: int = 2


@functools.cache
def _load_glibc():
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:  # musl and others: their malloc has no arenas to tune
        return None
    return libc if hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim") else None


def _glibc():
    return _load_glibc() if sys.platform.startswith("linux") else None


def limit_arenas(n: int = ARENAS) -> bool:
    """At most ``n`` malloc arenas from now on (threads started before keep theirs). -> applied."""
    libc = _glibc()
    return bool(libc is not None and libc.mallopt(M_ARENA_MAX, int(n)) == 1)


def trim() -> bool:
    """Hand the heap's free pages back to the system. -> whether any were."""
    libc = _glibc()
    return bool(libc is not None and libc.malloc_trim(0) == 1)


def release_compiled() -> None:
    """Drop every program JAX has compiled in this process (``jax.clear_caches``), then trim.

    Between the back-end stages of ``python -m rosejax.run`` (``run_slam(release_compiled=True)``):
    the online loop's and each stage's executables stay cached otherwise, and they were most of
    the back end's growth (tum_fr3_teddy: peak RSS 2298 -> 1725 MiB). With the persistent
    compilation cache on (``rosejax.xla_cache``) a stage's programs load back from disk; without
    it they compile again. Not a library default: it empties the caller's caches too.
    """
    import jax

    jax.clear_caches()
    trim()
