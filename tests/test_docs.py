"""The docs say what the code does (issue 9, 7): the README's Python snippet
prints "ok"; K0 <= ||k*|| is accepted with a warning that the outputs record;
statuses are named values (a rollout's and a summary's); the test command uses every core."""

import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxadapt
from jaxadapt import cli
from jaxadapt.integrate import Status
from jaxadapt.metrics import Summary
from jaxadapt.scenario import from_dict

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_readme_snippet_prints_a_named_status():
    snippet = re.search(r"```python\n(.*?)```", README, re.S).group(1)
    # verbatim after a prelude that loads its programs from the tests' compilation cache
    # (diffrax's checks as NaNs, so that its programs are cached; a NaN fails below)
    prelude = "from jaxadapt.cache import enable_cache\nenable_cache()\n"
    env = {**os.environ, "EQX_ON_ERROR": "nan"}
    p = subprocess.run(
        [sys.executable, "-c", prelude + snippet], capture_output=True, text=True, cwd=ROOT, env=env, timeout=600
    )
    assert p.returncode == 0, p.stderr
    status, settling = p.stdout.split()
    assert status == "ok" and 0 < float(settling) < 20


def test_status_is_named_on_the_host_and_an_int_under_jit():
    assert [str(s) for s in Status] == ["ok", "diverged", "max_steps"]
    assert Status(jnp.asarray(1)) is Status.diverged and Status(np.int32(2)) is Status.max_steps
    assert f"{Status.ok}" == "ok" and Status.diverged == 1

    def rollout(status):
        return jaxadapt.Rollout(
            ts=jnp.zeros(2),
            states=None,
            valid=jnp.ones(2, bool),
            final=None,
            t_final=jnp.asarray(0.0),
            status=status,
            num_steps=jnp.asarray(1),
        )

    assert rollout(jnp.asarray(0)).status_name is Status.ok and str(rollout(jnp.asarray(0)).status_name) == "ok"
    batch = jax.jit(lambda r: r.status)(rollout(jnp.asarray([0, 1, 2])))
    assert jnp.issubdtype(batch.dtype, jnp.integer)  # inside jit it stays an int array
    assert list(rollout(batch).status_name) == ["ok", "diverged", "max_steps"]


def test_summary_as_row_names_the_status_and_gives_plain_values():
    fields = Summary._fields
    one = Summary(*[np.float64(0.5)] * len(fields))._replace(status=np.int32(1), settled=np.bool_(1))
    row = one.as_row()
    assert list(row) == list(fields) and row["status"] == "diverged" and row["settled"] is True
    assert all(type(v) in (str, bool, float) for v in row.values())
    batch = Summary(*[np.zeros(3)] * len(fields))._replace(status=np.array([2, 0, 1]))
    assert list(batch.as_row()["status"]) == ["max_steps", "ok", "diverged"]


def test_k0_not_above_kstar_warns():
    assert from_dict({}).warnings == ()  # K0 = 300 > ||k*|| = 229
    (w,) = from_dict({"controller": {"K0": 100.0}}).warnings
    assert w.startswith("[controller] K0: 100 is not above ||k*|| = 228.8") and "Theorem 3" in w
    # the perturbed arm of Figures 8, 9 has ||k*|| = 176: K0 = 200 is then fine
    assert (
        from_dict({"plant": {"L1": 0.7, "L2": 1.3, "M1": 1.3, "M2": 0.7}, "controller": {"K0": 200.0}}).warnings == ()
    )


def test_k0_warning_on_stderr_and_in_summaries(tmp_path, monkeypatch, capsys):
    from jaxadapt.sweep import from_spec_dict
    from jaxadapt.sweep.report import summarise
    from jaxadapt.sweep.store import columns

    (tmp_path / "k0.toml").write_text("[controller]\nK0 = 100.0\n[simulation]\nt1 = 0.5\nsave_dt = 0.05\n")
    monkeypatch.chdir(tmp_path)
    assert cli.main(["simulate", "k0.toml", "--out", "r.npz"]) in (0, 3)
    err = capsys.readouterr().err
    assert err.startswith("jaxadapt: warning: [controller] K0: 100 is not above ||k*||")
    spec = from_spec_dict({"sweep": {"n": 2}, "cases": {"low": {"scenario": {"controller": {"K0": 100.0}}}, "ok": {}}})
    rows = {k: np.zeros(4) for k in columns(spec)}
    rows.update(
        case=np.array(["low", "low", "ok", "ok"]),
        controller=np.array(["adaptive"] * 4),
        status=np.array(["ok"] * 4),
        settled=np.ones(4, bool),
        index=np.array([0, 1, 0, 1]),
    )
    warnings = summarise(spec, rows)["warnings"]
    assert list(warnings) == ["low"] and "K0: 100 is not above" in warnings["low"][0]


@pytest.mark.parametrize("path", ["README.md", ".ci/run"])
def test_test_command_uses_every_core(path):
    text = (ROOT / path).read_text()
    assert re.search(r"pytest -q -n auto", text), path
