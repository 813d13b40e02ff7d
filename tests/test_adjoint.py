"""Reverse mode through rollouts that the divergence event stops early (issue 8, item 4).

The saved states under `valid` differentiate correctly with diffrax's default
`RecursiveCheckpointAdjoint()` (central differences agree); the stop itself
(`t_final`, `final` of a stopped rollout) has no correct derivative, so `simulate`
refuses to pass one back (docs/tuning.md, "Reverse mode and terminating events";
benchmarks/adjoint_event_repro.py is the standalone diffrax-only version)."""

import dataclasses

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import cached_jit, paper_scenario

from jaxadapt import Integrator, initial_state, make_loop, simulate
from jaxadapt.integrate import OK, STOP_GRADIENT_MESSAGE

TS = jnp.linspace(0.0, 1.5, 31)
#: a small y_max so that the rollout from the larger q(0) falls mid-run (at about 0.6 s)
INTEGRATOR = Integrator(rtol=1e-10, atol=1e-12, max_steps=3000, y_max=0.6, state_max=1e4)
Q0 = jnp.array([[0.2, -0.2], [0.45, 0.45]])


SC = paper_scenario("fig5")  # loaded outside any trace


def _rollouts(gamma_theta, adjoint=diffrax.RecursiveCheckpointAdjoint()):
    sc = SC
    design = dataclasses.replace(eqx.tree_at(lambda d: d.gamma_theta, sc.design, gamma_theta), realisation="reduced")
    loop = make_loop(sc.plant, design)

    def one(q0):
        init = sc.initial._replace(plant=sc.initial.plant.at[:2].set(q0))
        saves = lambda t, s, args: {"y": loop.outputs(s)["y"], "K": s.regulator.K}  # noqa: E731
        return simulate(loop, initial_state(loop, init), TS, INTEGRATOR, saveat_fn=saves, adjoint=adjoint)

    return jax.vmap(one)(Q0)


def _masked_loss(r):
    """int |y|^2 over the valid saves, plus a final-gain term for the rollouts that ran through."""
    y2 = jnp.sum(r.states["y"] ** 2, -1)
    w = r.valid[:, 1:] & r.valid[:, :-1]
    track = jnp.sum(jnp.where(w, 0.5 * (y2[:, 1:] + y2[:, :-1]) * jnp.diff(TS), 0.0))
    final_gain = jnp.sum(jnp.where(r.status == OK, jnp.sum(r.final["K"] ** 2, axis=(-2, -1)), 0.0))
    return track + 1e-4 * final_gain


def _fall_penalty(r):
    """(T - t_final) of the rollouts that fell: a derivative through the stop time."""
    return jnp.sum(jnp.where(r.status == OK, 0.0, TS[-1] - r.t_final))


@pytest.fixture(scope="module")
def masked():
    """The masked loss plus `w` times the fall penalty, its gradient (default adjoint)
    and the rollouts, in one compiled program (compilation is what these tests spend).
    With w = 0 no cotangent reaches the stop; w = 1 must be refused. Traced in raise
    mode, as a user's program is."""
    loss = lambda g, w: (_masked_loss(r := _rollouts(g)) + w * _fall_penalty(r), r)  # noqa: E731
    value_and_grad = jax.jit(jax.value_and_grad(loss, has_aux=True))
    return lambda g, w=0.0: value_and_grad(g, jnp.asarray(w))


def test_batch_has_a_rollout_stopped_early(masked):
    r = masked(jnp.asarray(1.0))[0][1]
    assert np.asarray(r.status).tolist() == [0, 1]
    assert 0.2 < float(r.t_final[1]) < 1.4 and float(r.t_final[0]) == float(TS[-1])
    assert int(r.num_steps[1]) > 100  # more steps than the default schedule's checkpoints (77)


def test_default_adjoint_matches_central_differences_with_an_early_stop(masked):
    g0, h = jnp.asarray(1.0), 1e-5
    fd = (float(masked(g0 + h)[0][0]) - float(masked(g0 - h)[0][0])) / (2 * h)
    ad = float(masked(g0)[1])
    assert abs(ad) > 1e-4
    assert abs(ad - fd) <= 1e-6 * abs(fd), (ad, fd)


def test_gradient_through_the_stop_time_is_refused(masked):
    """A fall penalty (T - t_final) would get a zero derivative: it raises instead."""
    with pytest.raises(Exception, match="stopped early"):
        jax.block_until_ready(masked(jnp.asarray(1.0), 1.0))
    assert "docs/tuning.md" in STOP_GRADIENT_MESSAGE


def test_forward_mode_gives_nan_tangents_for_the_stop():
    r = cached_jit(lambda g: jax.jvp(lambda x: _rollouts(x, diffrax.ForwardMode()), (g,), (jnp.ones_like(g),)))(
        jnp.asarray(1.0)
    )[1]
    assert np.isnan(np.asarray(r.t_final[1])) and np.isfinite(np.asarray(r.t_final[0]))
    assert np.all(np.isnan(np.asarray(r.final["y"][1]))) and np.all(np.isfinite(np.asarray(r.final["y"][0])))
    assert np.all(np.isfinite(np.asarray(r.states["y"])))  # the saved states keep their tangents
