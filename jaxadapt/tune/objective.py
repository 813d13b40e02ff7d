"""The tuning objective: a bounded cost per rollout, a robust aggregate over a batch,
and a penalty on the violation of Theorem 3's certificate (35).

Per rollout, over the horizon [0, T] (trapezoid on the saved grid):

    J_track  = int_0^{t_f} (y^T y + rho u^T u) dt
    J_settle = mean over the last `settle_window` T of z / (1 + z),  z = |y|^2 / tol^2
               (an entry after a fall counts as 1)
    J        = cap tanh((J_track + w_settle J_settle) / cap) + w_fall (T - t_f) / T

where t_f is where the solve stopped (T, or the fall: the core's terminating
event ends the solve there). A falling arm therefore costs at most
cap + w_fall, a large but finite number with a finite gradient.

The batch aggregate is the mean of J or CVaR_alpha (the mean of the worst
ceil((1 - alpha) N) costs). Added to it, with weight `certificate_weight`:

    J_cert = mean over rollouts of (1/T) int_0^{t_f} max(0, -margin(t)) dt

with margin(t) the left side of (35). D = P^-1 C^T never enters the simulated
loop, so Q and mu (and D with them) reach the loss *only* through J_cert: their
gradient is zero unless the weight is positive and the margin is violated.
"""

import math
from typing import NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._types import Array, Float
from ..closed_loop import ClosedLoop
from ..design import spr_pair
from ..setup import Design, Initial, initial_state, make_loop
from ..simulate import OK, Integrator, simulate
from ..sweep.samplers import Sampler, draw_batch
from .params import Tunable

#: sqrt below this argument is taken as zero (keeps gradients finite at zero)
_TINY = 1e-300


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
    cvar_alpha: float = eqx.field(static=True, default=0.0)

    def __check_init__(self):
        for name in ("rho", "settle_weight", "fall_weight", "certificate_weight"):
            if not float(getattr(self, name)) >= 0:
                raise ValueError(f"{name}: must be non-negative, got {getattr(self, name)}")
        for name in ("settle_tol", "cost_cap"):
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


def _safe_sqrt(x):
    ok = x > _TINY
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def _lambda_max_gram(N: Float[Array, "n m"]):
    """Largest eigenvalue of N^T N for m <= 2, in closed form (no eig: finite gradients
    also where N = 0 or the eigenvalues coincide)."""
    G = N.T @ N
    if G.shape[0] == 1:
        return G[0, 0]
    a, b, c = G[0, 0], G[0, 1], G[1, 1]
    return 0.5 * (a + c) + _safe_sqrt(0.25 * (a - c) ** 2 + b**2)


def margin_fn(design: Design, filters):
    """margin(state): the left side of (35), as `jaxadapt.design.certificate_margin`
    computes it, written so that reverse mode is finite everywhere (Y = 0 at t = 0).

    Requires C with orthonormal rows (||P Z C^T C|| = ||P Z C^T||) and m <= 2."""
    C = design.C
    P, _, _ = spr_pair(design.A_m, C, design.Q)
    lam = jnp.linalg.eigvalsh(P)[0]

    def margin(state):
        Yi = filters.matrices(state.Y)
        YB = jnp.einsum("ijk,kl->jil", Yi, state.B_hat).reshape(Yi.shape[1], -1)
        YBk = jnp.einsum("ijk,ki->j", Yi, state.B_hat @ state.K)
        first = _safe_sqrt(_lambda_max_gram(P @ YB @ (YB.T @ C.T)))
        v = P @ YBk
        second = design.sigma0 * _safe_sqrt(jnp.sum(v**2))
        return design.mu * lam - first - second

    return margin


def check_output_matrix(C) -> None:
    """The objective's margin needs C C^T = I and m <= 2 (the arm's C)."""
    C = np.asarray(C)
    if C.shape[0] > 2 or not np.allclose(C @ C.T, np.eye(C.shape[0])):
        raise ValueError("C: the tuning objective needs orthonormal rows and at most 2 outputs")


def _trace(loop: ClosedLoop, design: Design):
    margin = margin_fn(design, loop.regulator.filters)

    def f(t, state, args=None):
        out = loop.outputs(state)
        return {"y": out["y"], "u": out["u"], "margin": margin(state)}

    return f


def adjoint(integrator: Integrator) -> diffrax.RecursiveCheckpointAdjoint:
    """Reverse mode through the solve, checkpointing every step (memory: `max_steps`
    copies of the loop's carry per rollout, so size `max_steps` to the horizon).

    Why not diffrax's default (about sqrt(2 max_steps) checkpoints, recomputing the
    rest): with equinox 0.13.8 / diffrax 0.7.2 under `jit`, when the terminating event
    stops a solve early, that schedule silently drops the cotangent of some saved
    values (their gradient comes back exactly zero; `tests/test_tune.py` checks the
    gradient of a batch with a falling rollout against finite differences). Storing
    every step takes the schedule's special case, which is exact, and also avoids
    the recomputation."""
    return diffrax.RecursiveCheckpointAdjoint(checkpoints=integrator.max_steps)


def _trapezoid(ts, f, valid):
    w = valid[1:] & valid[:-1]
    return jnp.sum(jnp.where(w, 0.5 * (f[1:] + f[:-1]) * jnp.diff(ts), 0.0))


def cost_from_trace(ts, trace: dict, valid, status, t_final, objective: Objective) -> dict:
    """The parts of one rollout's cost (module docstring) from its saved y, u and margin."""
    o = objective
    horizon = ts[-1] - ts[0]
    y2 = jnp.sum(trace["y"] ** 2, -1)
    track = _trapezoid(ts, y2 + o.rho * jnp.sum(trace["u"] ** 2, -1), valid)
    window = ts >= ts[-1] - o.settle_window * horizon
    z = y2 / o.settle_tol**2
    settle = jnp.sum(jnp.where(window, jnp.where(valid, z / (1 + z), 1.0), 0.0)) / jnp.sum(window)
    fall = jnp.where(status == OK, 0.0, (ts[-1] - t_final) / horizon)
    cost = o.cost_cap * jnp.tanh((track + o.settle_weight * settle) / o.cost_cap) + o.fall_weight * fall
    out = {"cost": cost, "track": track, "settle": settle, "fall": fall}
    if "margin" in trace:
        out["certificate"] = _trapezoid(ts, jnp.maximum(0.0, -trace["margin"]), valid) / horizon
    return out


def rollout_cost(
    tunable: Tunable, plant, initial: Initial, K_factor, ts, integrator: Integrator, objective: Objective,
    switch: str | None = None,
) -> dict:
    """One rollout from the tuned constants: its cost parts, status and t_f."""
    design = tunable.design(switch)
    initial = initial._replace(K=tunable.initial_gain(K_factor, design.A_m))
    loop = make_loop(plant, design)
    r = simulate(loop, initial_state(loop, initial), ts, integrator, saveat_fn=_trace(loop, design), adjoint=adjoint(integrator))
    out = cost_from_trace(ts, r.states, r.valid, r.status, r.t_final, objective)
    out.update(status=r.status, t_final=r.t_final, final_max_abs_y=jnp.max(jnp.abs(r.final["y"])), num_steps=r.num_steps)
    return out


def aggregate(costs: Float[Array, " N"], alpha: float):
    """mean (alpha = 0) or CVaR_alpha: the mean of the worst ceil((1 - alpha) N)."""
    if alpha == 0:
        return jnp.mean(costs)
    k = max(1, math.ceil((1 - alpha) * costs.shape[0]))
    return jnp.mean(jax.lax.top_k(costs, k)[0])


def batch_loss(
    tunable: Tunable, batch: Batch, ts, integrator: Integrator, objective: Objective, switch: str | None = None
):
    """(loss, per-rollout parts): aggregate(J) + certificate_weight mean(J_cert)."""
    parts = jax.vmap(
        lambda p, i, f: rollout_cost(tunable, p, i, f, ts, integrator, objective, switch)
    )(batch.plant, batch.initial, batch.K_factor)
    loss = aggregate(parts["cost"], objective.cvar_alpha) + objective.certificate_weight * jnp.mean(parts["certificate"])
    return loss, parts
