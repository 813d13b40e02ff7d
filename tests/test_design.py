"""Design helpers against their defining equations and scipy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from helpers import paper_scenario, random_linear_design

from jaxadapt import (
    TwoLinkArm,
    matching_gain,
    place_observer_poles,
    plant_truth,
    solve_lyapunov,
    spr_pair,
    to_observer_form,
)
from jaxadapt.design import arm_reference_model
from jaxadapt.filters import faddeev_leverrier
from jaxadapt.scenario import PAPER_A, PAPER_C

A, C = jnp.asarray(PAPER_A), jnp.asarray(PAPER_C)


@pytest.mark.parametrize("poles", [[-3.0, -4.0, -5.0, -6.0], [-1.0, -1.0, -2.5, -7.0]])
def test_observer_poles_placed(poles):
    G0 = place_observer_poles(A, C, poles)
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(A + G0 @ C).real), np.sort(poles), atol=1e-6)


def test_observer_poles_differentiable():
    f = lambda p: jnp.sum(place_observer_poles(A, C, p) ** 2)  # noqa: E731
    p = jnp.array([-3.0, -4.0, -5.0, -6.0])
    g = jax.grad(f)(p)
    h = 1e-6
    fd = jnp.array([(f(p.at[i].add(h)) - f(p.at[i].add(-h))) / (2 * h) for i in range(4)])
    np.testing.assert_allclose(g, fd, rtol=1e-6)


@pytest.mark.parametrize("arm", [TwoLinkArm(), TwoLinkArm(0.7, 1.3, 1.3, 0.7)])
def test_matching_exact_for_reference_model(arm):
    G, B, T = plant_truth(arm, A, C)
    A_m = arm_reference_model(T, [-3.0, -3.0, -2.0, -4.0])
    K, residual = matching_gain(A, C, G, B, A_m)
    assert residual < 1e-9
    np.testing.assert_allclose(A + G @ C + B @ K, A_m, atol=1e-9)
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(A_m).real), [-4, -3, -3, -2], atol=1e-5)


def test_matching_residual_reports_unreachable_rows():
    G, B, T = plant_truth(TwoLinkArm(), A, C)
    A_m = -np.eye(4)  # changes rows B cannot reach
    _, residual = matching_gain(A, C, G, B, A_m)
    assert residual > 1.0


@pytest.mark.parametrize("n,m,unique", [(6, 3, True), (4, 2, True), (5, 2, False)])
def test_to_observer_form_round_trip(n, m, unique):
    design, plant = random_linear_design(n, m, seed=1)
    rng = np.random.default_rng(2)
    T = rng.standard_normal((n, n)) + 3 * np.eye(n)
    Ti = np.linalg.inv(T)
    Ap = Ti @ np.asarray(design.A + plant.G @ design.C) @ T
    Bp, Cp = Ti @ np.asarray(plant.B), np.asarray(design.C) @ T
    G, B, _ = to_observer_form(Ap, Bp, Cp, design.A, design.C)
    for s in (0.5, 1.0 + 1.0j, -2.0 + 0.5j):
        tf = lambda G, B: design.C @ np.linalg.solve(s * np.eye(n) - design.A - G @ design.C, B)  # noqa: E731
        np.testing.assert_allclose(tf(G, B), tf(plant.G, plant.B), rtol=1e-9, atol=1e-12)
    if unique:  # equal blocks: form (2) is unique, so the truth is recovered
        np.testing.assert_allclose(G, plant.G, atol=1e-9)
        np.testing.assert_allclose(B, plant.B, atol=1e-9)


def test_lyapunov_and_spr_pair():
    A_m = paper_scenario().design.A_m
    Q = jnp.diag(jnp.array([1.0, 2.0, 0.5, 3.0]))
    P = solve_lyapunov(A_m, Q)
    np.testing.assert_allclose(P, scipy.linalg.solve_continuous_lyapunov(np.asarray(A_m).T, -np.asarray(Q)), rtol=1e-10)
    P, D, mu_sup = spr_pair(A_m, C, Q)
    np.testing.assert_allclose(P @ D, C.T, atol=1e-12)  # (16), second half
    for mu in (0.5 * mu_sup, 0.99 * mu_sup):  # (16): -Q + 2 mu P = -L L^T must be negative semidefinite
        assert np.max(np.linalg.eigvalsh(np.asarray(-Q + 2 * mu * P))) <= 1e-12
    assert np.max(np.linalg.eigvalsh(np.asarray(-Q + 2 * 1.01 * mu_sup * P))) > 0


def test_faddeev_leverrier_adjugate():
    M = jnp.asarray(np.random.default_rng(0).standard_normal((4, 4)))
    a, N = faddeev_leverrier(M)
    np.testing.assert_allclose(a, np.poly(np.asarray(M))[1:], rtol=1e-10)
    s = 0.7 + 1.3j
    adj = sum(N[k] * s ** (3 - k) for k in range(4))
    np.testing.assert_allclose(
        adj, np.linalg.inv(s * np.eye(4) - M) * np.polyval(np.poly(np.asarray(M)), s), rtol=1e-10
    )


def test_nominal_initialisation_matches_arm():
    from jaxadapt import nominal_initialisation

    arm = TwoLinkArm(0.8, 1.1, 1.2, 0.9)
    G, B, T = plant_truth(arm, A, C)
    A_m = arm_reference_model(T, [-3.0, -3.0, -3.0, -3.0])
    B0, G0, K0 = nominal_initialisation(arm, A, C, A_m)
    np.testing.assert_allclose(A + G0 @ C + B0 @ K0, A_m, atol=1e-9)
    np.testing.assert_allclose(B0, B, atol=1e-12)
