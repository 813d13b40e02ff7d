"""The command line's compilation cache (jaxadapt.cache): where it lives, how it is
switched off, and that tracing a cacheable program leaves diffrax's checks raising."""

from pathlib import Path

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxadapt import cache


def test_cache_directory_and_switches(monkeypatch, tmp_path):
    for var in ("JAXADAPT_CACHE", "JAXADAPT_CACHE_DIR", "JAX_COMPILATION_CACHE_DIR", "XDG_CACHE_HOME"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    assert cache.cache_dir() == tmp_path / ".cache" / "jaxadapt" / "jax"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache.cache_dir() == tmp_path / "xdg" / "jaxadapt" / "jax"
    monkeypatch.setenv("JAXADAPT_CACHE_DIR", str(tmp_path / "mine"))
    assert cache.cache_dir() == tmp_path / "mine"
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax"))
    assert cache.cache_dir() == tmp_path / "jax"  # the user's own jax setting wins
    for off in ("0", "off", "False", "no"):
        monkeypatch.setenv("JAXADAPT_CACHE", off)
        assert cache.cache_dir() is None and cache.enable_cache() is None
    monkeypatch.delenv("JAXADAPT_CACHE")
    assert cache.enable_cache(False) is None  # --no-cache


def _solve(ts, a):
    return diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, y, args: -a * y),
        diffrax.Tsit5(),
        ts[0],
        ts[-1],
        None,
        1.0,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-8),
        throw=False,
    ).ys


def test_cacheable_checks_remove_host_callbacks_and_do_not_leak():
    good = jnp.linspace(0.0, 1.0, 7)
    with cache.cacheable_checks():
        text = jax.jit(lambda ts, a: 2 * _solve(ts, a)).lower(good, 1.0).as_text()
    assert "callback" not in text  # so JAX's persistent cache may store it
    # afterwards a solve of the same shapes checks its save times again
    with pytest.raises(Exception, match="saveat.ts must be increasing"):
        jax.block_until_ready(jax.jit(lambda ts, a: _solve(ts, a) + 1)(good.at[3].set(0.9), 1.0))
    np.testing.assert_allclose(jax.jit(_solve)(good, 1.0)[-1], np.exp(-1.0), rtol=1e-5)
    assert isinstance(cache.default_dir(), Path)
