"""Running one scenario: integrate, summarise, save."""

import diffrax
import equinox as eqx
import jax
import numpy as np

from .assemble import initial_state, make_loop
from .cache import cacheable_checks
from .files import write_npz
from .metrics import Summary, summarise_trace, trace_fn
from .scenario import Scenario
from .simulate import Rollout, simulate


@eqx.filter_jit
def _solve(plant, design, initial, ts, integrator, truth):
    loop = make_loop(plant, design)
    # never differentiated: ForwardMode's plain while loop traces faster than the checkpointed one (same arithmetic)
    rollout = simulate(loop, initial_state(loop, initial), ts, integrator, adjoint=diffrax.ForwardMode())
    f = trace_fn(loop, design)
    trace = jax.vmap(f)(rollout.ts, rollout.states)
    r = rollout
    summary = summarise_trace(r.ts, trace, r.valid, f(r.t_final, r.final), r.status, r.t_final, r.num_steps, truth)
    signals = {k: getattr(trace, k) for k in ("y", "u", "e1")}
    return rollout, signals, trace.margin, summary


class Result(eqx.Module):
    """One scenario's rollout, its signals and its summary (numpy, host side;
    `summary.as_row()` names the status)."""

    rollout: Rollout
    signals: dict
    margin: np.ndarray
    summary: Summary


def run(scenario: Scenario) -> Result:
    """Simulate a scenario on its own settings."""
    with cacheable_checks():  # the save grid is validated by the scenario loader
        rollout, sig, margin, summary = _solve(
            scenario.plant, scenario.design, scenario.initial, scenario.ts, scenario.integrator, scenario.truth
        )
    return Result(jax.device_get(rollout), jax.device_get(sig), np.asarray(margin), jax.device_get(summary))


def save_npz(path, result: Result, loop_matrices) -> None:
    """RUN.npz at exactly `path`: the valid part of the trajectory (an early stop truncates it)."""
    r, s = result.rollout, result.signals
    keep = np.asarray(r.valid)
    data = {
        "t": np.asarray(r.ts)[keep],
        "y": s["y"][keep],
        "u": s["u"][keep],
        "e1": s["e1"][keep],
        "x_hat": r.states.observer.x_hat[keep],
        "B_hat": r.states.observer.B_hat[keep],
        "G_hat": r.states.observer.G_hat[keep],
        "K": r.states.regulator.K[keep],
        "plant_state": r.states.plant[keep],
        "certificate_margin": result.margin[keep],
        "status": np.array(result.summary.as_row()["status"]),
        "t_final": np.array(float(r.t_final)),
        **{k: np.asarray(v) for k, v in loop_matrices.items()},
    }
    write_npz(path, data)  # exactly `path`, whatever its suffix
