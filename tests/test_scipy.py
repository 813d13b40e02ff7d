"""diffrax trajectories agree with scipy's solve_ivp (DOP853) on the dense transcription."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import dense_of, paper_scenario, random_linear_design
from reference import flatten
from scipy.integrate import solve_ivp

from jaxadapt import Integrator, initial_state, make_loop, simulate
from jaxadapt.assemble import Initial

pytestmark = pytest.mark.usefixtures("cacheable_programs")  # conftest.py


def _compare(loop, design, state0, t1, integrator):
    ts = jnp.linspace(0.0, t1, 11)
    r = simulate(loop, state0, ts, integrator)
    assert int(r.status) == 0
    ours = np.stack([flatten(jax.tree_util.tree_map(lambda x: x[i], r.states)) for i in range(len(ts))])
    dense = dense_of(loop, design)
    sol = solve_ivp(
        dense.rhs, (0.0, t1), flatten(state0), method="DOP853", t_eval=np.asarray(ts), rtol=1e-12, atol=1e-12
    )
    assert sol.success
    ref = sol.y.T
    # relative error, guarded near zero crossings; states that stay zero are compared absolutely
    scale = np.maximum(np.abs(ref), 1e-3 * np.max(np.abs(ref), axis=0))
    scale[scale == 0] = 1.0
    assert np.max(np.abs(ours - ref) / scale) < 1e-6


@pytest.mark.parametrize("name", ["fig6_7", "fig8_9"])
def test_arm_rollout_matches_scipy(name):
    sc = paper_scenario(name)
    loop = make_loop(sc.plant, sc.design)
    _compare(loop, sc.design, initial_state(loop, sc.initial), 5.0, Integrator(rtol=1e-11, atol=1e-12))


def test_arm_rollout_with_sigma_active_matches_scipy():
    sc = paper_scenario("fig6_7")
    design = type(sc.design)(
        **{
            **{f: getattr(sc.design, f) for f in sc.design.__dataclass_fields__},
            "K0": jnp.asarray(150.0),
            "sigma0": jnp.asarray(0.5),
        }
    )
    loop = make_loop(sc.plant, design)
    _compare(loop, design, initial_state(loop, sc.initial), 3.0, Integrator(rtol=1e-11, atol=1e-12))


def test_linear_rollout_matches_scipy():
    design, plant = random_linear_design(3, 1, seed=4)
    loop = make_loop(plant, design)
    rng = np.random.default_rng(0)
    init = Initial(*(jnp.asarray(rng.standard_normal(s)) for s in ((3,), (3,), (3, 1), (3, 1), (1, 3))))
    _compare(loop, design, initial_state(loop, init), 3.0, Integrator(rtol=1e-11, atol=1e-12, y_max=1e3))
