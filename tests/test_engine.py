"""The batch engine (jaxadapt.engine) computes what the reference paths compute:
the sweep row of `jax.vmap(simulate)` + `summarise_trace`, and the plain VJP."""

import dataclasses
import tomllib
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import paper_scenario

from jaxadapt import Integrator, make_loop
from jaxadapt.engine import batch_vmap, plant_axes, simulate_batch
from jaxadapt.metrics import SETTLE_TOL, summary_reducer
from jaxadapt.sweep.runner import Runner
from jaxadapt.sweep.spec import from_spec_dict
from jaxadapt.unroll import batch_last_vjp

REPO = Path(__file__).resolve().parents[1]
SWEEPS = ("perturb30", "basin", "random_init")
ROWS = 200
HORIZON = 2.0  # shorter than the shipped 30 s: the rows, not the horizon, are the point
RTOL = 1e-8  # the shipped scenarios' rtol
#: numeric columns compared on rows where both engines agree the rollout is ok
NUMERIC = (
    "final_max_abs_y",
    "peak_abs_u",
    "int_y2",
    "int_u2",
    "max_norm_K",
    "min_certificate_margin",
    "final_B_error",
    "final_G_error",
)


def _short(name: str) -> dict:
    path = REPO / "sweeps" / f"{name}.toml"
    raw = tomllib.loads(path.read_text())
    raw["sweep"]["base"] = str((path.parent / raw["sweep"]["base"]).resolve())
    raw["sweep"]["trajectories"] = 0
    raw.setdefault("scenario", {}).setdefault("simulation", {})["t1"] = HORIZON
    return raw


@pytest.fixture(scope="module", params=SWEEPS)
def both_engines(request):
    """The first ROWS rows of a shipped sweep's first case, each controller, both engines."""
    spec = from_spec_dict(_short(request.param), REPO / "sweeps", name=request.param)
    case = spec.cases[0]
    rows = {}
    for engine in ("unrolled", "diffrax"):
        runner = Runner(dataclasses.replace(spec, engine=engine, lanes=50 if engine == "diffrax" else 64, chunk=ROWS))
        for controller in spec.controllers:
            rows[engine, controller] = runner.chunk(case, controller, np.arange(min(ROWS, case.n)))
    return spec, rows


def _borderline(ref: dict) -> np.ndarray:
    """Rows whose settled flag rests on a saved |y| within 1e-4 of the tolerance (the
    engines' solutions differ by about 100 rtol there), or whose final |y| does."""
    near = np.abs(ref["final_max_abs_y"] / SETTLE_TOL - 1) < 1e-4
    return near


def test_engines_agree_on_shipped_sweeps(both_engines):
    spec, rows = both_engines
    for controller in spec.controllers:
        fast, ref = rows["unrolled", controller], rows["diffrax", controller]
        np.testing.assert_array_equal(fast["index"], ref["index"])
        exempt = _borderline(ref)
        assert exempt.mean() <= 0.01
        for key in ("status", "settled", "B_hat_settled", "G_hat_settled", "K_settled"):
            same = (fast[key] == ref[key]) | exempt
            assert same.all(), f"{controller} {key}: rows {np.flatnonzero(~same)}"
        ok = (ref["status"] == 0) & ~exempt
        # same saved time, unless a saved |y| sits on the tolerance (then one save apart)
        dt = np.diff(np.asarray(spec.cases[0].scenario.ts))[0]
        settled = ok & ref["settled"]
        assert np.all(np.abs(fast["settling_time"][settled] - ref["settling_time"][settled]) <= dt + 1e-12)
        if settled.any():
            assert np.mean(fast["settling_time"][settled] == ref["settling_time"][settled]) >= 0.99
        for key in NUMERIC:
            a, b = fast[key][ok], ref[key][ok]
            # the two solutions agree to the integrator's tolerance: 1e3 rtol relative, with
            # an absolute floor at 1e3 rtol of the column's scale
            tol = 1e3 * RTOL * (np.abs(b) + np.max(np.abs(b)))
            assert np.all(np.abs(a - b) <= tol), f"{controller} {key}: {np.max(np.abs(a - b) / tol):.3g} x tol"
        # a fall ends the step in which |y| crosses y_max: the two stop times lie within
        # a step of each other (a few hundredths of a second here)
        fell = (ref["status"] == 1) & (fast["status"] == 1)
        assert np.all(np.abs(fast["t_final"][fell] - ref["t_final"][fell]) < 0.05)


def _arm_loops(n, box, seed=0):
    from jaxadapt.assemble import initial_state
    from jaxadapt.sweep.samplers import Sampler, draw_batch

    sc = paper_scenario("fig5")
    design = dataclasses.replace(sc.design, realisation="reduced")
    sample = draw_batch(
        Sampler(q0_low=jnp.full(2, -box), q0_high=jnp.full(2, box), perturb=0.3), sc, seed, np.arange(n)
    )
    template = make_loop(sc.plant, design)
    state0 = jax.vmap(lambda i: initial_state(template, i))(sample.initial)
    return sc, design, template, sample.plant, state0


def test_rows_do_not_depend_on_the_batch_or_padding():
    """The same rollouts in another order, with other padding, or with only some of
    them integrated give bitwise the same accumulators (per-rollout steps, lanes of
    one width). One queue of 24, so one compiled program."""
    sc, design, template, plants, state0 = _arm_loops(16, 1.3)
    ts = np.linspace(0.0, 1.0, 11)
    reducer = summary_reducer(design, ts)
    axes = plant_axes(template)
    integ = Integrator(rtol=1e-8, atol=1e-10, y_max=1.0)  # some start or swing beyond 1 rad

    @jax.jit
    def run(p, s, count):
        loop = eqx.tree_at(lambda lp: lp.plant, template, p)
        return simulate_batch(loop, s, 1.0, integ, loop_axes=axes, lanes=8, reducer=reducer, ts=ts, count=count)

    def queue(order):
        return jax.tree_util.tree_map(lambda x: x[np.asarray(order)], (plants, state0))

    whole = run(*queue(np.r_[0:16, 0:8]), 16)
    swapped = run(*queue(np.r_[8:16, 0:8, 8:16]), 16)  # another order, other padding
    alone = run(*queue(np.r_[0:8, 8:16, 0:8]), 8)  # rollouts 8..15 queued, never integrated
    back = np.argsort(np.r_[8:16, 0:8])
    for a, b in (
        (jax.tree_util.tree_map(lambda x: x[:16], whole), jax.tree_util.tree_map(lambda x: x[back], swapped)),
        (jax.tree_util.tree_map(lambda x: x[:8], whole), jax.tree_util.tree_map(lambda x: x[:8], alone)),
    ):
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            np.testing.assert_array_equal(x, y)
    # padding beyond `count` is never integrated
    assert np.all(np.asarray(whole.num_steps[16:]) == 0) and np.all(np.asarray(alone.num_steps[8:]) == 0)
    assert 0 < int(jnp.sum(whole.status[:16] == 1)) < 16  # some fall, some do not


def test_unrolled_vjp_is_the_plain_vjp():
    """Reverse mode through `batch_last_vjp` (both directions unrolled) equals the
    VJP of the plain vmapped vector field, for batched and shared (design) inputs."""
    sc, design, template, plants, state0 = _arm_loops(6, 0.8)
    key = jax.random.PRNGKey(2)
    state0 = jax.tree_util.tree_map(lambda x: x + 0.1 * jax.random.normal(key, x.shape), state0)

    def loss(gamma_k, G0, way):
        loop = make_loop(plants, eqx.tree_at(lambda d: (d.gamma_k, d.G0), design, (gamma_k, G0)))
        leaves, treedef = jax.tree_util.tree_flatten(loop)
        batched = {id(x) for x in jax.tree_util.tree_leaves(loop.plant)}
        flags = [id(x) in batched for x in leaves]

        def field(lv, y):
            return jax.tree_util.tree_unflatten(treedef, lv).vector_field(0.0, y, None)

        y = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, -1), state0)
        lv = [jnp.moveaxis(x, 0, -1) if f else x for x, f in zip(leaves, flags)]
        out = way(field, (flags, True), 6)(lv, y)
        return sum(jnp.sum(jnp.sin(x)) for x in jax.tree_util.tree_leaves(out))

    args = (design.gamma_k, design.G0)
    fast = jax.jit(jax.grad(lambda g, G: loss(g, G, batch_last_vjp), argnums=(0, 1)))(*args)
    plain = jax.jit(jax.grad(lambda g, G: loss(g, G, batch_vmap), argnums=(0, 1)))(*args)
    for a, b in zip(fast, plain):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12 * float(jnp.max(jnp.abs(b))))
        assert float(jnp.max(jnp.abs(b))) > 0


def test_rows_unchanged_by_the_plant_redesign(both_engines):
    """The engine's rows equal those computed before the plant-generic redesign
    (tests/data/make_golden_rows.py, at commit 21ffaac): integers and flags exactly,
    floats to rounding. (At XLA's default optimisation, outside the tests, they are
    bit-identical; the test processes compile at O0 (conftest.py), which rounds
    differently, by up to 1.2e-8 relative in the columns that end near zero; and CPUs
    with other vector units round differently again.) A fallen rollout's row is taken at
    its blow-up, which amplifies rounding (2.3e-6 relative in one final |y| on an AMD
    EPYC): those rows are compared to 1e-4."""
    spec, rows = both_engines
    with np.load(REPO / "tests" / "data" / "golden_rows.npz") as f:  # closed: an open NpzFile warns when collected
        golden = dict(f)
    for controller in spec.controllers:
        ours = rows["unrolled", controller]
        prefix = f"{spec.name}/{controller}/"
        keys = {k[len(prefix) :] for k in golden if k.startswith(prefix)}
        assert keys == set(ours), keys ^ set(ours)
        fell = golden[prefix + "status"] == 1
        for key in keys:
            want, got = golden[prefix + key], np.asarray(ours[key])
            if want.dtype.kind == "f":
                for rows_, rtol in ((~fell, 1e-6), (fell, 1e-4)):
                    np.testing.assert_allclose(
                        got[rows_], want[rows_], rtol=rtol, atol=1e-300, err_msg=f"{controller} {key}"
                    )
            else:
                np.testing.assert_array_equal(got, want, err_msg=f"{controller} {key}")
