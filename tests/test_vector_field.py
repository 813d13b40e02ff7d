"""The structured vector field equals the literal dense formulas of method.md."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import dense_of, paper_scenario, random_linear_design, random_state, reduced_against_full
from reference import flatten

from jaxadapt import make_loop
from jaxadapt.design import certificate_margin, spr_pair

pytestmark = pytest.mark.usefixtures("cacheable_programs")  # conftest.py


def _compare(loop, design, key):
    state = random_state(loop, key)
    ours = flatten(loop.vector_field(0.0, state))
    ref = dense_of(loop, design).rhs(0.0, flatten(state))
    np.testing.assert_allclose(ours, ref, rtol=1e-12, atol=1e-12 * np.max(np.abs(ref)))


@pytest.mark.parametrize("switch", ["hard", "continuous"])
def test_arm_vector_field_matches_dense(switch):
    sc = paper_scenario()
    design = sc.design
    for K0 in (0.5, 2.0, 1e3):  # sigma fully on, ramping, off
        d = type(design)(
            **{**{f: getattr(design, f) for f in design.__dataclass_fields__}, "switch": switch, "K0": jnp.asarray(K0)}
        )
        loop = make_loop(sc.plant, d)
        for i in range(3):
            _compare(loop, d, jax.random.PRNGKey(10 * i + int(K0)))


@pytest.mark.parametrize("n,m", [(3, 1), (5, 2), (6, 3)])
@pytest.mark.parametrize("switch", ["hard", "continuous"])
def test_linear_vector_field_matches_dense(n, m, switch):
    design, plant = random_linear_design(n, m, seed=n * m, switch=switch)
    loop = make_loop(plant, design)
    for i in range(3):
        _compare(loop, design, jax.random.PRNGKey(i))


def test_certificate_margin_matches_dense():
    design, plant = random_linear_design(4, 2, seed=3, sigma0=0.7)
    loop = make_loop(plant, design)
    P, _, _ = spr_pair(design.A_m, design.C, design.Q)
    for i in range(3):
        state = random_state(loop, jax.random.PRNGKey(i))
        ours = certificate_margin(
            P, design.mu, design.C, design.sigma0, state.regulator.Y, state.observer.B_hat, state.regulator.K
        )
        ref = dense_of(loop, design).certificate_margin(flatten(state), np.asarray(P), float(design.mu))
        np.testing.assert_allclose(ours, ref, rtol=1e-11)


def test_reduced_filters_are_the_full_filters():
    """The Faddeev-LeVerrier realisation reproduces X_j(t) of the full filter bank."""
    red, full = reduced_against_full(paper_scenario().design.A_m, 4.0)
    # integrator accuracy at rtol 1e-12 over 4 s; a wrong coefficient gives O(1) errors
    np.testing.assert_allclose(red, full, rtol=1e-9, atol=1e-9)


def test_state_leaves_keep_the_flat_order():
    """Each component owns its part, and the leaves stay plant, x_hat, B_hat, G_hat,
    X, K, Y: the order the batch engine's golden rows and benchmarks/numpy_model.py
    rely on. The filters start at zero, as (8) and (15) require."""
    design, plant = random_linear_design(4, 2, seed=3)
    loop = make_loop(plant, design)
    s = random_state(loop, jax.random.PRNGKey(0))
    (o, r) = s.observer, s.regulator
    expected = [s.plant, o.x_hat, o.B_hat, o.G_hat, o.X, r.K, r.Y]
    assert all(a is b for a, b in zip(jax.tree_util.tree_leaves(s), expected, strict=True))
    assert jax.tree_util.tree_structure(loop.vector_field(0.0, s)) == jax.tree_util.tree_structure(s)
    s0 = loop.init(jnp.ones(4), jnp.ones(4), jnp.ones((4, 2)), jnp.ones((4, 2)), jnp.ones((2, 4)))
    shapes = [(4,), (4,), (4, 2), (4, 2), (4, 4, 4), (2, 4), (4, 4, 4)]
    assert [x.shape for x in jax.tree_util.tree_leaves(s0)] == shapes
    assert not jnp.any(s0.observer.X) and not jnp.any(s0.regulator.Y)
