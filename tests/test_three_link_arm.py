"""The three-link arm (n = 6, m = 3): its physics, its linearisation, and the closed
loop built on it against the literal dense transcription."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import dense_of, energy_drift, random_state, reduced_against_full
from reference import flatten, three_link_rhs

from jaxadapt import ThreeLinkArm, from_dict, make_loop, plant_truth

pytestmark = pytest.mark.usefixtures("cacheable_programs")  # conftest.py

ARMS = [ThreeLinkArm(), ThreeLinkArm(0.7, 1.3, 0.9, 1.3, 0.7, 1.2), ThreeLinkArm(1.1, 0.8, 1.25, 0.9, 1.4, 0.75, 9.7)]


def _params(arm):
    return tuple(float(getattr(arm, f.name)) for f in arm.parameters)


@pytest.mark.parametrize("arm", ARMS)
def test_energy_conserved_without_torque(arm):
    drift, ys = energy_drift(arm, jnp.array([0.9, -1.7, 0.6, 0.5, 1.1, -0.8]), 5.0)
    assert drift < 1e-9
    assert jnp.ptp(ys[:, 0]) > 1.0  # a large, chaotic swing, not a trivial motion


@pytest.mark.parametrize("arm", ARMS)
def test_vector_field_matches_absolute_angle_transcription(arm):
    rng = np.random.default_rng(1)
    for _ in range(5):
        x, tau = 1.5 * rng.standard_normal(6), rng.standard_normal(3)
        ours = arm.vector_field(jnp.asarray(x), jnp.asarray(tau))
        np.testing.assert_allclose(ours, three_link_rhs(_params(arm), x, tau), rtol=1e-11, atol=1e-11)


def test_energy_is_that_of_the_point_masses():
    """T + V from the tips' positions (x_k, z_k) and their velocities by jvp."""
    arm = ARMS[2]
    L, M = [arm.L1, arm.L2, arm.L3], [arm.M1, arm.M2, arm.M3]

    def tips(q):
        phi = jnp.cumsum(q)
        return jnp.cumsum(jnp.stack([L[i] * jnp.sin(phi[i]) for i in range(3)])), jnp.cumsum(
            jnp.stack([L[i] * jnp.cos(phi[i]) for i in range(3)])
        )

    x = jnp.array([0.3, -1.1, 2.0, 0.7, -0.4, 1.3])
    (px, pz), (vx, vz) = jax.jvp(tips, (x[:3],), (x[3:],))
    energy = sum(0.5 * M[k] * (vx[k] ** 2 + vz[k] ** 2) + M[k] * arm.g * pz[k] for k in range(3))
    np.testing.assert_allclose(arm.energy(x), energy, rtol=1e-13)


@pytest.mark.parametrize("arm", ARMS)
def test_observer_form_reproduces_jacobian_transfer_matrix(arm):
    """C (sI - A - G C)^-1 B of the observer form (2) equals the transfer matrix of the
    Jacobian linearisation of the vector field at the upright."""
    sc = from_dict({"plant": {"kind": "three_link_arm"}})
    A, C = sc.design.A, sc.design.C
    G, B, _ = plant_truth(arm, A, C)
    x0, u0 = jnp.zeros(6), jnp.zeros(3)
    Jx = jax.jacfwd(arm.vector_field, 0)(x0, u0)
    Ju = jax.jacfwd(arm.vector_field, 1)(x0, u0)
    A_p, B_p, C_p = arm.linearisation()
    np.testing.assert_allclose(A_p, Jx, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(B_p, Ju, rtol=1e-12, atol=1e-12)
    for s in (0.3 + 0.0j, 1.0 + 2.0j, -0.5 + 3.0j, 5.0 - 1.0j):
        ours = C @ jnp.linalg.solve(s * jnp.eye(6) - A - G @ C, B)
        phys = C_p @ jnp.linalg.solve(s * jnp.eye(6) - Jx, Ju)
        np.testing.assert_allclose(ours, phys, rtol=1e-10, atol=1e-12)


def test_closed_loop_matches_dense_transcription():
    sc = from_dict({"plant": {"kind": "three_link_arm", "L2": 1.3, "M3": 0.8}, "controller": {"K0": 500.0}})
    loop = make_loop(sc.plant, sc.design)
    for i in range(3):
        state = random_state(loop, jax.random.PRNGKey(i))
        ours = flatten(loop.vector_field(0.0, state))
        ref = dense_of(loop, sc.design).rhs(0.0, flatten(state))
        np.testing.assert_allclose(ours, ref, rtol=1e-12, atol=1e-12 * np.max(np.abs(ref)))


def test_reduced_filters_reproduce_full_at_n6():
    """The Faddeev-LeVerrier realisation of the filters (8), (15) at n = 6."""
    red, full = reduced_against_full(from_dict({"plant": {"kind": "three_link_arm"}}).design.A_m, 3.0)
    np.testing.assert_allclose(red, full, rtol=1e-9, atol=1e-9)
