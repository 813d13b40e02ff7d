"""Reverse mode through diffrax with a terminating Event: a minimal standalone check.

Question (issue 8, item 4): does diffrax's default `RecursiveCheckpointAdjoint()`
(no `checkpoints=`, so about sqrt(2 max_steps) checkpoints and recomputation) give
wrong gradients under `jit` for solves that a terminating `diffrax.Event` stops early?

The model is an inverted pendulum linearised at the top, q'' = a q - c q' + b, on
[0, 4] s from q(0) = q0; the boolean event |q| > 1 ("fallen") stops it early. The
solve saves q at 41 times with `SaveAt(ts=..., fn=...)`; after the stop diffrax fills
the saves with inf, and the loss masks them exactly as jaxadapt's objectives do:

    L(p) = sum_i where(isfinite(q_i), q_i^2, 0)        (over the saved times)

Each case compares jax.grad (under jit) with central finite differences, for the
default adjoint, `checkpoints=max_steps` and `DirectAdjoint`. The cases make the
solve take far more steps than the default schedule has checkpoints, singly and
under `vmap` with lanes that stop at different steps or not at all. A last case
differentiates the stop time and the stopped state (`SaveAt(t1=True)`): there AD
and FD disagree for *every* adjoint (the boolean event stops at the end of an
accepted step, and diffrax does not differentiate step locations); a real-valued
event with a root finder makes them agree.

    python benchmarks/adjoint_event_repro.py

Exit 0: the default adjoint's gradients match finite differences (and the other
adjoints) on every masked-saves case. Exit 1: it does not (the printed verdict
names the case).
"""

import math
import sys

import jax

jax.config.update("jax_enable_x64", True)

import diffrax  # noqa: E402
import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import jaxlib  # noqa: E402
import numpy as np  # noqa: E402
import optimistix as optx  # noqa: E402

TS = jnp.linspace(0.0, 4.0, 41)
MAX_STEPS = 2048


def default_checkpoints(max_steps):
    """What equinox's checkpointed_while_loop uses when checkpoints=None."""
    return math.floor(-1.5 + math.sqrt(2 * max_steps + 0.25)) + 1


def solve(p, adjoint, *, max_steps=MAX_STEPS, t1_save=False, root_find=False):
    a, c, b, q0 = p[0], p[1], p[2], p[3]

    def f(t, y, args):
        q, v = y
        return jnp.stack([v, a * q - c * v + b])

    if root_find:  # real-valued: the root finder locates the crossing |q| = 1
        event = diffrax.Event(lambda t, y, args, **kw: jnp.abs(y[0]) - 1.0, optx.Newton(1e-12, 1e-12))
    else:  # boolean: stop at the end of the step where |q| > 1
        event = diffrax.Event(lambda t, y, args, **kw: jnp.abs(y[0]) > 1.0)
    return diffrax.diffeqsolve(
        diffrax.ODETerm(f),
        diffrax.Tsit5(),
        TS[0],
        TS[-1],
        None,
        jnp.stack([q0, jnp.zeros_like(q0)]),
        saveat=diffrax.SaveAt(ts=None if t1_save else TS, t1=t1_save, fn=lambda t, y, args: y[0]),
        stepsize_controller=diffrax.PIDController(rtol=1e-11, atol=1e-13),
        event=event,
        max_steps=max_steps,
        adjoint=adjoint,
        throw=False,
    )


def masked_loss(p, adjoint, **kw):
    q = solve(p, adjoint, **kw).ys
    return jnp.sum(jnp.where(jnp.isfinite(q), q, 0.0) ** 2)


def stop_loss(p, adjoint, **kw):
    """The stop time and the stopped state: t_f + q(t_f)^2."""
    sol = solve(p, adjoint, t1_save=True, **kw)
    return sol.ts[-1] + sol.ys[-1] ** 2


def batched(loss):
    return lambda P, adjoint, **kw: jnp.sum(jax.vmap(lambda p: loss(p, adjoint, **kw))(P))


def fd(fun, p, h=1e-6):
    """Central differences, one coordinate at a time."""
    p = np.asarray(p, float)
    g = np.zeros_like(p)
    for i in np.ndindex(p.shape):
        e = np.zeros_like(p)
        e[i] = h
        g[i] = (float(fun(jnp.asarray(p + e))) - float(fun(jnp.asarray(p - e)))) / (2 * h)
    return g


def adjoints(max_steps):
    return {
        "default RecursiveCheckpointAdjoint()": diffrax.RecursiveCheckpointAdjoint(),
        "RecursiveCheckpointAdjoint(checkpoints=max_steps)": diffrax.RecursiveCheckpointAdjoint(checkpoints=max_steps),
        "DirectAdjoint()": diffrax.DirectAdjoint(),
    }


# (name, loss, parameters, keyword arguments); p = (a, c, b, q0)
FALLS = [4.0, 0.5, 0.02, 0.01]  # stops near t = 1.8 s
STAYS = [-4.0, 2.0, 0.1, 0.2]  # a stable pendulum: never stops
CASES = [
    ("single solve, stopped early", masked_loss, FALLS, {}),
    ("single solve, not stopped (control)", masked_loss, STAYS, {}),
    (
        "vmap of 3: two stop at different steps, one runs to t1",
        batched(masked_loss),
        [FALLS, [6.0, 0.2, -0.03, -0.02], STAYS],
        {},
    ),
    ("single solve, stopped early, max_steps=256 (few checkpoints)", masked_loss, FALLS, {"max_steps": 256}),
]
STOP_CASES = [
    ("stop time and stopped state, boolean event", stop_loss, FALLS, {}),
    ("stop time and stopped state, event with root finder", stop_loss, FALLS, {"root_find": True}),
]


def run_case(name, loss, p, kw, tol):
    p = jnp.asarray(p)
    max_steps = kw.get("max_steps", MAX_STEPS)
    sols = jax.jit(jax.vmap(lambda q: solve(q, diffrax.RecursiveCheckpointAdjoint(), **kw)))(p.reshape(-1, 4))
    stats, fired = sols.stats["num_steps"], np.asarray(sols.result == diffrax.RESULTS.event_occurred)
    print(
        f"\n{name}\n  steps per solve {np.asarray(stats).tolist()}, event fired "
        f"{fired.tolist()}, "
        f"default checkpoints {default_checkpoints(max_steps)} of max_steps {max_steps}"
    )
    ref = fd(jax.jit(lambda q: loss(q, diffrax.RecursiveCheckpointAdjoint(checkpoints=max_steps), **kw)), p)
    print(f"  {'finite differences':50s} {np.array2string(ref.ravel(), precision=9, max_line_width=200)}")
    ok = {}
    for label, adj in adjoints(max_steps).items():
        g = np.asarray(jax.jit(jax.grad(lambda q: loss(q, adj, **kw)))(p))
        err = float(np.max(np.abs(g - ref)) / np.max(np.abs(ref)))
        ok[label] = err <= tol
        zeros = int(np.sum(g == 0.0))
        print(
            f"  {label:50s} {np.array2string(g.ravel(), precision=9, max_line_width=200)}"
            f"  rel. err {err:.1e}{'' if ok[label] else '  WRONG'}{f'  ({zeros} exact zeros)' if zeros else ''}"
        )
    return ok


def main() -> int:
    print(
        f"jax {jax.__version__}, jaxlib {jaxlib.__version__}, diffrax {diffrax.__version__}, "
        f"equinox {eqx.__version__}, optimistix {optx.__version__}; float64, CPU"
    )
    tol = 1e-5
    wrong = []
    for case in CASES:
        ok = run_case(*case, tol)
        if not ok["default RecursiveCheckpointAdjoint()"]:
            wrong.append(case[0])
    print("\n-- derivatives of the stop itself (not an adjoint question: informational) --")
    for case in STOP_CASES:
        run_case(*case, tol)
    for root_find in (False, True):

        def t_stop(q, root_find=root_find):
            return solve(q, diffrax.RecursiveCheckpointAdjoint(), t1_save=True, root_find=root_find).ts[-1]

        g = np.asarray(jax.jit(jax.grad(t_stop))(jnp.asarray(FALLS)))
        print(
            f"  d t_f / dp by AD, {'root finder' if root_find else 'boolean event'}: {g.tolist()}; by FD: "
            f"{fd(jax.jit(t_stop), jnp.asarray(FALLS)).tolist()}"
        )
    print()
    if wrong:
        print(f"VERDICT: the default RecursiveCheckpointAdjoint() gives WRONG gradients in: {'; '.join(wrong)}")
        return 1
    print(
        "VERDICT: the default RecursiveCheckpointAdjoint() agrees with finite differences, checkpoints=max_steps "
        f"and DirectAdjoint on every masked-saves case (rel. tol {tol:g}), including solves stopped early by the "
        "event and taking many more steps than the default schedule has checkpoints: no diffrax bug here. "
        "Gradients of the stop time / stopped state disagree with FD for every adjoint when the event is boolean."
    )
    return 0


if __name__ == "__main__":
    import argparse

    argparse.ArgumentParser(description=__doc__.splitlines()[0] + " (no options; about 2 minutes)").parse_args()
    sys.exit(main())
