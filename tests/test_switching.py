"""The switching rules of (32) as Modules, and the "off" rule (no sigma-modification)."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import dense_of, paper_scenario, random_state
from reference import flatten

from jaxadapt import from_dict, make_loop
from jaxadapt.switching import SWITCH_RULES, SWITCHES, Continuous, Hard, Off


def test_rules_are_registered_by_name():
    assert SWITCHES == ("hard", "continuous", "off")
    assert [SWITCH_RULES[n] for n in SWITCHES] == [Hard, Continuous, Off]


@pytest.mark.parametrize(
    "k_norm,hard,continuous",
    [(50.0, 0.0, 0.0), (100.0, 1.0, 0.0), (150.0, 1.0, 0.5), (250.0, 1.0, 1.0)],
)
def test_rule_values(k_norm, hard, continuous):
    k, K0 = jnp.asarray(k_norm), jnp.asarray(100.0)
    assert float(Hard()(k, K0)) == hard
    assert float(Continuous()(k, K0)) == continuous
    assert float(Off()(k, K0)) == 0.0


def test_hard_switch_has_no_K0_derivative_but_continuous_does():
    """method.md: the hard switch's derivative w.r.t. K0 is zero almost everywhere. K0
    enters the closed loop only through the switch, so the whole vector field's K0
    derivative is zero, and with it that of any rollout (hence tuning uses "continuous")."""
    sc = paper_scenario()

    def field_dK0(switch, state):
        def f(K0):
            design = dataclasses.replace(eqx.tree_at(lambda d: d.K0, sc.design, K0), switch=switch)
            return make_loop(sc.plant, design).vector_field(0.0, state)

        return jax.jacfwd(f)(jnp.asarray(150.0))  # d/dK0 of every state derivative

    loop = make_loop(sc.plant, sc.design)
    for i in range(3):
        state = random_state(loop, jax.random.PRNGKey(i))
        # ||k|| on the continuous ramp [K0, 2 K0]: both rules have sigma switched on
        K = state.regulator.K * 225.0 / jnp.linalg.norm(state.regulator.K)
        state = state._replace(regulator=state.regulator._replace(K=K))
        hard, cont = field_dK0("hard", state), field_dK0("continuous", state)
        assert all(np.all(leaf == 0.0) for leaf in jax.tree_util.tree_leaves(hard))
        # continuous: only K' moves (sigma K is the one K0 term), every entry of it
        assert np.all(cont.regulator.K != 0.0) and np.max(np.abs(cont.regulator.K)) > 1e-6
        others = cont._replace(regulator=cont.regulator._replace(K=jnp.zeros_like(K)))
        assert all(np.all(leaf == 0.0) for leaf in jax.tree_util.tree_leaves(others))


def test_off_drops_sigma_and_keeps_the_gradient_law():
    sc = from_dict({"controller": {"switch": "off", "K0": 1.0, "sigma0": 5.0}})
    reg = make_loop(sc.plant, sc.design).regulator
    K = jnp.full((2, 4), 10.0)  # ||k|| far above K0: any other rule would switch sigma fully on
    y = jnp.array([0.3, -0.2])
    assert float(reg.sigma(K, y)) == 0.0
    hard = from_dict({"controller": {"switch": "hard", "K0": 1.0, "sigma0": 5.0}})
    assert float(make_loop(hard.plant, hard.design).regulator.sigma(K, y)) > 1.0


def test_off_vector_field_matches_dense_transcription():
    sc = paper_scenario()
    d = type(sc.design)(
        **{
            **{f: getattr(sc.design, f) for f in sc.design.__dataclass_fields__},
            "switch": "off",
            "K0": jnp.asarray(0.5),
        }
    )
    loop = make_loop(sc.plant, d)
    for i in range(3):
        state = random_state(loop, jax.random.PRNGKey(i))
        ours = flatten(loop.vector_field(0.0, state))
        ref = dense_of(loop, d).rhs(0.0, flatten(state))
        np.testing.assert_allclose(ours, ref, rtol=1e-12, atol=1e-12 * np.max(np.abs(ref)))


def test_unknown_switch_names_the_field():
    from jaxadapt.scenario import ScenarioError

    with pytest.raises(ScenarioError, match=r"\[controller\] switch: must be one of \['hard', 'continuous', 'off'\]"):
        from_dict({"controller": {"switch": "soft"}})
