"""The command line: simulate writes RUN.npz; reproduce settles every Section 4 scenario."""

import json
import subprocess
import sys

import numpy as np


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "jaxadapt.cli", *args], capture_output=True, text=True, cwd=cwd)


def test_simulate_writes_run_file(tmp_path):
    scenario = tmp_path / "s.toml"
    scenario.write_text(
        '[plant]\nq0 = [0.5, -0.3]\n[observer]\nx_hat_init = "at_rest"\n[simulation]\nt1 = 3.0\nsave_dt = 0.05\n'
    )
    p = _cli("simulate", str(scenario), "--out", str(tmp_path / "run.npz"), "--plots", str(tmp_path / "plots"))
    assert p.returncode == 0, p.stderr
    run = np.load(tmp_path / "run.npz")
    T = 61
    shapes = {"t": (T,), "y": (T, 2), "u": (T, 2), "x_hat": (T, 4), "B_hat": (T, 4, 2), "G_hat": (T, 4, 2),
              "K": (T, 2, 4), "plant_state": (T, 4)}
    for key, shape in shapes.items():
        assert run[key].shape == shape, key
    assert str(run["status"]) == "ok"
    np.testing.assert_allclose(run["y"][0], [0.5, -0.3])
    np.testing.assert_allclose(run["u"], np.einsum("tmn,tn->tm", run["K"], run["x_hat"]), rtol=1e-12)
    assert (tmp_path / "plots" / "angles.png").stat().st_size > 1000


def test_simulate_diverged_run_is_truncated(tmp_path):
    scenario = tmp_path / "s.toml"
    scenario.write_text("[controller]\nK_init = [[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]]\n[simulation]\nt1 = 5.0\n")
    p = _cli("simulate", str(scenario), "--out", str(tmp_path / "run.npz"))
    assert p.returncode == 3 and "diverged" in p.stdout
    run = np.load(tmp_path / "run.npz")
    assert str(run["status"]) == "diverged" and run["t"][-1] < 5.0
    assert all(np.all(np.isfinite(run[k])) for k in ("y", "u", "K", "B_hat"))


def test_reproduce(tmp_path):
    p = _cli("reproduce", "--out", str(tmp_path / "out"))
    assert p.returncode == 0, p.stdout + p.stderr
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert set(summary) == {"fig3_4_random_init", "fig5", "fig6_7", "fig8_9"}
    for name, s in summary.items():
        assert s["status"] == "ok" and s["settled"], name
        assert s["final_abs_q"] < 0.01 and s["settling_time"] < s["horizon"]
        assert s["K_settled"] and s["B_hat_settled"] and s["G_hat_settled"], name
    for fig in ("fig3_parameters_gains", "fig4_angles", "fig5_angles", "fig6_angles", "fig7_torques", "fig8_angles", "fig9_torques"):
        assert (tmp_path / "out" / f"{fig}.png").stat().st_size > 1000
