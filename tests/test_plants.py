"""Physics of the arm: energy conservation, and its linearisation in observer coordinates."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference import arm_rhs

from jaxadapt import TwoLinkArm, plant_truth
from jaxadapt.scenario import PAPER_A, PAPER_C

ARMS = [TwoLinkArm(), TwoLinkArm(0.7, 1.3, 1.3, 0.7), TwoLinkArm(1.2, 0.8, 0.9, 1.4, 9.7)]


@pytest.mark.parametrize("arm", ARMS)
def test_energy_conserved_without_torque(arm):
    x0 = jnp.array([0.9, -1.7, 0.5, 1.1])
    term = diffrax.ODETerm(lambda t, x, args: arm.vector_field(x, jnp.zeros(2)))
    sol = diffrax.diffeqsolve(
        term, diffrax.Dopri8(), 0.0, 10.0, 1e-3, x0, saveat=diffrax.SaveAt(ts=jnp.linspace(0, 10, 101)),
        stepsize_controller=diffrax.PIDController(rtol=1e-13, atol=1e-13), max_steps=200_000,
    )
    E = jax.vmap(arm.energy)(sol.ys)
    drift = jnp.max(jnp.abs(E - E[0])) / jnp.abs(E[0])
    assert drift < 1e-9
    # and the motion is far from trivial (the arm swings through large angles)
    assert jnp.ptp(sol.ys[:, 0]) > 1.0


@pytest.mark.parametrize("arm", ARMS)
def test_vector_field_matches_reference_transcription(arm):
    p = tuple(float(getattr(arm, k)) for k in ("L1", "L2", "M1", "M2", "g"))
    rng = np.random.default_rng(0)
    for _ in range(5):
        x, tau = rng.standard_normal(4), rng.standard_normal(2)
        np.testing.assert_allclose(arm.vector_field(jnp.asarray(x), jnp.asarray(tau)), arm_rhs(p, x, tau), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("arm", ARMS)
def test_observer_form_reproduces_physical_transfer_matrix(arm):
    """C (sI - A - G C)^-1 B equals the transfer matrix of the Jacobian linearisation at q = 0."""
    A, C = jnp.asarray(PAPER_A), jnp.asarray(PAPER_C)
    G, B, _ = plant_truth(arm, A, C)
    x0, u0 = jnp.zeros(4), jnp.zeros(2)
    Jx = jax.jacfwd(arm.vector_field, 0)(x0, u0)
    Ju = jax.jacfwd(arm.vector_field, 1)(x0, u0)
    Cp = jnp.eye(2, 4)
    for s in (0.3 + 0.0j, 1.0 + 2.0j, -0.5 + 3.0j, 5.0 - 1.0j):
        ours = C @ jnp.linalg.solve(s * jnp.eye(4) - A - G @ C, B)
        phys = Cp @ jnp.linalg.solve(s * jnp.eye(4) - Jx, Ju)
        np.testing.assert_allclose(ours, phys, rtol=1e-10, atol=1e-12)
    # the structure method.md records: rows 1, 3 of A + G C and of B
    AGC = A + G @ C
    np.testing.assert_allclose(AGC[0], [4, 1, 0, 0], atol=1e-10)
    np.testing.assert_allclose(AGC[2], [0, 0, 4, 1], atol=1e-10)
    np.testing.assert_allclose(B[jnp.array([0, 2])], 0.0, atol=1e-10)
    d11, d12, d22 = arm.mass_matrix(0.0)
    np.testing.assert_allclose(B[jnp.array([1, 3])], jnp.linalg.inv(jnp.array([[d11, d12], [d12, d22]])), rtol=1e-10)
