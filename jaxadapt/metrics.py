"""Reductions of one rollout to numbers (jittable, so sweeps compute them in-program)."""

import jax
import jax.numpy as jnp

from .closed_loop import ClosedLoop
from .design import certificate_margin
from .setup import Design, spr_certificate
from .simulate import OK, Rollout

#: the settling tolerance on max_i |y_i| (rad for the arm)
SETTLE_TOL = 0.01
#: estimates count as settled when they move less than this (relative) over the last 10 %
SETTLED_RTOL = 1e-2


def signals(loop: ClosedLoop, rollout: Rollout) -> dict:
    """y, u, e1 along the saved trajectory (zeros where not valid)."""
    return jax.vmap(loop.outputs)(rollout.states)


def settling_time(ts, y, valid, tol=SETTLE_TOL):
    """First saved time after which max_i |y_i| stays below `tol`; inf if never."""
    above = (jnp.max(jnp.abs(y), axis=-1) >= tol) | ~valid
    last_above = jnp.max(jnp.where(above, jnp.arange(ts.shape[0]), -1))
    settled = last_above < ts.shape[0] - 1
    return jnp.where(settled, ts[jnp.minimum(last_above + 1, ts.shape[0] - 1)], jnp.inf)


def _trapezoid(ts, f, valid):
    w = valid[1:] & valid[:-1]
    return jnp.sum(jnp.where(w, 0.5 * (f[1:] + f[:-1]) * jnp.diff(ts), 0.0))


def _has_settled(x, ts, valid):
    """Relative change of x over the last 10 % of the horizon below SETTLED_RTOL."""
    t_end = ts[-1]
    i0 = jnp.argmax(ts >= t_end - 0.1 * (t_end - ts[0]))
    x0, x1 = x[i0], x[-1]
    change = jnp.linalg.norm(x1 - x0) / jnp.maximum(jnp.linalg.norm(x1), 1e-12)
    return valid[-1] & (change < SETTLED_RTOL)


def certificate_margins(loop: ClosedLoop, design: Design, rollout: Rollout):
    """Theorem 3's margin (35) at each saved time (zeros where not valid)."""
    P, _, _ = spr_certificate(design)
    bank = loop.regulator.filters

    def one(state):
        return certificate_margin(P, design.mu, design.C, design.sigma0, bank.matrices(state.Y), state.B_hat, state.K)

    return jnp.where(rollout.valid, jax.vmap(one)(rollout.states), 0.0)


def summarise(loop: ClosedLoop, design: Design, rollout: Rollout, truth=None) -> dict:
    """Per-rollout numbers: status, settled flag, settling time, final max|y|, peak |u|,
    integrals of |y|^2 and |u|^2, max ||K||, min certificate margin, and (with `truth`
    = (G, B)) final ||B_hat - B||, ||G_hat - G||."""
    s = signals(loop, rollout)
    ts, valid, states = rollout.ts, rollout.valid, rollout.states
    t_settle = settling_time(ts, s["y"], valid)
    ok = rollout.status == OK
    out = {
        "status": rollout.status,
        "settled": ok & jnp.isfinite(t_settle),
        "settling_time": t_settle,
        "final_max_abs_y": jnp.max(jnp.abs(loop.plant.output(rollout.final.plant))),
        "peak_abs_u": jnp.max(jnp.where(valid[:, None], jnp.abs(s["u"]), 0.0)),
        "int_y2": _trapezoid(ts, jnp.sum(s["y"] ** 2, -1), valid),
        "int_u2": _trapezoid(ts, jnp.sum(s["u"] ** 2, -1), valid),
        "max_norm_K": jnp.max(jnp.where(valid, jnp.sqrt(jnp.sum(states.K**2, (-2, -1))), 0.0)),
        "min_certificate_margin": jnp.min(jnp.where(valid, certificate_margins(loop, design, rollout), jnp.inf)),
        "B_hat_settled": ok & _has_settled(states.B_hat, ts, valid),
        "G_hat_settled": ok & _has_settled(states.G_hat, ts, valid),
        "K_settled": ok & _has_settled(states.K, ts, valid),
        "t_final": rollout.t_final,
        "num_steps": rollout.num_steps,
    }
    if truth is not None:
        G, B = truth
        out["final_B_error"] = jnp.linalg.norm(rollout.final.B_hat - B)
        out["final_G_error"] = jnp.linalg.norm(rollout.final.G_hat - G)
    return out
