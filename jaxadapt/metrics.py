"""Reductions of one rollout to numbers (jittable, so sweeps compute them in-program).

A rollout is first reduced at every saved time to a small *trace* (`trace_fn`:
y, u, ||K||, the certificate margin and the estimates), either after the solve
from the saved states or during it via `simulate(..., saveat_fn=trace_fn(...))`,
which keeps a batch's memory small. `summarise_trace` turns a trace into the
per-rollout numbers.
"""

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


def trace_fn(loop: ClosedLoop, design: Design):
    """f(t, state, args) -> dict of per-time signals; usable as diffrax's `SaveAt.fn`."""
    P, _, _ = spr_certificate(design)
    bank = loop.regulator.filters

    def f(t, state, args=None):
        out = loop.outputs(state, t)
        out["K_norm"] = jnp.sqrt(jnp.sum(state.K**2))
        out["margin"] = certificate_margin(
            P, design.mu, design.C, design.sigma0, bank.matrices(state.Y), state.B_hat, state.K
        )
        out.update(B_hat=state.B_hat, G_hat=state.G_hat, K=state.K)
        return out

    return f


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
    i0 = jnp.argmax(ts >= ts[-1] - 0.1 * (ts[-1] - ts[0]))
    change = jnp.linalg.norm(x[-1] - x[i0]) / jnp.maximum(jnp.linalg.norm(x[-1]), 1e-12)
    return valid[-1] & (change < SETTLED_RTOL)


def summarise_trace(ts, trace: dict, valid, final: dict, status, t_final, num_steps, truth=None) -> dict:
    """Per-rollout numbers from a trace (`final` is the trace at `t_final`): status,
    settled flag, settling time, final max|y|, peak |u|, integrals of |y|^2 and
    |u|^2, max ||K||, min certificate margin, whether B_hat, G_hat, K settled, and
    (with `truth` = (G, B)) final ||B_hat - B||_F, ||G_hat - G||_F."""
    t_settle = settling_time(ts, trace["y"], valid)
    ok = status == OK
    masked = lambda x, fill: jnp.where(valid.reshape((-1,) + (1,) * (x.ndim - 1)), x, fill)  # noqa: E731
    out = {
        "status": status,
        "settled": ok & jnp.isfinite(t_settle),
        "settling_time": t_settle,
        "final_max_abs_y": jnp.max(jnp.abs(final["y"])),
        "peak_abs_u": jnp.max(masked(jnp.abs(trace["u"]), 0.0)),
        "int_y2": _trapezoid(ts, jnp.sum(trace["y"] ** 2, -1), valid),
        "int_u2": _trapezoid(ts, jnp.sum(trace["u"] ** 2, -1), valid),
        "max_norm_K": jnp.max(masked(trace["K_norm"], 0.0)),
        "min_certificate_margin": jnp.min(masked(trace["margin"], jnp.inf)),
        "B_hat_settled": ok & _has_settled(trace["B_hat"], ts, valid),
        "G_hat_settled": ok & _has_settled(trace["G_hat"], ts, valid),
        "K_settled": ok & _has_settled(trace["K"], ts, valid),
        "t_final": t_final,
        "num_steps": num_steps,
    }
    if truth is not None:
        G, B = truth
        out["final_B_error"] = jnp.linalg.norm(final["B_hat"] - B)
        out["final_G_error"] = jnp.linalg.norm(final["G_hat"] - G)
    return out


def summarise(loop: ClosedLoop, design: Design, rollout: Rollout, truth=None) -> dict:
    """`summarise_trace` of a rollout that saved whole states. A rollout solved with
    `saveat_fn=trace_fn(loop, design)` goes to `summarise_trace` directly."""
    f = trace_fn(loop, design)
    trace = jax.vmap(f)(rollout.ts, rollout.states)
    r = rollout
    return summarise_trace(r.ts, trace, r.valid, f(r.t_final, r.final), r.status, r.t_final, r.num_steps, truth)
