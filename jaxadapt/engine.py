"""The batch engine: many closed loops integrated as one batch-last state.

Every step of the solver (the stages of `ClosedLoop.vector_field`, the error norm,
the step-size rule, the divergence test) and every fold of a saved time into a
rollout's reductions is evaluated in the unrolled batch-last layout of
`jaxadapt.unroll` (arithmetic on `(lanes,)` rows); the step's linear combinations
of its stages, being the same arithmetic on every entry, run on whole leaves. The
equations are those of the one vector field; this module only decides the order in
which they run.

- `simulate_batch`: per-rollout adaptive (or fixed) steps, finished lanes refilled
  from a queue, and streaming reductions at the solver's dense output on a save grid
  (a `Reducer`, e.g. `jaxadapt.metrics.SummaryReducer`: a sweep's whole row). Forward
  only: a `lax.while_loop`. `reduce_batch` runs it over a save grid and finishes each
  rollout's reduction (a sweep's rows, a validation's).
- `simulate_lockstep`: fixed steps, every rollout on the same time grid, the save
  grid on the step grid; a `lax.scan` (with `Integrator(checkpoint=True)`, tuning's
  default, a checkpoint per saved time), so reverse mode (`jax.grad`) runs through
  it. This is what tuning differentiates.

Both follow `jaxadapt.simulate`: its solvers' tableaux and interpolants, diffrax's
`PIDController` rule (I-control, safety 0.9, factors 0.2-10, RMS norm), Hairer's
initial step, and `diverged` as the terminating event, so that they agree with
`jax.vmap(simulate)` to the integrator's tolerance.
"""

import abc
from collections.abc import Callable
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ._types import Array, Float, Int
from .closed_loop import ClosedLoop
from .integrate import DIVERGED, MAX_STEPS, OK, SOLVERS, Integrator, diverged
from .unroll import batch_last, batch_last_vjp, is_concrete

#: iterations between refills of finished lanes in `simulate_batch`
REFILL = 8
#: how `simulate_lockstep` evaluates the per-rollout pieces
LAYOUTS = ("unrolled", "vmap")


def batch_vmap(fn: Callable, in_batched, n: int) -> Callable:
    """`fn` vmapped over a trailing batch axis (the plain form of `batch_last`)."""

    def batched_fn(*args):
        flags = jax.tree_util.tree_broadcast(tuple(in_batched), args)
        axes = jax.tree_util.tree_map(lambda b: -1 if b else None, flags)
        return jax.vmap(fn, in_axes=axes, out_axes=-1, axis_size=n)(*args)

    return batched_fn


class AbstractReducer(eqx.Module):
    """Streaming reductions of a rollout over its saved times (per rollout; the
    engine batches them). Array leaves are design constants shared by the batch.
    An accumulator has a field `count`: the saved times folded so far."""

    @abc.abstractmethod
    def start(self, loop: ClosedLoop, t, state) -> Any:
        """The accumulator after the first saved time, `t = ts[0]`."""

    @abc.abstractmethod
    def update(self, loop: ClosedLoop, acc, t, state) -> Any:
        """Fold the next saved time `t` (the state there) into `acc`."""

    @abc.abstractmethod
    def finish(self, loop: ClosedLoop, ts, acc, final, status, t_final, num_steps, truth=None) -> Any:
        """The rollout's result from its accumulator and final state."""


class JointAccumulator(NamedTuple):
    count: Int[Array, ""]
    parts: tuple


class Joint(AbstractReducer):
    """Several reducers over the same saved times; `finish` gives a tuple."""

    reducers: tuple

    def start(self, loop, t, state) -> JointAccumulator:
        parts = tuple(r.start(loop, t, state) for r in self.reducers)
        return JointAccumulator(parts[0].count, parts)

    def update(self, loop, acc, t, state) -> JointAccumulator:
        parts = tuple(r.update(loop, a, t, state) for r, a in zip(self.reducers, acc.parts))
        return JointAccumulator(parts[0].count, parts)

    def finish(self, loop, ts, acc, final, status, t_final, num_steps, truth=None) -> tuple:
        return tuple(
            r.finish(loop, ts, a, final, status, t_final, num_steps, truth) for r, a in zip(self.reducers, acc.parts)
        )


class BatchRollout(eqx.Module):
    """A batch's final states (leading batch axis), as `simulate`'s `final`, `t_final`,
    `status` and `num_steps` (attempted steps), and the reducer's accumulators
    (None without a reducer)."""

    final: Any
    t_final: Float[Array, " N"]
    status: Int[Array, " N"]
    num_steps: Int[Array, " N"]
    reduced: Any = None


def _rms(tree):
    leaves = jax.tree_util.tree_leaves(tree)
    size = sum(x.size for x in leaves)
    return jnp.sqrt(sum(jnp.sum(x**2) for x in leaves) / size)


def _combine(y, h, coeffs, ks):
    """y + h sum_j coeffs_j k_j over pytrees (h sum for y None), skipping zero
    coefficients, with the arithmetic the unrolled evaluator (`jaxadapt.unroll`) gives
    it: a_j k_j (k_j for a_j = 1, -k_j for -1) summed in index order. So it gives the
    same bits per rollout and on whole batch-last leaves, where a step's combinations
    run: a few array operations per leaf instead of a few per state entry (a sweep's
    engine program compiled in 6.5-6.9 s instead of 9.1-9.5 s with them unrolled)."""
    terms = []
    for a, k in zip(map(float, coeffs), ks):
        if a != 0.0:
            terms.append(jax.tree_util.tree_map(lambda x: x if a == 1.0 else -x if a == -1.0 else a * x, k))
    if not terms:
        return y
    total = terms[0]
    for t in terms[1:]:
        total = jax.tree_util.tree_map(jnp.add, total, t)
    step = jax.tree_util.tree_map(lambda x: h * x, total)
    return step if y is None else jax.tree_util.tree_map(jnp.add, y, step)


def _any_nan(tree) -> jax.Array:
    """Per rollout (the last axis): is any entry of a batch-last pytree NaN?"""
    return jnp.any(
        jnp.stack([jnp.isnan(x).reshape(-1, x.shape[-1]).any(0) for x in jax.tree_util.tree_leaves(tree)]), 0
    )


def _rk_step(f, tableau, t, h, y, k1):
    """One explicit Runge-Kutta step of the tableau (diffrax's own Butcher tableaux):
    (y1, error estimate, the stages f_i)."""
    # fusion boundaries around every stage (its input and its output): without them
    # XLA inlines each stage's arithmetic into every consumer and splits the rest
    # into hundreds of small loops
    barrier = lax.optimization_barrier
    ks = [k1]
    for a, c in zip(tableau.a_lower, tableau.c):
        ks.append(barrier(f(t + float(c) * h, barrier(_combine(y, h, a, ks)))))
    y1 = _combine(y, h, tableau.b_sol, ks)
    err = _combine(None, h, tableau.b_error, ks)
    return y1, err, ks


def _dense(solver, tprev, h, y0, y1, ks, t):
    """The solver's own interpolant of a step (as diffrax's `SaveAt(ts=...)`) at t."""
    k = jax.tree_util.tree_map(lambda *kk: h * jnp.stack(kk), *ks)
    return solver.interpolation_cls(t0=tprev, t1=tprev + h, y0=y0, y1=y1, k=k).evaluate(t)


class _Split:
    """A batch's model (loop and reducer) split into known constants, shared traced
    leaves and per-rollout leaves (moved batch-last), and rebuilt per rollout."""

    def __init__(self, loop, reducer, loop_axes):
        is_none = lambda x: x is None  # noqa: E731
        model = (loop, reducer)
        leaves, self.treedef = jax.tree_util.tree_flatten(model)
        if loop_axes is None:
            batched = [False] * len(leaves)
        else:
            axes = jax.tree_util.tree_broadcast((loop_axes, None), model, is_leaf=is_none)
            batched = [a is not None for a in jax.tree_util.tree_leaves(axes, is_leaf=is_none)]
        self.kinds = ["per" if b else ("const" if is_concrete(x) else "shared") for x, b in zip(leaves, batched)]
        self.leaves = leaves
        self.shared = [x for x, k in zip(leaves, self.kinds) if k == "shared"]
        self.per = [jnp.moveaxis(x, 0, -1) for x, k in zip(leaves, self.kinds) if k == "per"]

    def rebuild(self, shared, per):
        s, p = iter(shared), iter(per)
        picks = {"shared": lambda x: next(s), "per": lambda x: next(p), "const": lambda x: x}
        return jax.tree_util.tree_unflatten(self.treedef, [picks[k](x) for x, k in zip(self.leaves, self.kinds)])

    def flags(self, *rest):
        return ([False] * len(self.shared), [True] * len(self.per), *rest)


def _t1_floor(t1, dtype) -> float:
    t = np.asarray(t1, dtype)
    for _ in range(100):
        t = np.nextafter(t, -np.inf)
    return float(t)


def simulate_batch(
    loop: ClosedLoop,
    state0,
    t1: float,
    integrator: Integrator | None = None,
    *,
    t0: float = 0.0,
    loop_axes=0,
    lanes: int | None = None,
    reducer: AbstractReducer | None = None,
    ts=None,
    count=None,
) -> BatchRollout:
    """Integrate a batch of closed loops from t0 to t1 in the unrolled batch-last layout.

    Up to `lanes` rollouts are integrated at once, as one state of shape `(..., lanes)`
    per leaf. Steps are per rollout: each has its own t and h and stops on its own, and
    a lane whose rollout has finished takes the next waiting rollout, so a slow rollout
    does not hold up the others and a rollout's result does not depend on its batch.

    With a `reducer`, every saved time `ts[j]` (a concrete grid from t0 to t1) inside
    an accepted step is evaluated with the solver's interpolant, as `SaveAt(ts=ts)`
    does, and folded into the rollout's accumulator; nothing per time is stored.
    A step that the divergence test stops is the last: its saved times are folded
    (as diffrax saves them) and later ones are not. Adaptive steps are then capped
    at the shortest save interval, so that a step holds at most one saved time and
    its fold is fused into the step (a separate pass over the lanes per saved time
    cost more than the step); where diffrax would take longer steps the two step
    sequences differ, and the results agree to the tolerance.

    **Arguments:**
    - `loop`, `state0`: a batch, as `jax.vmap(simulate)` would take them (leading
      batch axis); `loop_axes` (0 or None per leaf, a prefix of `loop`) says which
      loop leaves are batched. Unbatched leaves that are concrete (built outside
      `jit`) become known constants of the unrolled step: their zeros are skipped.
    - `t1`, `t0`: the interval (static floats); `integrator`: a `jaxadapt.Integrator`.
    - `lanes`: how many rollouts run at once (default all); a few hundred keeps a
      step's working set in the cache. Use a multiple of 8, so that every lane runs
      the same vector code.
    - `reducer`, `ts`: the streaming reductions and their save grid.
    - `count`: only the first `count` rollouts are integrated (the rest is padding
      that costs nothing; its outputs are zeros).

    **Returns:** a `BatchRollout` (leading batch axis).
    """
    integrator = Integrator() if integrator is None else integrator
    if not (np.isfinite(t0) and np.isfinite(t1) and t1 > t0):
        raise ValueError(f"simulate_batch: t1 must be finite and after t0, got t0 = {t0}, t1 = {t1}")
    if lanes is not None and not (isinstance(lanes, (int, np.integer)) and lanes > 0):
        raise ValueError(f"simulate_batch: lanes must be a positive integer, got {lanes!r}")
    if reducer is not None and ts is None:
        raise ValueError("simulate_batch: a reducer needs its save grid ts")
    leaves0 = jax.tree_util.tree_leaves(state0)
    if not leaves0 or any(np.ndim(x) < 1 for x in leaves0) or len({np.shape(x)[0] for x in leaves0}) > 1:
        raise ValueError("simulate_batch: state0 must be a batch (a leading batch axis on every leaf)")
    n = leaves0[0].shape[0]
    if count is not None and not isinstance(count, jax.core.Tracer) and not 0 <= int(count) <= n:
        raise ValueError(f"simulate_batch: count must be in [0, {n}], got {count}")
    L = n if lanes is None else min(int(lanes), n)
    dtype = leaves0[0].dtype
    split = _Split(loop, reducer, loop_axes)
    solver = SOLVERS[integrator.solver]()
    tableau = solver.tableau
    order = solver.order(None)
    fsal = bool(tableau.fsal)
    rtol, atol = integrator.rtol, integrator.atol
    fixed = integrator.dt is not None
    reducing = reducer is not None
    h_cap = np.inf
    if reducing:
        ts = np.asarray(ts, dtype)
        if ts.ndim != 1 or ts[0] != t0 or ts[-1] != t1 or np.any(np.diff(ts) <= 0):
            raise ValueError("simulate_batch: ts must increase from t0 to t1")
        ts_arr = jnp.asarray(ts)
        T = ts.shape[0]
        # no step longer than the shortest save interval: at most one saved time per step
        spacing = float(np.min(np.diff(ts))) if T > 1 else np.inf
        h_cap = spacing * (1 - 1e-9)
        if fixed and integrator.dt > spacing * (1 + 1e-9):
            raise ValueError(f"simulate_batch: dt = {integrator.dt} is longer than the save interval {spacing:g}")

    def field(loop_, t, y):
        return loop_.vector_field(t, y, None)

    # ---- per-rollout pieces, unrolled below
    def first(shared_, per_, y):
        """f(t0, y0), diffrax's initial step (Hairer's rule), the divergence test at t0
        (as diffrax's event) and the reducer's first saved time."""
        loop_, reducer_ = split.rebuild(shared_, per_)
        f0 = field(loop_, t0, y)
        fallen = diverged(loop_, y, integrator)
        acc = reducer_.start(loop_, jnp.asarray(t0, dtype), y) if reducing else None
        if fixed:
            return f0, jnp.asarray(integrator.dt, dtype), fallen, acc
        scale = jax.tree_util.tree_map(lambda x: atol + jnp.abs(x) * rtol, y)
        div = lambda a: jax.tree_util.tree_map(jnp.divide, a, scale)  # noqa: E731
        d0, d1 = _rms(div(y)), _rms(div(f0))
        small = (d0 < 1e-5) | (d1 < 1e-5)
        h0 = jnp.where(small, 1e-6, 0.01 * (d0 / jnp.where(small, 1.0, d1)))
        f1 = field(loop_, t0 + h0, _combine(y, h0, [1.0], [f0]))
        d2 = _rms(div(jax.tree_util.tree_map(jnp.subtract, f1, f0))) / h0
        max_d = jnp.maximum(d1, d2)
        h1 = jnp.where(max_d <= 1e-15, jnp.maximum(1e-6, h0 * 1e-3), (0.01 / max_d) ** (1 / order))
        return f0, jnp.minimum(jnp.minimum(100 * h0, h1), h_cap), fallen, acc

    def stage(shared_, per_, t, y):
        """One evaluation of the vector field (a stage of the step)."""
        loop_, _ = split.rebuild(shared_, per_)
        return field(loop_, t, y)

    def close(shared_, per_, tprev, tnext, y, ks, y1, ratio, running, acc, t_save):
        """The rest of a step attempt, given its stages `ks` (a list), solution `y1` and
        error estimate scaled by the tolerances, `ratio`: the step-size rule (its RMS
        norm summed here, per entry: XLA fuses a product into the sum that follows it,
        so where the sum is evaluated decides its last bits) and the divergence test. With a
        reducer, also the accumulator with saved time `t_save` folded in at the step's
        interpolant (the caller keeps it only if the step is accepted and contains
        t_save: fused into the step, the fold costs no extra pass over the lanes)."""
        loop_, reducer_ = split.rebuild(shared_, per_)
        h = tnext - tprev
        if fixed:
            keep, dt_next = running, h
        else:  # diffrax's PIDController (I-control) on the RMS norm of the scaled error
            scaled = _rms(ratio)
            keep = (scaled < 1) & running
            factor = jnp.clip(0.9 * (1 / scaled) ** (1 / order), jnp.where(keep, 1.0, 0.2), jnp.where(keep, 10.0, 0.9))
            dt_next = jnp.minimum(h * factor, h_cap)
        stop = keep & diverged(loop_, y1, integrator)
        # a fusion boundary around the interpolated state: without it XLA inlines the
        # interpolant into each of the reducer's fusions (a sweep's rollouts took 1.2x longer)
        saved = lax.optimization_barrier(_dense(solver, tprev, h, y, y1, ks, t_save)) if reducing else None
        folded = reducer_.update(loop_, acc, t_save, saved) if reducing else None
        return keep, stop, dt_next, folded

    # every per-rollout computation runs on rows of width L: the same vector code for
    # every lane, whatever n (a rollout's bits do not depend on its batch)
    by_lanes = n % L == 0 and n > L
    first_bl = batch_last(first, split.flags(True), L if by_lanes else n)
    stage_bl = batch_last(stage, split.flags(True, True), L)
    close_bl = batch_last(close, split.flags(True, True, True, True, True, True, True, True, True), L)
    stages = len(tableau.c) + 1

    def attempt_bl(shared_, per_, tprev, tnext, y, k1, running, acc, t_save):
        """One step attempt on the lanes. The stages run in a loop, so that the
        program holds the vector field once, not once per stage (a third of the
        compile time); the combinations of earlier stages stay unrolled."""
        h = tnext - tprev

        def stage_input(i):
            row = tableau.a_lower[i - 1] if i else ()
            return lambda ks: _combine(y, h, row, [jax.tree_util.tree_map(lambda K: K[j], ks) for j in range(i)])

        def body(i, ks):
            # fusion boundaries around the stage: without them XLA inlines the stage's
            # arithmetic into every consumer and splits the rest into many small loops
            y_i = lax.optimization_barrier(lax.switch(i, [stage_input(j) for j in range(stages)], ks))
            c = jnp.asarray([0.0, *map(float, tableau.c)], h.dtype)[i]
            k_i = lax.optimization_barrier(stage_bl(shared_, per_, tprev + c * h, y_i))
            return jax.tree_util.tree_map(lambda K, k: K.at[i].set(k), ks, k_i)

        ks = jax.tree_util.tree_map(lambda k: jnp.zeros((stages, *k.shape), k.dtype).at[0].set(k), k1)
        ks = lax.fori_loop(1 if fsal else 0, stages, body, ks)
        # the step's linear combinations and selections on whole leaves; the rest per entry
        k = [jax.tree_util.tree_map(lambda K: K[j], ks) for j in range(stages)]
        y1 = _combine(y, h, tableau.b_sol, k)
        err = _combine(None, h, tableau.b_error, k)
        # materialised once: its consumers (the step-size rule, the divergence test, the
        # interpolant, the carry) would otherwise each recompute it (4 % of a sweep's time)
        y1, err = lax.optimization_barrier((y1, err))
        ratio = None
        if not fixed:
            nan = _any_nan(y1)
            y1c = jax.tree_util.tree_map(lambda a, b: jnp.where(nan, a, b), y, y1)
            scale = lambda e, a, b: e / (atol + jnp.maximum(jnp.abs(a), jnp.abs(b)) * rtol)  # noqa: E731
            ratio = jax.tree_util.tree_map(scale, err, y, y1c)
        keep, stop, dt_next, folded = close_bl(shared_, per_, tprev, tnext, y, k, y1, ratio, running, acc, t_save)
        sel = lambda a, b: jax.tree_util.tree_map(lambda u, v: jnp.where(keep, u, v), a, b)  # noqa: E731
        return sel(y1, y), (sel(k[-1], k1) if fsal else k1), keep, stop, dt_next, folded

    y_all = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, -1), state0)
    if by_lanes:

        def first_slice(k):
            cut = lambda x: lax.dynamic_slice_in_dim(x, k * L, L, axis=x.ndim - 1)  # noqa: E731
            return first_bl(split.shared, jax.tree_util.tree_map(cut, split.per), jax.tree_util.tree_map(cut, y_all))

        parts = lax.map(first_slice, jnp.arange(n // L))
        k1_all, h0_all, fallen_all, acc_all = jax.tree_util.tree_map(
            lambda x: jnp.moveaxis(x, 0, -2).reshape(*x.shape[1:-1], n), parts
        )
    else:
        k1_all, h0_all, fallen_all, acc_all = first_bl(split.shared, split.per, y_all)
    status_all = jnp.where(fallen_all, DIVERGED, -1).astype(jnp.int32)
    t1_floor = _t1_floor(t1, dtype)
    num = int(np.ceil((t1 - t0) / np.nextafter(np.asarray(integrator.dt, dtype), np.inf))) if fixed else 0
    tnext_all = jnp.minimum(t0 + h0_all, t1)
    sources = (split.per, y_all, k1_all, tnext_all, status_all, acc_all)
    count = jnp.asarray(n if count is None else jnp.minimum(count, n), jnp.int32)

    def take(idx):
        return jax.tree_util.tree_map(lambda x: x[..., idx], sources)

    def put(buffers, idx, values):
        return jax.tree_util.tree_map(lambda b, v: b.at[..., idx].set(v, mode="drop"), buffers, values)

    lanes_idx = jnp.arange(L)
    active = lanes_idx < count
    lane_per, lane_y, lane_k1, lane_tnext, lane_status, lane_acc = take(lanes_idx)
    lane_status = jnp.where(active, lane_status, OK)
    outputs = (y_all, jnp.zeros((n,), dtype), jnp.zeros((n,), jnp.int32), jnp.zeros((n,), jnp.int32), acc_all)
    carry = (
        jnp.asarray(0),
        jnp.where(active, lanes_idx, -1),
        jnp.full((L,), t0, dtype),
        lane_tnext,
        lane_y,
        lane_k1,
        lane_per,
        lane_status,
        jnp.zeros((L,), jnp.int32),
        lane_acc,
        jnp.minimum(L, count).astype(jnp.int32),
        outputs,
    )

    def body(c):
        it, idx, tprev, tnext, y, k1, per_, status, steps, acc, next_src, outputs = c
        running = status < 0
        t_save = ts_arr[jnp.minimum(acc.count, T - 1)] if reducing else None
        y, k1, keep, stop, dt_next, folded = attempt_bl(split.shared, per_, tprev, tnext, y, k1, running, acc, t_save)
        if reducing:  # steps are at most one save interval: at most one saved time per step
            inside = keep & (acc.count < T) & (t_save <= tnext)
            acc = jax.tree_util.tree_map(lambda u, v: jnp.where(inside, u, v), folded, acc)
        steps = steps + running
        if fixed:
            new_tprev = tnext
            new_tnext = t0 + (t1 - t0) * ((steps + 1).astype(dtype) / num)
            new_tnext = jnp.where(new_tnext > t1_floor, t1, new_tnext)
        else:
            new_tprev = jnp.minimum(jnp.where(keep, tnext, tprev), t1)
            new_tnext = new_tprev + dt_next
            new_tnext = jnp.where(
                new_tnext > t1_floor, jnp.where(keep, t1, new_tprev + 0.5 * (t1 - new_tprev)), new_tnext
            )
        tprev = jnp.where(running, new_tprev, tprev)
        tnext = jnp.where(running, new_tnext, tnext)
        status = jnp.where(stop, DIVERGED, jnp.where(running & (tprev >= t1), OK, status))
        status = jnp.where((status < 0) & (steps >= integrator.max_steps), MAX_STEPS, status)
        done = (status >= 0) & (idx >= 0)

        def refill(args):
            idx, tprev, tnext, y, k1, per_, status, steps, acc, next_src, outputs = args
            outputs = put(outputs, jnp.where(done, idx, n), (y, tprev, status, steps, acc))
            new = next_src + jnp.cumsum(done) - 1
            fresh = done & (new < count)
            src_per, src_y, src_k1, src_tnext, src_status, src_acc = take(jnp.where(fresh, new, 0))
            pick = lambda a, b: jax.tree_util.tree_map(lambda u, v: jnp.where(fresh, u, v), a, b)  # noqa: E731
            return (
                jnp.where(done, jnp.where(fresh, new, -1), idx),
                jnp.where(fresh, t0, tprev),
                jnp.where(fresh, src_tnext, tnext),
                pick(src_y, y),
                pick(src_k1, k1),
                pick(src_per, per_),
                jnp.where(fresh, src_status, status),
                jnp.where(fresh, 0, steps),
                pick(src_acc, acc),
                next_src + jnp.sum(fresh, dtype=jnp.int32),
                outputs,
            )

        args = (idx, tprev, tnext, y, k1, per_, status, steps, acc, next_src, outputs)
        # refill every REFILL-th iteration: a finished lane idles a few attempts at most
        return it + 1, *lax.cond((it % REFILL == 0) & jnp.any(done), refill, lambda a: a, args)

    outputs = lax.while_loop(lambda c: jnp.any(c[1] >= 0), body, carry)[-1]
    y_out, t_out, status_out, steps_out, acc_out = outputs
    first_axis = lambda tree: jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, -1, 0), tree)  # noqa: E731
    return BatchRollout(first_axis(y_out), t_out, status_out, steps_out, first_axis(acc_out) if reducing else None)


def simulate_lockstep(
    loop: ClosedLoop,
    state0,
    ts,
    integrator: Integrator,
    reducer: AbstractReducer,
    *,
    loop_axes=0,
    layout: str = "unrolled",
) -> BatchRollout:
    """Fixed steps of `integrator.dt` for the whole batch on one time grid, with the
    save grid `ts` on the step grid (ts[j] = ts[0] + j k dt); differentiable in
    reverse mode.

    A `lax.scan` over the saved times, each an inner scan of k steps. Reverse mode
    runs the unrolled VJP of each step (`jaxadapt.unroll.batch_last_vjp`) and stores
    the batch's state at every step; with `integrator.checkpoint` it stores it at the
    saved times only and recomputes the k steps in between (one more forward pass,
    but its residuals stay in the cache: measured 2.3x faster and a sixth of the peak
    memory for 512 rollouts of 10 s, docs/tuning.md).

    `layout="vmap"` evaluates the same per-rollout pieces with `jax.vmap` instead of
    unrolled. In reverse mode it is the faster of the two here, to compile and to run
    (docs/tuning.md: 60 s against 12 min, 21 s against 302 s per gradient of 512
    rollouts of 10 s); tuning uses it by default. A rollout that the divergence test
    stops is frozen from that step on (its state, and so its gradient, stays that
    of the stop); neither the stop state nor later saved times are folded. A step
    whose result is not finite is not taken: the rollout stops at the state before it.

    **Returns:** a `BatchRollout` whose `reduced` holds the accumulators.
    """
    if integrator.dt is None:
        raise ValueError("simulate_lockstep needs a fixed step: give the integrator a dt")
    ts = np.asarray(ts, dtype=float)
    dt = float(integrator.dt)
    k = int(round((ts[1] - ts[0]) / dt)) if ts.shape[0] > 1 else 1
    grid = ts[0] + dt * k * np.arange(ts.shape[0])
    if k < 1 or not np.allclose(ts, grid, rtol=0, atol=1e-9 * max(1.0, abs(ts[-1]))):
        raise ValueError(f"dt: the save grid must be a whole number of steps of dt = {dt:g} apart, from ts[0] on")
    leaves0 = jax.tree_util.tree_leaves(state0)
    n = leaves0[0].shape[0]
    dtype = leaves0[0].dtype
    split = _Split(loop, reducer, loop_axes)
    tableau = SOLVERS[integrator.solver].tableau
    fsal = bool(tableau.fsal)

    def start(shared_, per_, y):
        loop_, reducer_ = split.rebuild(shared_, per_)
        return reducer_.start(loop_, jnp.asarray(ts[0], dtype), y), diverged(loop_, y, integrator)

    def advance(shared_, per_, t, y, running):
        """One step; a rollout not running, or whose step is not finite, keeps y.

        A stopped rollout is stepped from the zero state (and the result discarded):
        its own state may be huge, and the discarded step's cotangent, 0 times an
        overflow, would be NaN and poison the batch's gradient."""
        loop_, _ = split.rebuild(shared_, per_)
        field = lambda t_, x: loop_.vector_field(t_, x, None)  # noqa: E731
        y_in = jax.tree_util.tree_map(lambda x: jnp.where(running, x, 0.0), y)
        y1, _, _ = _rk_step(field, tableau, t, jnp.asarray(dt, dtype), y_in, field(t, y_in))
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(y1)]))
        take = running & finite
        y_next = jax.tree_util.tree_map(lambda a, b: jnp.where(take, a, b), y1, y)
        stop = running & (~finite | diverged(loop_, y_next, integrator))
        return y_next, stop, take

    def fold(shared_, per_, acc, t, y, use):
        loop_, reducer_ = split.rebuild(shared_, per_)
        new = reducer_.update(loop_, acc, t, jax.tree_util.tree_map(lambda x: jnp.where(use, x, 0.0), y))
        return jax.tree_util.tree_map(lambda a, b: jnp.where(use, a, b), new, acc)

    del fsal  # the lockstep step recomputes k1: no carry between steps
    # reverse mode runs each piece's own VJP, unrolled (`batch_last_vjp`)
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    batched = batch_last_vjp if layout == "unrolled" else batch_vmap
    start_bl = batched(start, split.flags(True), n)
    advance_bl = batched(advance, split.flags(False, True, True), n)
    fold_bl = batched(fold, split.flags(True, False, True, True), n)

    y = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, -1), state0)
    acc, fallen = start_bl(split.shared, split.per, y)
    running = ~fallen
    t_final = jnp.full((n,), ts[0], dtype)
    steps = jnp.zeros((n,), jnp.int32)

    def interval(carry, j):
        shared_, per_, y, acc, running, t_final, steps = carry

        def one(c, i):
            y, running, t_final, steps = c
            t = ts[0] + (j * k + i).astype(dtype) * dt
            y, stop, took = advance_bl(shared_, per_, t, y, running)
            t_final = jnp.where(took, t + dt, t_final)
            steps = steps + running
            return (y, running & ~stop, t_final, steps), None

        was_running = running
        (y, running, t_final, steps), _ = lax.scan(one, (y, running, t_final, steps), jnp.arange(k))
        # only states that pass the divergence test are folded: a stop state lies beyond
        # the limits, and one step can take it there from anywhere (|y| 4e7 seen at RK4
        # h = 0.01 s), which would swamp the batch's costs and their gradient
        use = was_running & running
        acc = fold_bl(shared_, per_, acc, ts_j1(j), y, use)
        return (shared_, per_, y, acc, running, t_final, steps), None

    ts_arr = jnp.asarray(ts, dtype)

    def ts_j1(j):
        return ts_arr[j + 1]

    body = jax.checkpoint(interval) if integrator.checkpoint else interval
    carry = (split.shared, split.per, y, acc, running, t_final, steps)
    (_, _, y, acc, running, t_final, steps), _ = lax.scan(body, carry, jnp.arange(ts.shape[0] - 1))
    status = jnp.where(fallen | ~running, DIVERGED, OK).astype(jnp.int32)
    t_final = jnp.where(status == OK, ts[-1], t_final)
    first_axis = lambda tree: jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, -1, 0), tree)  # noqa: E731
    return BatchRollout(first_axis(y), t_final, status, steps, first_axis(acc))


def plant_axes(loop: ClosedLoop):
    """`loop_axes` with the plant's leaves batched (axis 0) and the rest shared."""
    none = jax.tree_util.tree_map(lambda _: None, loop)
    plant = jax.tree_util.tree_map(lambda _: 0, loop.plant)
    return eqx.tree_at(lambda lp: lp.plant, none, plant, is_leaf=lambda x: x is None)


def reduce_batch(loop: ClosedLoop, state0, ts, integrator, reducer, *, lanes: int, truth=None, count=None) -> Any:
    """`simulate_batch` over the save grid `ts` with the plant's leaves batched, each
    rollout's reduction finished (`finish_batch`): a sweep's or a validation's rows."""
    ts = np.asarray(ts)
    axes = plant_axes(loop)
    r = simulate_batch(
        loop,
        state0,
        float(ts[-1]),
        integrator,
        t0=float(ts[0]),
        loop_axes=axes,
        lanes=lanes,
        reducer=reducer,
        ts=ts,
        count=count,
    )
    return finish_batch(loop, r, reducer, ts, loop_axes=axes, truth=truth, lanes=lanes)


def finish_batch(loop, rollout: BatchRollout, reducer, ts, *, loop_axes=0, truth=None, lanes=None) -> Any:
    """`reducer.finish(loop, ts, acc, final, status, t_final, num_steps, truth)` per
    rollout (vmapped, not unrolled: it runs once per rollout), `lanes` at a time."""
    ts = jnp.asarray(ts)
    is_none = lambda x: x is None  # noqa: E731
    axes = jax.tree_util.tree_broadcast(loop_axes, loop, is_leaf=is_none)
    loop_b, loop_s = eqx.partition(loop, jax.tree_util.tree_map(lambda a: a is not None, axes, is_leaf=is_none))
    r = rollout
    batched = (loop_b, r.reduced, r.final, r.status, r.t_final, r.num_steps, truth)

    def some(args):
        lb, acc, final, status, t_final, steps, tr = args

        def one(lb_, acc_, final_, status_, t_final_, steps_, tr_):
            return reducer.finish(eqx.combine(lb_, loop_s), ts, acc_, final_, status_, t_final_, steps_, tr_)

        return jax.vmap(one)(lb, acc, final, status, t_final, steps, tr)

    n = r.status.shape[0]
    if lanes is None or n % lanes or n == lanes:
        return some(batched)
    parts = lax.map(some, jax.tree_util.tree_map(lambda x: x.reshape(n // lanes, lanes, *x.shape[1:]), batched))
    return jax.tree_util.tree_map(lambda x: x.reshape(n, *x.shape[2:]), parts)
