"""The command line's compilation cache (jaxadapt.cache): where it lives, how it is
switched off, and that tracing a cacheable program leaves diffrax's checks raising."""

import os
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


def test_a_misspelt_cache_switch_is_an_error(monkeypatch, capsys):
    """`JAXADAPT_CACHE=of` names the variable and exits 2 instead of leaving the cache on."""
    from jaxadapt.cli import main

    for word in ("0", "OFF", " yes ", "1", ""):
        monkeypatch.setenv("JAXADAPT_CACHE", word)
        assert cache.switch_error() is None
    monkeypatch.setenv("JAXADAPT_CACHE", "of")
    assert main(["simulate", "no-such.toml", "--out", "r.npz"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxadapt: error: JAXADAPT_CACHE:") and "'of'" in err and err.count("\n") == 1, err


@pytest.mark.skipif(not Path("/proc/self/fdinfo").is_dir(), reason="needs Linux's /proc")
def test_a_cache_directory_that_cannot_be_written_is_not_used(monkeypatch, tmp_path, capsys):
    """A cache path that is a file, or a folder no file can be created in (even by
    root: /proc), runs uncached with one line on stderr, not a warning per program."""
    before = jax.config.jax_compilation_cache_dir
    (tmp_path / "afile").write_text("")
    monkeypatch.delenv("JAXADAPT_CACHE", raising=False)
    try:
        for var, path in [
            ("JAXADAPT_CACHE_DIR", tmp_path / "afile"),
            ("JAXADAPT_CACHE_DIR", Path("/proc/self/fdinfo")),
            ("JAX_COMPILATION_CACHE_DIR", Path("/proc/self/fdinfo")),
        ]:
            monkeypatch.setenv(var, str(path))
            assert cache.enable_cache() is None
            assert jax.config.jax_compilation_cache_dir is None and cache.export_dir() is None
            err = capsys.readouterr().err
            assert err.count("\n") == 1 and f"without the compilation cache: cannot write to {path}" in err
            monkeypatch.delenv(var)
        monkeypatch.setenv("JAXADAPT_CACHE_DIR", str(tmp_path / "ok"))
        assert cache.enable_cache() == tmp_path / "ok" and capsys.readouterr().err == ""
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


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


def test_lowered_program_is_stored_once_and_loaded_by_its_key(tmp_path, monkeypatch):
    """With the cache on, `lowered_program` stores the lowered program under a digest
    of its key and arguments' shapes; the same key loads it without tracing, another
    key or another shape traces afresh, and a damaged file is replaced."""
    monkeypatch.setattr(cache, "export_dir", lambda: tmp_path)
    traced = []

    def fn(tree, scale):  # not jitted: every trace runs this body
        traced.append(1)
        return {"y": tree["a"] * scale + jnp.sum(tree["b"])}

    args = ({"a": jax.ShapeDtypeStruct((3,), jnp.float64), "b": jax.ShapeDtypeStruct((2,), jnp.float64)},)
    args += (jax.ShapeDtypeStruct((), jnp.float64),)
    real = ({"a": np.arange(3.0), "b": np.ones(2)}, np.float64(2.0))
    want = np.arange(3.0) * 2 + 2

    def run(key, args=args, real=real):
        return cache.lowered_program(fn, args, key).compile()(*jax.tree_util.tree_leaves(real))["y"]

    np.testing.assert_array_equal(run(("k", np.ones(2))), want)
    stored = list(tmp_path.glob("*.jaxexport"))
    assert len(stored) == 1 and len(traced) == 1
    np.testing.assert_array_equal(run(("k", np.ones(2))), want)
    assert len(traced) == 1  # loaded, not traced
    np.testing.assert_array_equal(run(("k", np.array([1.0, 2.0]))), want)  # a constant changed: a new entry
    longer = ({"a": jax.ShapeDtypeStruct((4,), jnp.float64), "b": args[0]["b"]}, args[1])
    np.testing.assert_array_equal(
        run(("k", np.ones(2)), longer, ({"a": np.arange(4.0), "b": np.ones(2)}, 2.0)), [2, 4, 6, 8]
    )
    assert len(traced) == 3
    assert len(list(tmp_path.glob("*.jaxexport"))) == 3
    stored[0].write_bytes(b"damaged")
    np.testing.assert_array_equal(run(("k", np.ones(2))), want)
    assert len(traced) == 4 and stored[0].read_bytes() != b"damaged"
    monkeypatch.setattr(jax.export.Exported, "serialize", lambda self: (_ for _ in ()).throw(ImportError("no")))
    np.testing.assert_array_equal(run(("k", np.ones(3))), want)  # cannot be stored: runs, nothing written
    assert len(traced) == 5 and len(list(tmp_path.glob("*.jaxexport"))) == 3
    monkeypatch.setattr(cache, "export_dir", lambda: None)
    np.testing.assert_array_equal(run(("k", np.ones(2))), want)  # the cache off: traced, nothing stored
    assert len(traced) == 6
    monkeypatch.setattr(cache, "export_dir", lambda: tmp_path)
    host = lambda tree, scale: fn(tree, jax.pure_callback(np.float64, jax.ShapeDtypeStruct((), jnp.float64), scale))  # noqa: E731
    got = cache.lowered_program(host, args, ("callback",)).compile()(*jax.tree_util.tree_leaves(real))["y"]
    np.testing.assert_array_equal(got, want)  # a host callback cannot be exported: runs, nothing written
    assert len(list(tmp_path.glob("*.jaxexport"))) == 3


def test_exported_programs_are_pruned_to_the_most_recently_used(tmp_path, monkeypatch):
    monkeypatch.setattr(cache, "export_dir", lambda: tmp_path)
    monkeypatch.setattr(cache, "MAX_EXPORTED", 2)
    args = (jax.ShapeDtypeStruct((2,), jnp.float64),)
    for k in range(3):
        cache.lowered_program(lambda x: x + 1.0, args, ("prune", k))
        if k == 0:
            first = next(tmp_path.glob("*.jaxexport"))
            os.utime(first, (1.0, 1.0))  # long unused
    files = list(tmp_path.glob("*.jaxexport"))
    assert len(files) == 2 and first not in files


def test_a_scenario_s_solve_is_stored_and_loads_with_identical_results(tmp_path, monkeypatch):
    """`jaxadapt.run.run` stores its traced solve (outputs of NamedTuples, storable); a
    later process (here: an emptied in-process table) loads it without tracing, and the
    loaded, the stored and the plain traced programs give the same bits."""
    import jaxadapt.run as run_mod
    from jaxadapt.scenario import from_dict

    scenario = from_dict({"plant": {"q0": [0.5, -0.3]}, "simulation": {"t1": 2.0, "save_dt": 0.1}})
    leaves = lambda result: jax.tree_util.tree_leaves(  # noqa: E731
        (result.rollout, result.signals, result.margin, result.summary)
    )
    monkeypatch.setattr(run_mod, "_PROGRAMS", {})
    monkeypatch.setattr(cache, "export_dir", lambda: None)
    plain = leaves(run_mod.run(scenario))  # traced, not stored
    assert not list(tmp_path.glob("*.jaxexport"))

    monkeypatch.setattr(cache, "export_dir", lambda: tmp_path)
    monkeypatch.setattr(run_mod, "_PROGRAMS", {})
    stored = leaves(run_mod.run(scenario))
    assert len(list(tmp_path.glob("*.jaxexport"))) == 1

    monkeypatch.setattr(run_mod, "_PROGRAMS", {})
    monkeypatch.setattr(run_mod, "_solve", lambda *a: pytest.fail("traced again instead of loaded"))
    loaded = leaves(run_mod.run(scenario))
    assert len(plain) == len(stored) == len(loaded) > 20
    for a, b, c in zip(plain, stored, loaded, strict=True):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(b, c)


_ONE_DEVICE = """
import hashlib, sys, jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
from jaxadapt.cache import enable_cache
enable_cache()
f = jax.jit(lambda x: jax.lax.scan(lambda c, _: (jnp.sin(c) @ c.T / 4 + jnp.cos(c), None), x, None, length=50)[0])
out = f(jnp.linspace(0.0, 1.0, 64).reshape(8, 8))
print(len(jax.devices()), hashlib.sha256(np.asarray(out).tobytes()).hexdigest())
"""


def test_a_one_device_program_loads_whatever_the_host_device_count(tmp_path):
    """A one-device program compiled in a process of 2 host devices (as `jaxadapt
    sweep` makes) is loaded, not compiled again, by processes of 1 and 3 (jax's own key
    holds the host's topology: `cache._one_device_keys`), with the same bits."""
    import subprocess
    import sys

    def run(devices: int):
        flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}"
        env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": flags, cache.ENV_DIR: str(tmp_path)}
        done = subprocess.run([sys.executable, "-c", _ONE_DEVICE], env=env, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-2000:]
        return done.stdout.split(), sorted(p.name for p in tmp_path.iterdir())

    (two, digest), files = run(2)
    assert two == "2" and any(name.startswith("jit_") for name in files)
    for devices in (1, 3):
        (count, again), now = run(devices)
        assert count == str(devices) and again == digest
        assert now == files, f"{devices} device(s) compiled again: {sorted(set(now) - set(files))}"
