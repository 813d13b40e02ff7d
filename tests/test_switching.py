"""The switching rules of (32) as Modules, and the "off" rule (no sigma-modification)."""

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
