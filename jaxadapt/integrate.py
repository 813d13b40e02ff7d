"""Integrating the closed loop with diffrax; rollout statuses."""

import enum
from collections.abc import Callable
from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._types import Array, Bool, Float, Int, Scalar
from .closed_loop import ClosedLoop, ClosedLoopState

STATUSES = ("ok", "diverged", "max_steps")
OK, DIVERGED, MAX_STEPS = 0, 1, 2


class Status(enum.IntEnum):
    """A rollout's status, named on the host side (like diffrax's `RESULTS`).

    Inside `jit` and `vmap` a status stays an integer array (0, 1, 2);
    `Status(rollout.status)` or `rollout.status_name` names it, and it prints as
    "ok", "diverged" or "max_steps"."""

    ok = OK
    diverged = DIVERGED
    max_steps = MAX_STEPS

    def __str__(self) -> str:
        return self.name

    @classmethod
    def _missing_(cls, value):
        try:  # a 0-d numpy or jax array
            code = int(value)
        except (TypeError, ValueError):
            return None
        return cls._value2member_map_.get(code) if code == value else None  # 7, 1.5: a ValueError


class RK4(diffrax.AbstractERK):
    """The classical fourth-order Runge-Kutta method, for fixed-step runs."""

    tableau: ClassVar[diffrax.ButcherTableau] = diffrax.ButcherTableau(
        a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
        b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
        b_error=np.zeros(4),
        c=np.array([0.5, 0.5, 1.0]),
    )
    interpolation_cls: ClassVar[Callable] = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

    def order(self, terms):
        return 4


SOLVERS = {"tsit5": diffrax.Tsit5, "dopri5": diffrax.Dopri5, "dopri8": diffrax.Dopri8, "rk4": RK4}
BATCHINGS = ("vmap", "unrolled")


class Integrator(eqx.Module):
    """How to integrate: solver, tolerances (adaptive) or step `dt` (fixed), limits.

    A rollout is stopped and marked "diverged" as soon as a state is non-finite,
    max|y| exceeds `y_max`, or any state exceeds `state_max` in magnitude.
    `batching="unrolled"` evaluates the vector field of a vmapped batch in the
    unrolled batch-last form of `jaxadapt.unroll` (same results, faster on the CPU).
    `checkpoint=True`: reverse mode through fixed steps in lockstep
    (`jaxadapt.engine.simulate_lockstep`) keeps the state at the saved times only and
    recomputes the steps between them (the same gradient, in less memory and time).
    """

    solver: str = eqx.field(static=True, default="tsit5")
    rtol: float = eqx.field(static=True, default=1e-8)
    atol: float = eqx.field(static=True, default=1e-10)
    dt: float | None = eqx.field(static=True, default=None)
    max_steps: int = eqx.field(static=True, default=200_000)
    y_max: float = eqx.field(static=True, default=np.pi)
    state_max: float = eqx.field(static=True, default=1e6)
    batching: str = eqx.field(static=True, default="vmap")
    checkpoint: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        if self.batching not in BATCHINGS:
            raise ValueError(f"batching must be one of {BATCHINGS}, got {self.batching!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {sorted(SOLVERS)}, got {self.solver!r}")
        if self.dt is None and self.solver == "rk4":
            raise ValueError("solver 'rk4' has no error estimate: give a fixed step dt")
        for name in ("rtol", "atol", "y_max", "state_max"):
            if not (getattr(self, name) > 0 and np.isfinite(getattr(self, name))):
                raise ValueError(f"{name} must be positive and finite, got {getattr(self, name)}")
        if not self.rtol < 1:
            raise ValueError(f"rtol is a relative tolerance and must be below 1, got {self.rtol}")
        if self.dt is not None and not (self.dt > 0 and np.isfinite(self.dt)):
            raise ValueError(f"dt must be positive and finite, got {self.dt}")
        if isinstance(self.max_steps, bool) or not isinstance(self.max_steps, (int, np.integer)):
            raise ValueError(f"max_steps must be an integer, got {self.max_steps!r}")
        if self.max_steps <= 0:
            raise ValueError(f"max_steps must be positive, got {self.max_steps}")
        if not isinstance(self.checkpoint, (bool, np.bool_)):
            raise ValueError(f"checkpoint must be True or False, got {self.checkpoint!r}")


class Rollout(eqx.Module):
    """A solved rollout. `states` has a leading time axis over `ts`; entries at
    times after `t_final` (an early stop) are not data: `valid` masks them and
    they hold zeros. `final` is the state at `t_final`."""

    ts: Float[Array, " T"]
    states: ClosedLoopState
    valid: Bool[Array, " T"]
    final: ClosedLoopState
    t_final: Scalar
    status: Int[Array, ""]
    num_steps: Int[Array, ""]

    @property
    def status_name(self):
        """The status as a `Status` (prints "ok", ...); for a batch, an array of names."""
        status = np.asarray(self.status)
        if status.ndim == 0:
            return Status(int(status))
        return np.array(STATUSES)[status]


def diverged(loop: ClosedLoop, state: ClosedLoopState, integrator: Integrator):
    """The divergence test of the terminating event."""
    leaves = jax.tree_util.tree_leaves(state)
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))
    big = jnp.max(jnp.stack([jnp.max(jnp.abs(x)) for x in leaves])) > integrator.state_max
    fallen = jnp.max(jnp.abs(loop.plant.output(state.plant))) > integrator.y_max
    return ~finite | big | fallen


STOP_GRADIENT_MESSAGE = (
    "jaxadapt.simulate: a nonzero gradient reached `t_final` or `final` of a rollout that was stopped early "
    "(diverged or max_steps). The divergence event stops at the end of an accepted step and diffrax does not "
    "differentiate where steps end, so this derivative would be silently wrong (docs/tuning.md, 'Reverse mode "
    "and terminating events'). Differentiate only the saved states under `valid`, or mask the stopped rollouts "
    "with jnp.where(status == 0, ..., 0), or wrap the use in jax.lax.stop_gradient."
)


@jax.custom_vjp
def _refuse_stop_cotangent(stopped, t_final, final):
    return t_final, final


def _refuse_fwd(stopped, t_final, final):
    return (t_final, final), stopped


def _refuse_bwd(stopped, cotangents):
    ct_t, ct_final = cotangents
    used = [jnp.any(x != 0) for x in jax.tree_util.tree_leaves(cotangents) if jnp.issubdtype(x.dtype, jnp.inexact)]
    # on both: the cotangent of t_final alone is usually dropped (diffrax does not perturb it), and the check with it
    ct_t, ct_final = eqx.error_if((ct_t, ct_final), stopped & jnp.any(jnp.stack(used)), STOP_GRADIENT_MESSAGE)
    return None, ct_t, ct_final


_refuse_stop_cotangent.defvjp(_refuse_fwd, _refuse_bwd)


@jax.custom_jvp
def _poison_stop_tangent(stopped, t_final, final):
    return t_final, final


@_poison_stop_tangent.defjvp
def _poison_jvp(primals, tangents):
    stopped, t_final, final = primals
    _, dt, dfinal = tangents
    poison = lambda x: jnp.where(stopped, jnp.nan, x)  # noqa: E731
    return (t_final, final), jax.tree_util.tree_map(poison, (dt, dfinal))


def guard_stop(adjoint, stopped, t_final, final):
    """Identity on (t_final, final), but no derivative of them leaves a rollout that
    stopped early: in reverse mode a nonzero cotangent reaching them raises
    (`STOP_GRADIENT_MESSAGE`); in forward mode (`diffrax.ForwardMode`) their tangents
    are NaN. Rollouts that ran to ts[-1] differentiate as usual."""
    if isinstance(adjoint, diffrax.ForwardMode):
        return _poison_stop_tangent(stopped, t_final, final)
    return _refuse_stop_cotangent(stopped, t_final, final)


def simulate(
    loop: ClosedLoop,
    state0: ClosedLoopState,
    ts: Float[Array, " T"],
    integrator: Integrator = Integrator(),
    *,
    saveat_fn: Callable | None = None,
    adjoint: diffrax.AbstractAdjoint = diffrax.RecursiveCheckpointAdjoint(),
) -> Rollout:
    """Integrate `loop.vector_field` from `state0` at ts[0] to ts[-1], saving at `ts`.

    Pure and jittable; `jax.vmap` over `loop` and `state0` gives a batch. Never
    raises on a bad rollout: it is reported in `status` (0 ok, 1 diverged,
    2 max_steps). `saveat_fn(t, state, args)` saves a reduction instead of the
    whole state (sweeps use it to keep memory small).

    Gradients: the saved states of a rollout stopped early by the divergence event
    (entries under `valid`) differentiate correctly with any adjoint, the default
    `RecursiveCheckpointAdjoint()` included (`benchmarks/adjoint_event_repro.py`).
    The stop itself does not: the event is boolean and stops at the end of an
    accepted step, and diffrax does not differentiate where steps end, so the
    derivative of `t_final` and `final` of such a rollout is wrong (zero through
    t_final). `guard_stop` therefore refuses it: a nonzero cotangent reaching them
    raises at run time (forward mode: NaN tangents). See docs/tuning.md,
    "Reverse mode and terminating events".
    """
    for name, value, kind in (
        ("loop", loop, ClosedLoop),
        ("state0", state0, ClosedLoopState),
        ("integrator", integrator, Integrator),
    ):
        if not isinstance(value, kind):
            raise TypeError(f"{name} must be a jaxadapt.{kind.__name__}, got {type(value).__name__}")
    ts = jnp.asarray(ts)
    check_save_times(ts)
    fixed = integrator.dt is not None
    controller = (
        diffrax.ConstantStepSize() if fixed else diffrax.PIDController(rtol=integrator.rtol, atol=integrator.atol)
    )
    event = diffrax.Event(lambda t, y, args, **kw: diverged(loop, y, integrator))
    vector_field = loop.vector_field
    if integrator.batching == "unrolled":
        from .unroll import Unrolled

        vector_field = Unrolled(vector_field)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(vector_field),
        SOLVERS[integrator.solver](),
        t0=ts[0],
        t1=ts[-1],
        dt0=integrator.dt if fixed else None,
        y0=state0,
        saveat=diffrax.SaveAt(ts=ts, t1=True, fn=saveat_fn or (lambda t, y, args: y)),
        stepsize_controller=controller,
        event=event,
        max_steps=integrator.max_steps,
        adjoint=adjoint,
        throw=False,
    )
    result = sol.result
    status = jnp.where(
        result == diffrax.RESULTS.successful,
        OK,
        jnp.where(result == diffrax.RESULTS.max_steps_reached, MAX_STEPS, DIVERGED),
    )
    # after an early stop diffrax packs the stopping state behind the last save
    # time it reached and fills the rest with inf
    saved_ts = jnp.where(jnp.isfinite(sol.ts), sol.ts, -jnp.inf)
    last = jnp.argmax(saved_ts)
    t_final = saved_ts[last]
    valid = ts <= t_final
    final = jax.tree_util.tree_map(lambda x: x[last], sol.ys)
    t_final, final = guard_stop(adjoint, status != OK, t_final, final)
    # zero what is not data, so that masked reductions and their gradients stay finite
    states = jax.tree_util.tree_map(
        lambda x: jnp.where(valid.reshape((-1,) + (1,) * (x.ndim - 1)), x[:-1], 0.0), sol.ys
    )
    return Rollout(ts, states, valid, final, t_final, status, sol.stats["num_steps"])


def check_save_times(ts) -> None:
    """A save grid must be a finite, strictly increasing 1-D array (checked where it is
    concrete: inside `jit` it is the caller's)."""
    if isinstance(ts, jax.core.Tracer):
        return
    ts = np.asarray(ts)
    if ts.ndim != 1 or ts.shape[0] < 1:
        raise ValueError(f"ts must be a 1-D array of save times, got shape {ts.shape}")
    if not np.all(np.isfinite(ts)):
        raise ValueError("ts must be finite")
    if np.any(np.diff(ts) <= 0):
        raise ValueError("ts must increase strictly")


def save_times(t1: float, save_dt: float, t0: float = 0.0) -> np.ndarray:
    """0, save_dt, ..., t1 (t1 included even when save_dt does not divide it)."""
    n = int(np.floor((t1 - t0) / save_dt + 1e-9))
    ts = t0 + save_dt * np.arange(n + 1)
    if t1 - ts[-1] > 1e-9 * max(1.0, t1):
        ts = np.append(ts, t1)
    return ts
