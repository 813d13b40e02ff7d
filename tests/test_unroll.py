"""The unrolled batch-last form (jaxadapt.unroll) computes what the plain code computes."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SolvedArm, paper_scenario, random_linear_design

from jaxadapt import Design, Integrator, initial_state, make_loop, simulate
from jaxadapt.engine import simulate_batch
from jaxadapt.sweep.samplers import Sampler, draw_batch
from jaxadapt.unroll import Unrolled, batch_last, batch_last_vjp, batched_lapack_calls

pytestmark = pytest.mark.usefixtures("cacheable_programs")  # conftest.py


def with_realisation(design: Design, realisation: str) -> Design:
    fields = {f: getattr(design, f) for f in design.__dataclass_fields__}
    return Design(**{**fields, "realisation": realisation})


def random_like(tree, key, scale=0.5):
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    keys = jax.random.split(key, len(leaves))
    return jax.tree_util.tree_unflatten(treedef, [scale * jax.random.normal(k, x.shape) for k, x in zip(keys, leaves)])


def arm_batch(n, realisation="reduced", box=np.pi / 3, seed=0):
    """n perturbed arms (+-30 %) around fig5, q(0) in a box; the design is concrete."""
    sc = paper_scenario("fig5")
    design = with_realisation(sc.design, realisation)
    sample = draw_batch(
        Sampler(q0_low=jnp.full(2, -box), q0_high=jnp.full(2, box), perturb=0.3), sc, seed, np.arange(n)
    )
    template = make_loop(sc.plant, design)
    state0 = jax.vmap(lambda init: initial_state(template, init))(sample.initial)
    return template, sample.plant, state0


def relative_error(a, b):
    num = max(
        float(jnp.max(jnp.abs(x - y))) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b))
    )
    den = max(float(jnp.max(jnp.abs(x))) for x in jax.tree_util.tree_leaves(a))
    return num / den


def batched_fields(template, plants, states):
    """(plain vmap, unrolled vmap) of the vector field over batched plants and states."""

    def field(wrap):
        def one(plant, state):
            loop = eqx.tree_at(lambda lp: lp.plant, template, plant)
            return wrap(loop.vector_field)(0.3, state, None)

        return jax.jit(jax.vmap(one))

    return field(lambda f: f)(plants, states), field(Unrolled)(plants, states)


@pytest.mark.parametrize("realisation", ["full", "reduced"])
def test_unrolled_arm_field_equals_plain(realisation):
    template, plants, state0 = arm_batch(16, realisation)
    states = random_like(state0, jax.random.PRNGKey(1))
    plain, fast = batched_fields(template, plants, states)
    assert relative_error(plain, fast) < 1e-12


@pytest.mark.parametrize("n,m,realisation", [(6, 3, "reduced")])
def test_unrolled_linear_field_equals_plain(n, m, realisation):
    design, plant = random_linear_design(n, m, seed=n + m, realisation=realisation)
    template = make_loop(plant, design)
    state0 = template.init(jnp.zeros(n), jnp.zeros(n), jnp.zeros((n, m)), jnp.zeros((n, m)), jnp.zeros((m, n)))
    states = jax.vmap(lambda k: random_like(state0, k))(jax.random.split(jax.random.PRNGKey(2), 12))
    plants = jax.vmap(lambda k: eqx.tree_at(lambda p: p.B, plant, plant.B + 0.1 * jax.random.normal(k, plant.B.shape)))(
        jax.random.split(jax.random.PRNGKey(3), 12)
    )
    plain, fast = batched_fields(template, plants, states)
    assert relative_error(plain, fast) < 1e-12


def test_unrolled_field_with_traced_design():
    """Design constants that are traced (built inside jit, or differentiated) stay correct."""
    template, plants, state0 = arm_batch(8, "reduced")
    states = random_like(state0, jax.random.PRNGKey(4))

    @jax.jit
    def both(A_m, plants, states):
        loop = eqx.tree_at(lambda lp: lp.regulator.A_m, template, A_m)

        def one(wrap, plant, state):
            return wrap(eqx.tree_at(lambda lp: lp.plant, loop, plant).vector_field)(0.0, state, None)

        return jax.vmap(lambda p, s: one(lambda f: f, p, s))(plants, states), jax.vmap(
            lambda p, s: one(Unrolled, p, s)
        )(plants, states)

    plain, fast = both(template.regulator.A_m, plants, states)
    assert relative_error(plain, fast) < 1e-12


def test_batch_last_layout_and_unbatched_arguments():
    def f(M, x, c):
        return {"y": M @ x * c, "s": jnp.sin(x).sum()}

    M = jax.random.normal(jax.random.PRNGKey(0), (3, 3))
    x = jax.random.normal(jax.random.PRNGKey(1), (3, 5))  # batch last
    out = jax.jit(lambda M, x: batch_last(f, (False, True, False), 5)(M, x, 2.0))(M, x)
    ref = jax.vmap(f, in_axes=(None, 1, None), out_axes=-1)(M, x, 2.0)
    np.testing.assert_allclose(out["y"], ref["y"], rtol=1e-13)
    np.testing.assert_allclose(out["s"], ref["s"], rtol=1e-13)


def _trig_of_sums(fn, x) -> int:
    """sin and cos equations of `fn`'s jaxpr whose argument is an add or sub."""
    eqns = jax.make_jaxpr(fn)(x).jaxpr.eqns
    sums = {e.outvars[0] for e in eqns if e.primitive.name in ("add", "sub")}
    return sum(e.primitive.name in ("sin", "cos") and e.invars[0] in sums for e in eqns)


def test_angle_sums_by_the_identity():
    """A sine or cosine of a sum or difference of two angles whose own sines or cosines
    are taken too comes from the angle-sum identity (no libm call of its own), to
    rounding; alone, or of a sum of such a sum, it stays a call."""

    def f(x):
        a, b = x[0], x[1]
        return jnp.stack([jnp.sin(a + b), jnp.cos(a - b), jnp.sin(b - a), jnp.cos(b + a), jnp.sin(a), jnp.cos(b)])

    def lone(x):  # no sine or cosine of its terms: nothing to gain
        return jnp.sin(x[0] + x[1]) * x[2]

    def nested(x):  # s + c: the sine of both terms is taken, but s = a + b is a rewritten sum itself
        a, b, c = x[0], x[1], x[2]
        s = a + b
        return jnp.stack([jnp.sin(s), jnp.sin(a), jnp.cos(b), jnp.cos(s + c), jnp.sin(c)])

    x = jax.random.uniform(jax.random.PRNGKey(5), (3, 64), minval=-20.0, maxval=20.0)
    for fn, calls_left in ((f, 0), (lone, 1), (nested, 1)):
        fast = batch_last(fn, (True,), 64)
        np.testing.assert_allclose(jax.jit(fast)(x), jax.vmap(fn, in_axes=1, out_axes=-1)(x), rtol=0, atol=1e-14)
        assert _trig_of_sums(fast, x) == calls_left, fn.__name__
        assert _trig_of_sums(fn, x[:, 0]) == {"f": 4, "lone": 1, "nested": 2}[fn.__name__]


@pytest.mark.parametrize(
    "f",
    [
        lambda M, x: jax.lax.while_loop(lambda v: jnp.sum(jnp.abs(v)) < 100.0, lambda v: 2 * v + 1, x),
        lambda M, x: jax.lax.cond(x[0] > 0, lambda v: M @ v, jnp.sin, x[:2]),
        lambda M, x: jnp.linalg.solve(jnp.array([[2 + x[0] ** 2, x[1]], [x[1], 3 + x[2] ** 2]]), x[:2]),
        lambda M, x: x[jnp.argmax(x)] * M[0, jnp.argmin(x) % 2] + jnp.sort(x),
        lambda M, x: jnp.linalg.inv(M) @ x[:2] + jnp.linalg.det(M + 1),  # shared operands only
    ],
    ids=["while", "cond", "solve", "gather", "shared"],
)
def test_primitives_without_a_rule_run_vmapped(f):
    """Control flow, gathers and linear algebra have no unrolled rule: they run as
    themselves, vmapped over the lanes, and give what the plain vmap gives."""
    M = jnp.array([[1.5, 0.2], [0.3, 2.0]])
    x = jax.random.normal(jax.random.PRNGKey(0), (3, 8))  # batch last
    out = jax.jit(lambda M, x: batch_last(f, (False, True), 8)(M, x))(M, x)
    ref = jax.vmap(f, in_axes=(None, 1), out_axes=-1)(M, x)
    np.testing.assert_allclose(out, ref, rtol=1e-13, atol=1e-15)


def test_primitives_without_a_rule_have_the_plain_gradient():
    """Reverse mode through the unrolled VJP (`batch_last_vjp`) of a linear solve and a
    `cond`, which have no unrolled rule, gives the plain vmapped gradient."""

    def f(M, x):
        v = jnp.linalg.solve(jnp.array([[2 + x[0] ** 2, x[1]], [x[1], 3 + x[2] ** 2]]) + M, x[:2])
        return jax.lax.cond(v[0] > 0, jnp.sin, jnp.square, v)

    M = jnp.array([[0.5, 0.2], [0.1, 0.3]])
    x = jax.random.normal(jax.random.PRNGKey(0), (3, 8))

    def loss(batched):
        return lambda M, x: jnp.sum(jnp.cos(batched(M, x)))

    fast = jax.jit(jax.grad(loss(batch_last_vjp(f, (False, True), 8)), argnums=(0, 1)))(M, x)
    plain = jax.jit(jax.grad(loss(jax.vmap(f, in_axes=(None, 1), out_axes=-1)), argnums=(0, 1)))(M, x)
    for a, b in zip(fast, plain):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-14)


def test_engine_runs_a_plant_with_a_linear_solve():
    """A plant whose vector field holds a primitive without an unrolled rule runs on
    the batch engine, and gives the plain path's rollouts, falls included."""
    template, plants, state0 = arm_batch(12, "reduced", box=1.3)
    solved = SolvedArm(L1=plants.L1, L2=plants.L2, M1=plants.M1, M2=plants.M2, g=plants.g)
    template = eqx.tree_at(lambda lp: lp.plant, template, SolvedArm())
    integrator = Integrator(solver="rk4", dt=0.01, y_max=1.0)
    final, status, steps = _rollouts(template, solved, state0, integrator, 2.0)
    assert 0 < int(jnp.sum(status == 1)) < 12
    engine = jax.jit(
        lambda p, s: simulate_batch(
            eqx.tree_at(lambda lp: lp.plant, template, p), s, 2.0, integrator, loop_axes=_plant_axes(template), lanes=8
        )
    )
    # its LAPACK calls take one matrix at a time: a batch of them can hang XLA's CPU
    # client when the program runs on several devices at once (jaxadapt.unroll.batched_lapack_calls)
    lowered = engine.lower(solved, state0)
    assert "custom_call @lapack_dgetrf" in lowered.as_text() and batched_lapack_calls(lowered) == []
    out = engine(solved, state0)
    np.testing.assert_array_equal(out.status, status)
    np.testing.assert_array_equal(out.num_steps, steps)
    assert relative_error(final, out.final) < 1e-12


def test_integrator_rejects_unknown_batching():
    with pytest.raises(ValueError, match="batching"):
        Integrator(batching="loop")


def _rollouts(template, plants, state0, integrator, t1):
    ts = jnp.array([0.0, t1])

    def one(plant, state):
        r = simulate(eqx.tree_at(lambda lp: lp.plant, template, plant), state, ts, integrator)
        return r.final, r.status, r.num_steps

    return jax.jit(jax.vmap(one))(plants, state0)


ADAPTIVE = {"solver": "tsit5", "rtol": 1e-8, "atol": 1e-10}


@pytest.fixture(scope="module")
def adaptive_reference():
    """8 arms over 1 s with jax.vmap(simulate), the plain path."""
    template, plants, state0 = arm_batch(8, "reduced")
    return template, plants, state0, _rollouts(template, plants, state0, Integrator(**ADAPTIVE), 1.0)


def test_vmap_simulate_unrolled_equals_vmap(adaptive_reference):
    template, plants, state0, plain = adaptive_reference
    fast = _rollouts(template, plants, state0, Integrator(batching="unrolled", **ADAPTIVE), 1.0)
    assert relative_error(plain[0], fast[0]) < 1e-12
    np.testing.assert_array_equal(plain[1], fast[1])
    np.testing.assert_array_equal(plain[2], fast[2])


def test_tangents_of_unrolled_are_plain():
    """Forward and reverse mode through the unrolled form give the plain derivatives."""
    template, plants, state0 = arm_batch(6, "reduced")
    states = random_like(state0, jax.random.PRNGKey(5))

    def loss(gamma_k, wrap):
        loop = eqx.tree_at(lambda lp: lp.regulator.gamma, template, gamma_k)
        one = lambda p, s: wrap(eqx.tree_at(lambda lp: lp.plant, loop, p).vector_field)(0.0, s, None)  # noqa: E731
        out = jax.vmap(one)(plants, states)
        return sum(jnp.sum(jnp.sin(x)) for x in jax.tree_util.tree_leaves(out))

    for diff in (jax.grad, lambda f: lambda g: jax.jvp(f, (g,), (1.0,))[1]):
        plain = jax.jit(diff(lambda g: loss(g, lambda f: f)))(1.3)
        fast = jax.jit(diff(lambda g: loss(g, Unrolled)))(1.3)
        np.testing.assert_allclose(fast, plain, rtol=1e-11)


def test_simulate_batch_fixed_step_equals_vmap_simulate():
    """Same steps, same arithmetic: the batch-last RK4 reproduces diffrax's to rounding,
    including members stopped by the divergence test, with lanes < batch (refills)."""
    template, plants, state0 = arm_batch(12, "reduced", box=1.3)
    integrator = Integrator(solver="rk4", dt=0.01, y_max=1.0)  # some start or swing beyond 1 rad
    final, status, steps = _rollouts(template, plants, state0, integrator, 2.0)
    assert 0 < int(jnp.sum(status == 1)) < 12
    out = jax.jit(
        lambda p, s: simulate_batch(
            eqx.tree_at(lambda lp: lp.plant, template, p), s, 2.0, integrator, loop_axes=_plant_axes(template), lanes=5
        )
    )(plants, state0)
    np.testing.assert_array_equal(out.status, status)
    np.testing.assert_array_equal(out.num_steps, steps)
    assert relative_error(final, out.final) < 1e-12


def test_simulate_batch_adaptive_matches_vmap_simulate(adaptive_reference):
    template, plants, state0, (final, status, steps) = adaptive_reference
    out = jax.jit(
        lambda p, s: simulate_batch(
            eqx.tree_at(lambda lp: lp.plant, template, p),
            s,
            1.0,
            Integrator(**ADAPTIVE),
            loop_axes=_plant_axes(template),
            lanes=3,
        )
    )(plants, state0)
    np.testing.assert_array_equal(out.status, status)
    # diffrax's step-size rule, up to rounding in the error norm: the same steps within one
    assert int(jnp.max(jnp.abs(out.num_steps - steps))) <= 1
    assert relative_error(final, out.final) < 1e-7


def _plant_axes(template):
    none = jax.tree_util.tree_map(lambda _: None, template)
    return eqx.tree_at(
        lambda lp: lp.plant, none, jax.tree_util.tree_map(lambda _: 0, template.plant), is_leaf=lambda x: x is None
    )


def test_reduced_realisation_reproduces_full_over_a_rollout():
    sc = paper_scenario("fig5")
    integrator = Integrator(solver="tsit5", rtol=1e-10, atol=1e-12)
    ts = jnp.linspace(0.0, 5.0, 6)
    finals = {}
    for realisation in ("full", "reduced"):
        loop = make_loop(sc.plant, with_realisation(sc.design, realisation))
        r = jax.jit(lambda s0: simulate(loop, s0, ts, integrator))(initial_state(loop, sc.initial))
        assert int(r.status) == 0
        (x_hat, B_hat, G_hat, X), (K, Y) = r.states.observer, r.states.regulator
        X, Y = jax.vmap(loop.observer.filters.matrices)(X), jax.vmap(loop.regulator.filters.matrices)(Y)
        finals[realisation] = (r.states.plant, x_hat, B_hat, G_hat, K, X, Y)
    for full, reduced in zip(finals["full"], finals["reduced"]):
        scale = float(jnp.max(jnp.abs(full)))
        np.testing.assert_allclose(reduced, full, rtol=0, atol=1e-7 * max(scale, 1.0))
