"""The adaptive observer (4), (7), (8) on linear plants whose truth is known.

The gradient law (7) converges at a rate set by the conditioning of the
regressor C X; for (u, y) regressors of form (2) that conditioning is poor
(condition numbers of 10^3 are common), so the plant, observer poles and
excitation below were chosen for a well-conditioned case (about 250)."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxadapt import (
    Design,
    Integrator,
    LinearPlant,
    Multisine,
    make_loop,
    place_observer_poles,
    simulate,
)

pytestmark = pytest.mark.usefixtures("cacheable_programs")  # conftest.py

A = jnp.array([[0.0, 1.0], [-1.0, -2.0]])
C = jnp.array([[1.0, 0.0]])
G = jnp.array([[0.5], [-2.6]])
B = jnp.array([[0.4], [1.0]])


def _rollout(excitation, t1, gamma=40.0, realisation="full"):
    design = Design(
        A=A,
        C=C,
        G0=place_observer_poles(A, C, [-3.2, -3.3]),
        gamma_theta=jnp.asarray(gamma),
        A_m=-jnp.eye(2),
        gamma_k=jnp.asarray(0.0),
        sigma0=jnp.asarray(0.0),
        K0=jnp.asarray(1.0),
        Q=jnp.eye(2),
        mu=jnp.asarray(0.1),
        realisation=realisation,
    )
    plant = LinearPlant(A, C, G, B)
    assert np.max(np.linalg.eigvals(A + G @ C).real) < 0  # a stable plant: open loop, u = r(t)
    loop = make_loop(plant, design)
    loop = type(loop)(loop.plant, loop.observer, loop.regulator, excitation)
    state0 = loop.init(jnp.array([1.0, -1.0]), jnp.zeros(2), jnp.zeros((2, 1)), jnp.zeros((2, 1)), jnp.zeros((1, 2)))
    return loop, simulate(loop, state0, jnp.linspace(0.0, t1, 201), Integrator(rtol=1e-8, atol=1e-10, y_max=1e3))


@pytest.mark.parametrize("realisation", ["full", "reduced"])
def test_identifies_B_and_G_under_persistent_excitation(realisation):
    excitation = Multisine(
        amplitudes=jnp.array([[3.0, 3.0, 3.0]]),
        frequencies=jnp.array([1.0, 1.4, 3.2]),  # 6 spectral lines for 2 m n = 4 parameters
        phases=jnp.array([0.0, 1.0, 2.0]),
    )
    _, r = _rollout(excitation, 200.0, gamma=100.0, realisation=realisation)
    assert int(r.status) == 0
    err_B = jnp.linalg.norm(r.final.observer.B_hat - B) / jnp.linalg.norm(B)
    err_G = jnp.linalg.norm(r.final.observer.G_hat - G) / jnp.linalg.norm(G)
    assert err_B < 0.01 and err_G < 0.01, (err_B, err_G)


def test_output_error_vanishes_without_excitation():
    loop, r = _rollout(None, 40.0)
    assert int(r.status) == 0
    e1 = jnp.abs(r.states.observer.x_hat[:, 0] - r.states.plant[:, 0])
    assert e1[0] > 0.5  # it starts far off ...
    assert e1[-1] < 1e-4  # ... and ends near zero
    # but without excitation the parameters need not be identified
    assert jnp.linalg.norm(r.final.observer.B_hat - B) / jnp.linalg.norm(B) > 0.05
