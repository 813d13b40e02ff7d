"""Running one scenario: integrate, summarise, save."""

import diffrax
import equinox as eqx
import jax
import numpy as np

from .assemble import initial_state, make_loop
from .cache import cacheable_checks, lowered_program, storable_outputs
from .closed_loop import ClosedLoopState
from .files import finite_rows, write_npz
from .integrate import Rollout, simulate
from .metrics import Summary, summarise_trace, trace_fn
from .observer import ObserverState
from .regulator import RegulatorState
from .scenario import Scenario

storable_outputs(ClosedLoopState, ObserverState, RegulatorState, Summary)


def _solve(integrator, plant, design, initial, ts, truth):
    loop = make_loop(plant, design)
    # never differentiated: ForwardMode's plain while loop traces faster than the checkpointed one (same arithmetic)
    r = simulate(loop, initial_state(loop, initial), ts, integrator, adjoint=diffrax.ForwardMode())
    f = trace_fn(loop, design)
    trace = jax.vmap(f)(r.ts, r.states)
    summary = summarise_trace(r.ts, trace, r.valid, f(r.t_final, r.final), r.status, r.t_final, r.num_steps, truth)
    signals = {k: getattr(trace, k) for k in ("y", "u", "e1")}
    # the Rollout's fields, not the Module: the program's outputs are then storable
    return (r.ts, r.states, r.valid, r.final, r.t_final, r.status, r.num_steps), signals, trace.margin, summary


#: compiled solves of this process, by integrator and argument structure
_PROGRAMS: dict = {}


def _program(integrator, args):
    """The compiled solve for `args`' structure and shapes: traced once per process,
    or loaded traced from the cache's directory (`lowered_program`), so that a second
    `jaxadapt simulate` of the same shapes neither traces nor compiles."""
    shapes = jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct(np.shape(x), jax.typeof(x).dtype, weak_type=jax.typeof(x).weak_type), args
    )
    memo = (integrator, jax.tree_util.tree_structure(shapes), tuple(jax.tree_util.tree_leaves(shapes)))
    if memo not in _PROGRAMS:
        fn = lambda *a: _solve(integrator, *a)  # noqa: E731
        with cacheable_checks():  # the save grid is validated by the scenario loader
            _PROGRAMS[memo] = lowered_program(fn, shapes, ("solve", integrator)).compile()
    return _PROGRAMS[memo]


class Result(eqx.Module):
    """One scenario's rollout, its signals and its summary (numpy, host side;
    `summary.as_row()` names the status)."""

    rollout: Rollout
    signals: dict
    margin: np.ndarray
    summary: Summary


def run(scenario: Scenario) -> Result:
    """Simulate a scenario on its own settings."""
    args = (scenario.plant, scenario.design, scenario.initial, np.asarray(scenario.ts), scenario.truth)
    fields, sig, margin, summary = jax.device_get(_program(scenario.integrator, args)(*jax.tree_util.tree_leaves(args)))
    return Result(Rollout(*fields), sig, np.asarray(margin), summary)


def save_npz(path, result: Result, loop_matrices) -> None:
    """RUN.npz at exactly `path`: the valid part of the trajectory (an early stop truncates
    it, before the saved times of the stopping step that did not come out finite)."""
    r, s = result.rollout, result.signals
    keep = np.asarray(r.valid) & finite_rows(jax.tree_util.tree_leaves((r.states, s)))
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
