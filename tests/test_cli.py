"""The command line: simulate writes RUN.npz; reproduce settles every Section 4 scenario.
(In process: test_cli_errors.py runs the entry point as a real process too.)"""

import json

import diffrax
import equinox
import jax
import numpy as np
import pytest

import jaxadapt
from jaxadapt.cli import main


def test_simulate_writes_run_file(tmp_path):
    scenario = tmp_path / "s.toml"
    scenario.write_text(
        '[plant]\nq0 = [0.5, -0.3]\n[observer]\nx_hat_init = "at_rest"\n[simulation]\nt1 = 3.0\nsave_dt = 0.05\n'
    )
    assert (
        main(["simulate", str(scenario), "--out", str(tmp_path / "run.npz"), "--plots", str(tmp_path / "plots")]) == 0
    )
    with np.load(tmp_path / "run.npz") as f:  # closed here: an open NpzFile warns when collected
        run = dict(f)
    T = 61
    shapes = {
        "t": (T,),
        "y": (T, 2),
        "u": (T, 2),
        "x_hat": (T, 4),
        "B_hat": (T, 4, 2),
        "G_hat": (T, 4, 2),
        "K": (T, 2, 4),
        "plant_state": (T, 4),
    }
    for key, shape in shapes.items():
        assert run[key].shape == shape, key
    assert str(run["status"]) == "ok"
    np.testing.assert_allclose(run["y"][0], [0.5, -0.3])
    np.testing.assert_allclose(run["u"], np.einsum("tmn,tn->tm", run["K"], run["x_hat"]), rtol=1e-12)
    assert (tmp_path / "plots" / "angles.png").stat().st_size > 1000


def test_simulate_diverged_run_is_truncated(tmp_path, capsys):
    scenario = tmp_path / "s.toml"
    scenario.write_text("[controller]\nK_init = [[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]]\n[simulation]\nt1 = 5.0\n")
    assert main(["simulate", str(scenario), "--out", str(tmp_path / "run.npz")]) == 3
    assert "status diverged" in capsys.readouterr().out
    with np.load(tmp_path / "run.npz") as f:
        run = dict(f)
    assert str(run["status"]) == "diverged" and run["t"][-1] < 5.0
    assert all(np.all(np.isfinite(run[k])) for k in ("y", "u", "K", "B_hat"))


def test_reproduce(tmp_path, capsys):
    assert main(["reproduce", "--out", str(tmp_path / "out")]) == 0
    assert capsys.readouterr().err == ""  # no warning: K0 = 300 > ||k*|| in every scenario
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert set(summary) == {"fig3_4_random_init", "fig5", "fig6_7", "fig8_9"}
    for name, s in summary.items():
        assert s["status"] == "ok" and s["settled"], name
        assert s["final_abs_q"] < 0.01 and s["settling_time"] < s["horizon"]
        assert s["K_settled"] and s["B_hat_settled"] and s["G_hat_settled"], name
        assert s["warnings"] == [], name
    for fig in (
        "fig3_parameters_gains",
        "fig4_angles",
        "fig5_angles",
        "fig6_angles",
        "fig7_torques",
        "fig8_angles",
        "fig9_torques",
    ):
        assert (tmp_path / "out" / f"{fig}.png").stat().st_size > 1000


def test_run_file_leaves_out_saved_times_that_are_not_finite(tmp_path):
    """The stopping step's saved times can come out non-finite (an overflow, in
    float32): RUN.npz holds the finite part up to the stop, as README says."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from jaxadapt.run import run, save_npz
    from jaxadapt.scenario import from_dict

    result = run(from_dict({"simulation": {"t1": 0.5, "save_dt": 0.1}}))
    T = result.signals["u"].shape[0]
    signals = {**result.signals, "u": np.where(np.arange(T)[:, None] >= T - 2, np.nan, result.signals["u"])}
    states = jax.tree_util.tree_map(
        lambda x: np.where(np.arange(T).reshape(-1, *[1] * (x.ndim - 1)) == T - 3, np.inf, x), result.rollout.states
    )
    damaged = dataclasses.replace(result, signals=signals, rollout=dataclasses.replace(result.rollout, states=states))
    save_npz(tmp_path / "r.npz", damaged, {"A_m": jnp.eye(2)})
    with np.load(tmp_path / "r.npz") as f:
        assert np.allclose(f["t"], result.rollout.ts[: T - 3])
        assert all(np.all(np.isfinite(f[k])) for k in ("y", "u", "x_hat", "plant_state"))


def test_finite_rows_mark_each_saved_time_and_rollout():
    """What RUN.npz and a sweep's kept trajectories leave out: a saved time (of one
    rollout) where any value is not finite."""
    from jaxadapt.files import finite_rows

    x, y = np.zeros((2, 3, 4)), np.zeros((2, 3))
    x[1, 2, 0], y[0, 1] = np.nan, np.inf
    assert finite_rows([x, y], lead=2).tolist() == [[True, False, True], [True, True, False]]
    assert finite_rows([x[1]]).tolist() == [True, True, False]


def test_plots_of_a_run_stopped_at_its_first_saved_time(tmp_path):
    """One saved time (max_steps = 1): the plots are written, with no matplotlib
    warning (an error under this suite's filterwarnings)."""
    scenario = tmp_path / "s.toml"
    scenario.write_text("[simulation]\nmax_steps = 1\nt1 = 1.0\n")
    assert main(["simulate", str(scenario), "--out", str(tmp_path / "r.npz"), "--plots", str(tmp_path / "p")]) == 3
    with np.load(tmp_path / "r.npz") as f:
        assert f["t"].shape == (1,) and str(f["status"]) == "max_steps"
    assert (tmp_path / "p" / "angles.png").stat().st_size > 1000


def test_version_names_the_numerical_stack(capsys):
    """`jaxadapt --version`: the installed versions of jaxadapt and what it runs on, exit 0."""
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    for name, module in (("jaxadapt", jaxadapt), ("jax", jax), ("diffrax", diffrax), ("equinox", equinox)):
        assert f"{name} {module.__version__}" in out, out
