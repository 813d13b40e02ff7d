"""The tuning objective: a bounded cost per rollout, a robust aggregate over a batch,
and a penalty on the violation of Theorem 3's certificate (35).

Per rollout, over the horizon [0, T] (trapezoid on the saved grid):

    J_track  = int_0^{t_f} (y^T y + rho u^T u) dt
    J_settle = mean over the last `settle_window` T of z / (1 + z),  z = |y|^2 / tol^2
               (an entry after a fall counts as 1)
    J_bar    = (1/T) int_0^{t_f} max(0, max_i |y_i| - a)^2 dt
    J        = cap S((J_track + w_settle J_settle) / cap) + w_fall (T - t_f) / T + w_bar J_bar

with S = tanh (`saturation = "tanh"`, bounded by 1) or S = log1p (`"log"`, unbounded
but slow). The fall term is piecewise constant in the constants (zero gradient), so
a rollout heading for a fall steers the gradient only through J_track: tanh's
derivative vanishes like exp(-2 J / cap) there, log1p's like cap / J. The barrier
J_bar (`barrier_weight` w_bar, off by default; `barrier_angle` a, rad) is the
differentiable surrogate of not falling: unsaturated, it is positive only while an
output is past a, so its gradient is that of keeping the approach to a fall low.

where t_f is where the solve stopped (T, or the fall: the core's terminating
event ends the solve there). With tanh a falling arm therefore costs at most
cap + w_fall, a large but finite number with a finite gradient.

The batch aggregate is the mean of J or CVaR_alpha (the mean of the worst
ceil((1 - alpha) N) costs). Added to it, with weight `certificate_weight`:

    J_cert = mean over rollouts of cap S(C / cap),  C = (1/T) int_0^{t_f} max(0, -margin(t)) dt

with margin(t) the left side of (35). D = P^-1 C^T never enters the simulated
loop, so Q and mu (and D with them) reach the loss *only* through J_cert: their
gradient is zero unless the weight is positive and the margin is violated.
"""

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .._types import Array, Float, Int, Scalar
from ..assemble import Design, Initial, initial_state, make_loop, vmap_calls_lapack
from ..design import Certificate
from ..engine import AbstractReducer, finish_batch, plant_axes, reduce_batch, simulate_lockstep
from ..integrate import OK, Integrator
from ..metrics import certificate
from ..sweep.samplers import Sampler, draw_batch
from .params import Tunable

#: the most rollouts in a block of a batch (`_rollouts`): the unit the devices share
BLOCK = 128
_AXIS = "rollouts"
#: how a rollout's J_track + J_settle is saturated (module docstring)
SATURATIONS = ("tanh", "log")


def _weight(default):
    return eqx.field(converter=lambda x: jnp.asarray(x, dtype=float), default=default)


class Objective(eqx.Module):
    """Settings of the tuning objective (module docstring). The weights are arrays,
    so changing them does not recompile; `cvar_alpha` fixes the CVaR's size and is static."""

    rho: Array = _weight(1e-4)
    settle_weight: Array = _weight(1.0)
    settle_tol: Array = _weight(0.05)
    settle_window: Array = _weight(0.2)
    fall_weight: Array = _weight(10.0)
    cost_cap: Array = _weight(10.0)
    certificate_weight: Array = _weight(0.0)
    barrier_weight: Array = _weight(0.0)
    barrier_angle: Array = _weight(1.0)
    cvar_alpha: float = eqx.field(static=True, default=0.0)
    saturation: str = eqx.field(static=True, default="tanh")

    def saturate(self, x):
        """cap S(x / cap), S = tanh or log1p (module docstring)."""
        return self.cost_cap * (jnp.tanh if self.saturation == "tanh" else jnp.log1p)(x / self.cost_cap)

    def __check_init__(self):
        if self.saturation not in SATURATIONS:
            raise ValueError(f"saturation: must be one of {SATURATIONS}, got {self.saturation!r}")
        for name in ("rho", "settle_weight", "fall_weight", "certificate_weight", "barrier_weight"):
            if not float(getattr(self, name)) >= 0:
                raise ValueError(f"{name}: must be non-negative, got {getattr(self, name)}")
        for name in ("settle_tol", "cost_cap", "barrier_angle"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"{name}: must be positive, got {getattr(self, name)}")
        if not 0 <= self.cvar_alpha < 1:
            raise ValueError(f"cvar_alpha: must be in [0, 1), got {self.cvar_alpha}")
        if not 0 < float(self.settle_window) <= 1:
            raise ValueError(f"settle_window: must be in (0, 1], got {self.settle_window}")


class Batch(NamedTuple):
    """Training rollouts: plants, initial conditions, and the multiplicative
    perturbation of K(0) (K(0) is rebuilt from the tuned A_m, see `Tunable.initial_gain`)."""

    plant: eqx.Module
    initial: Initial
    K_factor: Float[Array, "N m n"]


def make_batch(sampler: Sampler, base, seed: int, indices) -> Batch:
    """Draw with the sweep samplers and recover each sample's K(0) factor
    (K_sample / K_base entrywise; 1 where the base entry is zero)."""
    sample = draw_batch(sampler, base, seed, indices)
    K_base = base.initial.K
    nonzero = jnp.abs(K_base) > 1e-12 * jnp.max(jnp.abs(K_base))
    factor = jnp.where(nonzero, sample.initial.K / jnp.where(nonzero, K_base, 1.0), 1.0)
    return Batch(sample.plant, sample.initial, factor)


class CostAccumulator(NamedTuple):
    """Running parts of one rollout's cost over the saved times folded so far."""

    count: Int[Array, ""]
    t_prev: Scalar
    f_prev: Scalar  # y'y + rho u'u at t_prev
    c_prev: Scalar  # max(0, -margin) at t_prev
    b_prev: Scalar  # max(0, max|y| - barrier_angle)^2 at t_prev
    track: Scalar
    certificate: Scalar
    barrier: Scalar
    settle: Scalar  # sum over the settle window of z / (1 + z)


class CostParts(NamedTuple):
    """One rollout's training cost J and its parts (docs/tuning.md), with how it ended."""

    cost: Scalar  # J = S(J_track + settle_weight J_settle) + fall_weight J_fall + barrier_weight J_barrier
    track: Scalar
    settle: Scalar
    fall: Scalar
    barrier: Scalar
    certificate: Scalar  # J_cert, per unit time
    status: Int[Array, ""]
    t_final: Scalar
    final_max_abs_y: Scalar
    num_steps: Int[Array, ""]


class CostReducer(AbstractReducer):
    """The objective's parts (module docstring) folded over the saved times, as the
    engine integrates (`jaxadapt.engine`): trapezoids for J_track and J_cert, the
    window sum for J_settle."""

    objective: Objective
    certificate: Certificate
    window_from: Int[Array, ""]  # first saved index of the settle window
    window_size: Int[Array, ""]

    def start(self, loop, t, state) -> CostAccumulator:
        zero = jnp.zeros_like(t)
        empty = CostAccumulator(jnp.asarray(0, jnp.int32), *([zero] * 8))
        return self.update(loop, empty, t, state)

    def update(self, loop, acc: CostAccumulator, t, state) -> CostAccumulator:
        o = self.objective
        y = loop.plant.output(state.plant)
        u = loop.input(t, state)
        y2 = jnp.sum(y**2)
        f = y2 + o.rho * jnp.sum(u**2)
        K, Y = state.regulator
        margin = self.certificate(loop.observer.C, loop.regulator.filters.matrices(Y), state.observer.B_hat, K)
        c = jnp.maximum(0.0, -margin)
        b = jnp.maximum(0.0, jnp.max(jnp.abs(y)) - o.barrier_angle) ** 2
        half_dt = jnp.where(acc.count == 0, 0.0, 0.5 * (t - acc.t_prev))
        z = y2 / o.settle_tol**2
        in_window = acc.count >= self.window_from
        return CostAccumulator(
            count=acc.count + 1,
            t_prev=t,
            f_prev=f,
            c_prev=c,
            b_prev=b,
            track=acc.track + half_dt * (f + acc.f_prev),
            certificate=acc.certificate + half_dt * (c + acc.c_prev),
            barrier=acc.barrier + half_dt * (b + acc.b_prev),
            settle=acc.settle + jnp.where(in_window, z / (1 + z), 0.0),
        )

    def finish(self, loop, ts, acc: CostAccumulator, final, status, t_final, num_steps, truth=None) -> CostParts:
        """The parts of the cost: saved times after a fall count 1 in J_settle."""
        o = self.objective
        horizon = ts[-1] - ts[0]
        missing = self.window_size - jnp.clip(acc.count - self.window_from, 0, self.window_size)
        settle = (acc.settle + missing) / self.window_size
        fall = jnp.where(status == OK, 0.0, (ts[-1] - t_final) / horizon)
        barrier = acc.barrier / horizon
        cost = o.saturate(acc.track + o.settle_weight * settle) + o.fall_weight * fall + o.barrier_weight * barrier
        return CostParts(
            cost=cost,
            track=acc.track,
            settle=settle,
            fall=fall,
            barrier=barrier,
            certificate=acc.certificate / horizon,
            status=status,
            t_final=t_final,
            final_max_abs_y=jnp.max(jnp.abs(loop.plant.output(final.plant))),
            num_steps=num_steps,
        )


def cost_reducer(design: Design, ts, objective: Objective) -> CostReducer:
    ts = jnp.asarray(ts)
    window = ts >= ts[-1] - objective.settle_window * (ts[-1] - ts[0])
    return CostReducer(objective, certificate(design), jnp.argmax(window), jnp.sum(window))


def _blocks(n: int) -> tuple[int, int]:
    """(block size, number of blocks): the fewest blocks of at most `BLOCK`, as equal as can be."""
    nb = -(-n // BLOCK)
    return -(-n // nb), nb


def serial(batch: Batch) -> bool:
    """Whether `batch`'s programs run one at a time: its plant's vector field, which
    tuning vmaps, calls LAPACK (`jaxadapt.assemble.vmap_calls_lapack`)."""
    like = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(np.shape(x)[1:], jnp.result_type(x)), batch.plant)
    return vmap_calls_lapack(like, np.shape(batch.initial.plant)[1:], np.shape(batch.K_factor)[1])


def batch_mesh(n: int, one: bool = False) -> Mesh:
    """The devices a batch of `n` rollouts runs on: the most that share its blocks
    evenly (the first alone with `one`, `serial`). Its gradient and parts come out
    replicated on them (`replicated(n)`)."""
    devices = jax.devices()[:1] if one else jax.devices()
    nb = _blocks(n)[1]
    return Mesh(np.array(devices[: max(k for k in range(1, min(len(devices), nb) + 1) if nb % k == 0)]), (_AXIS,))


def places(k: int, one: bool = False) -> list:
    """Where `k` single-device programs run side by side, a thread each (the
    gradient's blocks, the validation's chunks), at most one per device: on the
    CPU the first device each time, whose one executable then runs on every core
    at once (host devices share the same cores, and each would compile the program
    again: measured, 37 s against 63 s for tuning's first gradient on 2 cores);
    elsewhere the first `k` devices; a single place with `one` (`serial`)."""
    devices = jax.devices()
    k = 1 if one else max(1, min(k, len(devices)))
    return [devices[0]] * k if devices[0].platform == "cpu" else devices[:k]


def replicated(n: int, one: bool = False) -> NamedSharding:
    """Where a batch of `n` leaves its gradient: put the trained leaves (and the
    optimiser's state) there too, so that every iteration calls one compiled program."""
    return NamedSharding(batch_mesh(n, one), PartitionSpec())


def _stacked_blocks(batch: Batch) -> Batch:
    """`batch` as (blocks, block size, ...) (`_blocks`), the last block padded with
    copies of its last rollout."""
    n = batch.K_factor.shape[0]
    block, nb = _blocks(n)
    take = np.minimum(np.arange(nb * block), n - 1)
    return jax.tree_util.tree_map(lambda x: x[take].reshape(nb, block, *x.shape[1:]), batch)


def split_blocks(batch: Batch) -> list[Batch]:
    """`batch` as a list of its blocks (`_stacked_blocks`)."""
    stacked = _stacked_blocks(batch)
    return [jax.tree_util.tree_map(lambda x: x[b], stacked) for b in range(stacked.K_factor.shape[0])]


def _rollouts(tunable: Tunable, batch: Batch, ts, integrator: Integrator, reducer_fn, switch=None, lanes=None):
    """Run `batch` from the tuned constants through the engine, in blocks of at
    most `BLOCK` rollouts (`_blocks`) shared by the devices (`jax.shard_map`).

    A block's numbers depend only on its rollouts and the block size, never on
    the device count: each block gets its own copy of the constants (stacked
    outside the devices' work), so reverse mode returns one gradient per block,
    and those are summed outside it in one fixed order. The devices used are the
    most that divide the number of blocks evenly (a short batch is one block).
    The forward loss is bitwise the same on any device count; its gradient is not
    quite (docs/tuning.md): `jaxadapt.tune.train.loss_and_grad` differentiates the
    blocks one program call at a time instead."""
    n = batch.K_factor.shape[0]
    block, nb = _blocks(n)
    blocks = _stacked_blocks(batch)
    sharding = replicated(n, serial(batch))
    params, static = eqx.partition(tunable, eqx.is_array)
    whole = lambda tree: jax.lax.with_sharding_constraint(tree, sharding)  # noqa: E731
    # replicated, so that the per-block gradients are summed whole (the same sum on any mesh)
    stacked = whole(jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (nb, *x.shape)), params))

    def local(stacked_, blocks_):
        one = lambda a: _block_rollouts(eqx.combine(a[0], static), a[1], ts, integrator, reducer_fn, switch, lanes)  # noqa: E731
        return jax.lax.map(one, (stacked_, blocks_))

    spec = PartitionSpec(_AXIS)
    parts = jax.shard_map(local, mesh=sharding.mesh, in_specs=(spec, spec), out_specs=spec, check_vma=False)(
        stacked, blocks
    )
    # replicated too, so that the batch's aggregate is one reduction (the same on any mesh)
    return whole(jax.tree_util.tree_map(lambda x: x.reshape(nb * block, *x.shape[2:])[:n], parts))


def _block_rollouts(tunable: Tunable, batch: Batch, ts, integrator: Integrator, reducer_fn, switch, lanes):
    """One block through the engine: fixed steps in lockstep (differentiable) when
    the integrator has a `dt`, else adaptive."""
    design = tunable.design(switch)
    K = jax.vmap(lambda f: tunable.initial_gain(f, design.A_m))(batch.K_factor)
    loop = make_loop(batch.plant, design)
    axes = plant_axes(loop)
    state0 = jax.vmap(lambda i: initial_state(loop, i))(batch.initial._replace(K=K))
    reducer = reducer_fn(design)
    ts = np.asarray(ts)
    if integrator.dt is None:
        return reduce_batch(loop, state0, ts, integrator, reducer, lanes=lanes)
    r = simulate_lockstep(loop, state0, ts, integrator, reducer, loop_axes=axes, layout=integrator.batching)
    return finish_batch(loop, r, reducer, ts, loop_axes=axes)


def block_parts(tunable: Tunable, block: Batch, ts: tuple, integrator: Integrator, objective: Objective) -> CostParts:
    """The per-rollout parts of one block (`split_blocks`): what `batch_loss` computes
    of each block, for `jaxadapt.tune.train.loss_and_grad`, which differentiates the
    blocks one at a time."""
    ts = np.asarray(ts)
    return _block_rollouts(tunable, block, ts, integrator, lambda d: cost_reducer(d, ts, objective), None, None)


def loss_of_parts(parts: CostParts, objective: Objective) -> Scalar:
    """The batch's loss from its rollouts' parts (`batch_loss`)."""
    w = objective.certificate_weight
    penalty = jnp.where(w > 0, w * jnp.mean(objective.saturate(parts.certificate)), 0.0)
    return aggregate(parts.cost, objective.cvar_alpha) + penalty


def check_output_matrix(C) -> None:
    """The engine's certificate margin is plain arithmetic for at most 3 outputs
    (`design.lambda_max_sym`)."""
    if np.asarray(C).shape[0] > 3:
        raise ValueError("C: the tuning objective's certificate margin needs at most 3 outputs")


def aggregate(costs: Float[Array, " N"], alpha: float):
    """mean (alpha = 0) or CVaR_alpha: the mean of the worst ceil((1 - alpha) N)."""
    if alpha == 0:
        return jnp.mean(costs)
    k = max(1, math.ceil((1 - alpha) * costs.shape[0]))
    return jnp.mean(jax.lax.top_k(costs, k)[0])


def batch_loss(
    tunable: Tunable, batch: Batch, ts, integrator: Integrator, objective: Objective, switch: str | None = None
):
    """(loss, per-rollout parts): aggregate(J) + certificate_weight mean(J_cert), on
    the engine (`jax.grad` needs the integrator's fixed step `dt`: lockstep).

    Each rollout's J_cert enters saturated like J, as cap S(J_cert / cap): a rollout on
    its way to a fall violates (35) by orders of magnitude (J_cert 1.5e5 seen), and
    unsaturated it would outweigh the whole batch's J in value and gradient. With a
    zero weight the term is dropped (not 0 x inf = NaN)."""
    parts = _rollouts(tunable, batch, ts, integrator, lambda d: cost_reducer(d, ts, objective), switch)
    return loss_of_parts(parts, objective), parts
