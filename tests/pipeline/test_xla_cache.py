"""Where the persistent compilation cache of the command-line runs goes, and when it is off."""

from pathlib import Path

from rosejax import xla_cache


def test_cache_folder_follows_the_environment_and_is_keyed_by_host(monkeypatch, tmp_path):
    monkeypatch.delenv("ROSEJAX_XLA_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    key = xla_cache.host_key()
    assert len(key) == 16 and key == xla_cache.host_key()  # stable within a host
    assert xla_cache.cache_dir() == tmp_path / "xdg" / "rosejax" / "xla" / key
    monkeypatch.setenv("ROSEJAX_XLA_CACHE", str(tmp_path / "mine"))
    assert xla_cache.cache_dir() == tmp_path / "mine" / key
    for off in ("0", "off", "FALSE"):
        monkeypatch.setenv("ROSEJAX_XLA_CACHE", off)
        assert xla_cache.cache_dir() is None and xla_cache.enable() is None


def test_host_key_changes_with_the_jaxlib_version(monkeypatch):
    import jaxlib

    key = xla_cache.host_key()
    monkeypatch.setattr(jaxlib, "__version__", "0.0.0-other")
    assert xla_cache.host_key() != key


def test_enable_sets_jax_to_the_folder(tmp_path):
    """In a child process: a test process must not switch its own cache on."""
    import os
    import subprocess
    import sys

    code = ("import jax; from rosejax import xla_cache; p = xla_cache.enable(); "
            "print(p); print(jax.config.jax_compilation_cache_dir)")
    env = {**os.environ, "ROSEJAX_XLA_CACHE": str(tmp_path / "c"), "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    path, configured = out.stdout.split()
    assert Path(path).is_dir() and Path(path).parent == tmp_path / "c" and configured == path
