"""jax.grad through a rollout (diffrax's adaptive solver, the default adjoint) matches
central finite differences."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from helpers import cached_jit, paper_scenario

from jaxadapt import Integrator, initial_state, make_loop, simulate


def _rollout_loss(r):
    """integral of |q|^2 (trapezoid on the save grid) plus a small final-gain term."""
    y2 = jnp.sum(r.states.plant[:, :2] ** 2, axis=-1)
    return jnp.sum(0.5 * (y2[1:] + y2[:-1]) * jnp.diff(r.ts)) + 1e-4 * jnp.sum(r.final.regulator.K**2)


def _value_and_grad():
    """The loss and its gradient w.r.t. (sigma0, K0, A_m) under the continuous switch,
    in one compiled program (tracing reverse mode through diffrax, not integrating, is
    what the test spends): the finite differences take its value. The hard switch's
    zero K0 derivative is a property of the vector field (tests/test_switching.py);
    the fixed-step engine's gradient is tested in tests/test_tune.py."""
    sc = paper_scenario("fig6_7")
    base = sc.design
    ts = jnp.linspace(0.0, 1.0, 51)

    def loss(sigma0, K0, A_m):
        design = eqx.tree_at(lambda d: (d.sigma0, d.K0, d.A_m), base, (sigma0, K0, A_m))
        design = dataclasses.replace(design, switch="continuous", realisation="reduced")  # compiles faster than "full"
        loop = make_loop(sc.plant, design)
        r = simulate(loop, initial_state(loop, sc.initial), ts, Integrator(rtol=1e-11, atol=1e-12))
        return _rollout_loss(r)

    # sigma is active: ||k(0)|| ~ 229 sits inside the continuous ramp [K0, 2 K0]
    return cached_jit(jax.value_and_grad(loss, argnums=(0, 1, 2))), (jnp.asarray(0.5), jnp.asarray(150.0), base.A_m)


def _central(f, args, i, index, h):
    def shifted(d):
        a = list(args)
        a[i] = a[i].at[index].add(d) if index is not None else a[i] + d
        return f(*a)

    return (shifted(h) - shifted(-h)) / (2 * h)


def test_grad_matches_finite_differences():
    value_and_grad, args = _value_and_grad()
    grads = value_and_grad(*args)[1]
    loss = lambda *a: value_and_grad(*a)[0]  # noqa: E731
    checks = [
        (0, None, 1e-4),
        (1, None, 1e-3),
        (2, (1, 0), 1e-4),
        (2, (1, 1), 1e-4),
        (2, (3, 2), 1e-4),
        (2, (3, 1), 1e-4),
    ]
    for i, index, h in checks:
        g = grads[i] if index is None else grads[i][index]
        fd = _central(loss, args, i, index, h)
        assert abs(float(g)) > 1e-8, (i, index)  # a real, nonzero sensitivity
        np.testing.assert_allclose(g, fd, rtol=1e-4, err_msg=f"argument {i} entry {index}")
