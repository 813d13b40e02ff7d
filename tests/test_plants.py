"""Physics of the arm: energy conservation, and its linearisation in observer coordinates."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SolvedArm, energy_drift
from reference import arm_rhs

from jaxadapt import TwoLinkArm, plant_truth
from jaxadapt.scenario import PAPER_A, PAPER_C

pytestmark = pytest.mark.usefixtures("cacheable_programs")  # conftest.py

ARMS = [TwoLinkArm(), TwoLinkArm(0.7, 1.3, 1.3, 0.7), TwoLinkArm(1.2, 0.8, 0.9, 1.4, 9.7)]


@pytest.mark.parametrize("arm", ARMS)
def test_energy_conserved_without_torque(arm):
    drift, ys = energy_drift(arm, jnp.array([0.9, -1.7, 0.5, 1.1]), 10.0)
    assert drift < 1e-9
    # and the motion is far from trivial (the arm swings through large angles)
    assert jnp.ptp(ys[:, 0]) > 1.0


@pytest.mark.parametrize("arm", ARMS)
def test_vector_field_matches_reference_transcription(arm):
    p = tuple(float(getattr(arm, k)) for k in ("L1", "L2", "M1", "M2", "g"))
    rng = np.random.default_rng(0)
    for _ in range(5):
        x, tau = rng.standard_normal(4), rng.standard_normal(2)
        np.testing.assert_allclose(
            arm.vector_field(jnp.asarray(x), jnp.asarray(tau)), arm_rhs(p, x, tau), rtol=1e-12, atol=1e-12
        )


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


class _ShortField(TwoLinkArm):
    def vector_field(self, state, u):
        return state[:3]


class _WideOutput(TwoLinkArm):
    def output(self, state):
        return state


class _FailingField(TwoLinkArm):
    def vector_field(self, state, u):
        return state + jnp.ones(5)


@pytest.mark.parametrize(
    "plant,words",
    [
        (_ShortField(), "vector_field(state, u) gives shape(s) (3,), expected (4,)"),
        (_WideOutput(), "output(state) gives shape(s) (4,), expected (2,)"),
        (_FailingField(), "vector_field(state, u) fails for a state of shape (4,) and 2 inputs"),
    ],
)
def test_a_plant_of_the_wrong_shapes_is_named_at_load(plant, words):
    """A plant file's shape mistake is a scenario error naming the method, not a
    broadcasting error deep inside the engine's trace."""
    from jaxadapt.errors import ScenarioError
    from jaxadapt.scenario import _check_plant_shapes

    _check_plant_shapes(TwoLinkArm(), (4,), 2, "two_link_arm")  # the paper's arm passes
    with pytest.raises(ScenarioError, match=re.escape(f"[plant] kind 'x': {words}")):
        _check_plant_shapes(plant, (4,), 2, "x")


def test_a_vector_field_calling_lapack_is_known():
    """`vmap_calls_lapack` finds a `jnp.linalg` call in a plant's vmapped vector field
    (then the paths that batch it run one program at a time), and none in the
    shipped plants'."""
    from jaxadapt.assemble import vmap_calls_lapack
    from jaxadapt.plants import ThreeLinkArm

    assert vmap_calls_lapack(SolvedArm(), (4,), 2)
    assert not vmap_calls_lapack(TwoLinkArm(), (4,), 2)
    assert not vmap_calls_lapack(ThreeLinkArm(), (6,), 3)
