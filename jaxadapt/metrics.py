"""Reductions of one rollout to numbers, as a fold over its save grid.

At each saved time a rollout gives a small `Trace` (y, u, ||K||, the certificate
margin (35) and the estimates). `accumulate` folds one saved time into an
`Accumulator`, and `finish` turns the accumulator into the rollout's `Summary`.
This one definition serves both paths:

- `summarise_trace` folds a saved trace (`simulate(..., saveat_fn=signals)` or the
  states of a whole rollout), with `jax.lax.scan`;
- `jaxadapt.engine.simulate_batch` folds each saved time inside the integration,
  at the solver's dense output, so that no trajectory is ever stored.
"""

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._types import Array, Bool, Float, Int, Scalar
from .assemble import Design
from .closed_loop import ClosedLoop, ClosedLoopState
from .design import Certificate, solve_lyapunov
from .engine import AbstractReducer
from .integrate import OK, STATUSES, Rollout

#: the settling tolerance on max_i |y_i| (rad for the arm)
SETTLE_TOL = 0.01
#: estimates count as settled when they move less than this (relative) over the last 10 %
SETTLED_RTOL = 1e-2


def certificate(design: Design) -> Certificate:
    """The certificate of a design: P from A_m^T P + P A_m = -Q (16)."""
    return Certificate(solve_lyapunov(design.A_m, design.Q), design.mu, design.C, design.sigma0)


class Trace(NamedTuple):
    """The signals of one saved time."""

    y: Float[Array, " m"]
    u: Float[Array, " m"]
    e1: Float[Array, " m"]
    K_norm: Scalar
    margin: Scalar
    B_hat: Float[Array, "n m"]
    G_hat: Float[Array, "n m"]
    K: Float[Array, "m n"]


class Signals(eqx.Module):
    """state -> `Trace` for one closed loop; `signals(t, state, args)` is diffrax's `SaveAt.fn`."""

    loop: ClosedLoop
    certificate: Certificate

    def __call__(self, t, state: ClosedLoopState, args=None) -> Trace:
        out = self.loop.outputs(state, t)
        (_, B_hat, G_hat, _), (K, Y) = state.observer, state.regulator
        margin = self.certificate(self.loop.observer.C, self.loop.regulator.filters.matrices(Y), B_hat, K)
        return Trace(out["y"], out["u"], out["e1"], jnp.sqrt(jnp.sum(K**2)), margin, B_hat, G_hat, K)


def trace_fn(loop: ClosedLoop, design: Design) -> Signals:
    return Signals(loop, certificate(design))


class Accumulator(NamedTuple):
    """Running reductions over the saved times folded so far (`count` of them)."""

    count: Int[Array, ""]
    last_above: Int[Array, ""]  # last index with max|y| >= SETTLE_TOL
    t_prev: Scalar
    y2_prev: Scalar
    u2_prev: Scalar
    int_y2: Scalar
    int_u2: Scalar
    peak_abs_u: Scalar
    max_norm_K: Scalar
    min_margin: Scalar
    snapshot: tuple  # (B_hat, G_hat, K) at the start of the last 10 % of the horizon


class Summary(NamedTuple):
    """A rollout's numbers (docs/sweeps.md defines each column)."""

    status: Int[Array, ""]
    settled: Bool[Array, ""]
    settling_time: Scalar
    final_max_abs_y: Scalar
    peak_abs_u: Scalar
    int_y2: Scalar
    int_u2: Scalar
    max_norm_K: Scalar
    min_certificate_margin: Scalar
    B_hat_settled: Bool[Array, ""]
    G_hat_settled: Bool[Array, ""]
    K_settled: Bool[Array, ""]
    final_B_error: Scalar  # ||B_hat - B||_F at t_final (NaN without the truth)
    final_G_error: Scalar
    t_final: Scalar
    num_steps: Int[Array, ""]

    def as_row(self) -> dict:
        """{field: value} with the status named ("ok", ...) on the host: Python scalars
        for one rollout, numpy columns for a batch. The one conversion behind
        summary.json, rollouts.csv and what the command line prints."""
        row = {k: np.asarray(v) for k, v in self._asdict().items()}
        row["status"] = np.array(STATUSES)[row["status"]]
        return {k: v.item() if v.ndim == 0 else v for k, v in row.items()}


def snapshot_index(ts: Float[Array, " T"]) -> Int[Array, ""]:
    """The first saved time of the last 10 % of the horizon."""
    return jnp.argmax(ts >= ts[-1] - 0.1 * (ts[-1] - ts[0]))


def empty(trace: Trace) -> Accumulator:
    """The accumulator before any saved time (shapes and dtype from `trace`)."""
    zero = jnp.zeros_like(trace.K_norm)
    i = jnp.asarray(0, jnp.int32)
    return Accumulator(
        i,
        i - 1,
        zero,
        zero,
        zero,
        zero,
        zero,
        zero,
        zero,
        zero + jnp.inf,
        (jnp.zeros_like(trace.B_hat), jnp.zeros_like(trace.G_hat), jnp.zeros_like(trace.K)),
    )


def accumulate(acc: Accumulator, t: Scalar, trace: Trace, snapshot_at: Int[Array, ""]) -> Accumulator:
    """Fold saved time number `acc.count`, at `t`, into `acc` (trapezoid integrals)."""
    j = acc.count
    y2, u2 = jnp.sum(trace.y**2), jnp.sum(trace.u**2)
    half_dt = jnp.where(j == 0, 0.0, 0.5 * (t - acc.t_prev))
    snap = j == snapshot_at
    return Accumulator(
        count=j + 1,
        last_above=jnp.where(jnp.max(jnp.abs(trace.y)) >= SETTLE_TOL, j, acc.last_above),
        t_prev=t,
        y2_prev=y2,
        u2_prev=u2,
        int_y2=acc.int_y2 + half_dt * (y2 + acc.y2_prev),
        int_u2=acc.int_u2 + half_dt * (u2 + acc.u2_prev),
        peak_abs_u=jnp.maximum(acc.peak_abs_u, jnp.max(jnp.abs(trace.u))),
        max_norm_K=jnp.maximum(acc.max_norm_K, trace.K_norm),
        min_margin=jnp.minimum(acc.min_margin, trace.margin),
        snapshot=jax.tree_util.tree_map(
            lambda new, old: jnp.where(snap, new, old), (trace.B_hat, trace.G_hat, trace.K), acc.snapshot
        ),
    )


def _settled(final, snap, complete):
    change = jnp.sqrt(jnp.sum((final - snap) ** 2)) / jnp.maximum(jnp.sqrt(jnp.sum(final**2)), 1e-12)
    return complete & (change < SETTLED_RTOL)


def _unbounded(x):
    return jnp.where(jnp.isnan(x), jnp.inf, x)


def finish(acc: Accumulator, ts, final: Trace, status, t_final, num_steps, truth=None) -> Summary:
    """The `Summary` of a rollout whose saved times up to `t_final` are folded into
    `acc`; `final` is the trace at `t_final`, `truth` = (G, B) or None.

    A saved time after an early stop is not data: it counts as "above the
    tolerance" for the settling time and is left out of every other reduction.
    A magnitude that overflowed to NaN (a diverged state's arithmetic) is +inf, a
    margin -inf: the row says "unbounded", never NaN."""
    T = ts.shape[0]
    complete = acc.count == T
    last_above = jnp.where(complete, acc.last_above, T - 1)
    t_settle = jnp.where(last_above < T - 1, ts[jnp.clip(last_above + 1, 0, T - 1)], jnp.inf)
    ok = status == OK
    done = ok & complete
    if truth is None:
        errors = (jnp.nan * jnp.ones_like(t_final),) * 2
    else:
        G, B = truth
        errors = (jnp.sqrt(jnp.sum((final.B_hat - B) ** 2)), jnp.sqrt(jnp.sum((final.G_hat - G) ** 2)))
        errors = tuple(_unbounded(e) for e in errors)
    B0, G0, K0 = acc.snapshot
    return Summary(
        status=status,
        settled=ok & jnp.isfinite(t_settle),
        settling_time=t_settle,
        final_max_abs_y=_unbounded(jnp.max(jnp.abs(final.y))),
        peak_abs_u=_unbounded(acc.peak_abs_u),
        int_y2=_unbounded(acc.int_y2),
        int_u2=_unbounded(acc.int_u2),
        max_norm_K=_unbounded(acc.max_norm_K),
        min_certificate_margin=-_unbounded(-acc.min_margin),
        B_hat_settled=ok & _settled(final.B_hat, B0, done),
        G_hat_settled=ok & _settled(final.G_hat, G0, done),
        K_settled=ok & _settled(final.K, K0, done),
        final_B_error=errors[0],
        final_G_error=errors[1],
        t_final=t_final,
        num_steps=num_steps,
    )


class SummaryReducer(AbstractReducer):
    """`accumulate` at every saved time and `finish`: the engine's reducer of a sweep's row."""

    certificate: Certificate
    snapshot_at: Int[Array, ""]

    def start(self, loop, t, state) -> Accumulator:
        trace = Signals(loop, self.certificate)(t, state)
        return accumulate(empty(trace), t, trace, self.snapshot_at)

    def update(self, loop, acc, t, state) -> Accumulator:
        return accumulate(acc, t, Signals(loop, self.certificate)(t, state), self.snapshot_at)

    def finish(self, loop, ts, acc, final_state, status, t_final, num_steps, truth=None) -> Summary:
        final = Signals(loop, self.certificate)(t_final, final_state)
        return finish(acc, ts, final, status, t_final, num_steps, truth)


def summary_reducer(design: Design, ts) -> SummaryReducer:
    return SummaryReducer(certificate(design), snapshot_index(jnp.asarray(ts)))


def summarise_trace(ts, trace: Trace, valid, final: Trace, status, t_final, num_steps, truth=None) -> Summary:
    """`finish` of the fold of a saved trace (leading time axis; `valid` masks the
    times after an early stop)."""
    at = snapshot_index(ts)

    def step(acc, x):
        t, tr, ok = x
        new = accumulate(acc, t, tr, at)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, acc), None

    acc0 = empty(jax.tree_util.tree_map(lambda x: x[0], trace))
    acc, _ = jax.lax.scan(step, acc0, (ts, trace, valid))
    return finish(acc, ts, final, status, t_final, num_steps, truth)


def summarise(loop: ClosedLoop, design: Design, rollout: Rollout, truth=None) -> Summary:
    """`summarise_trace` of a rollout that saved whole states. A rollout solved with
    `saveat_fn=trace_fn(loop, design)` goes to `summarise_trace` directly."""
    if not isinstance(rollout.states, ClosedLoopState):
        raise TypeError(
            f"summarise: the rollout saved {type(rollout.states).__name__}, not whole states; "
            "give a saveat_fn=trace_fn(...) rollout to summarise_trace"
        )
    f = trace_fn(loop, design)
    trace = jax.vmap(f)(rollout.ts, rollout.states)
    r = rollout
    return summarise_trace(r.ts, trace, r.valid, f(r.t_final, r.final), r.status, r.t_final, r.num_steps, truth)
