"""Unit tests run with jit disabled (Python-level logic checked eagerly on the CPU); tests
marked ``compiled`` run jit-compiled end to end."""

import jax
import pytest


@pytest.fixture(autouse=True)
def _jit_mode(request):
    if request.node.get_closest_marker("compiled"):
        yield
    else:
        with jax.disable_jit():
            yield
