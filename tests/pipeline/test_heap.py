"""rosejax.heap: freed heap memory goes back to the system (glibc; elsewhere both are no-ops)."""

from __future__ import annotations

import sys

import pytest

from rosejax import heap


def _rss_mib() -> float:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:")) / 1024


@pytest.mark.skipif(heap._glibc() is None, reason="glibc only")
def test_trim_hands_back_the_holes_that_free_leaves():
    # 48 MiB of 1 KiB blocks (malloc's heap, not mmap), then one block above them that stays: the
    # freed blocks are a hole inside the heap that free() alone never returns
    blocks = [bytearray(1024) for _ in range(48 * 1024)]
    top = bytearray(1024)
    del blocks
    before = _rss_mib()
    assert heap.trim()
    assert before - _rss_mib() > 24
    assert len(top) == 1024
    assert heap.limit_arenas(heap.ARENAS)


def test_a_platform_without_glibc_does_nothing(monkeypatch):
    monkeypatch.setattr(sys, "platform", "darwin")
    assert heap._glibc() is None and not heap.trim() and not heap.limit_arenas()


def test_release_compiled_drops_the_compiled_programs_and_keeps_the_results():
    import logging

    import jax
    import jax.numpy as jnp

    compiles = []

    class Count(logging.Handler):
        def emit(self, record):
            if "Finished XLA compilation" in record.getMessage():
                compiles.append(record)

    logger, handler = logging.getLogger("jax"), Count()
    logger.addHandler(handler)
    old_level = logger.level
    logger.setLevel(logging.DEBUG)
    try:
        with jax.log_compiles(True):
            f = jax.jit(lambda x: jnp.sin(x) * 2.0 + x)
            x = jnp.arange(5.0)
            before = f(x)
            f(x)
            n = len(compiles)
            assert n >= 1  # compiled once, then cached
            heap.release_compiled()
            again = f(x)
    finally:
        logger.removeHandler(handler)
        logger.setLevel(old_level)
    assert len(compiles) > n  # the program was dropped: compiled again
    assert (again == before).all()
