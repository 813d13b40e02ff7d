"""Bad input gets an error naming the field; a blow-up is a status, not an exception.
(The command line's handling of bad input is tests/test_cli_errors.py.)"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import paper_scenario
from hypothesis import given
from hypothesis import strategies as st

from jaxadapt import Integrator, initial_state, make_loop, simulate
from jaxadapt.scenario import ScenarioError, from_dict, load

pytestmark = pytest.mark.usefixtures("cacheable_programs")  # conftest.py

BAD = [
    ({"plant": {"M1": -1.0}}, r"\[plant\] M1"),
    ({"plant": {"L2": 0.0}}, r"\[plant\] L2"),
    ({"plant": {"q0": [0.1, 0.2, 0.3]}}, r"\[plant\] q0"),
    ({"plant": {"q0": [float("nan"), 0.0]}}, r"\[plant\] q0.*finite"),
    ({"plant": {"kind": "pendulum"}}, r"\[plant\] kind"),
    ({"plant": {"kind": "linear", "B": [[1.0, 0], [0, 1], [0, 0], [0, 0]]}}, r"\[plant\] G.*required"),
    ({"plant": {"G": [[1.0]]}}, r"\[plant\] G.*not a key"),
    ({"plant": {"colour": "red"}}, r"\[plant\] colour.*unknown key"),
    ({"plotting": {}}, r"unknown section \[plotting\]"),
    ({"observer": {"A": [[0.0, 1.0], [1.0, 0.0]]}}, r"\[observer\] C"),
    ({"observer": {"G0": [[1.0, 0.0], [0.0, 0.0], [0.0, 1.0], [0.0, 0.0]]}}, r"\[observer\] G0.*Hurwitz"),
    ({"observer": {"poles": [-1.0, -2.0, 3.0, -4.0]}}, r"\[observer\] poles"),
    ({"observer": {"poles": [-1.0, -2.0, -3.0, -4.0], "G0": [[0.0] * 2] * 4}}, r"G0, poles"),
    ({"observer": {"B_hat_init": [[1.0, 2.0]]}}, r"\[observer\] B_hat_init.*shape"),
    ({"observer": {"x_hat_init": [0.0, float("inf"), 0.0, 0.0]}}, r"\[observer\] x_hat_init"),
    ({"controller": {"A_m": np.eye(4).tolist()}}, r"\[controller\] A_m.*Hurwitz"),
    ({"controller": {"K0": -5.0}}, r"\[controller\] K0"),
    ({"controller": {"switch": "soft"}}, r"\[controller\] switch"),
    ({"controller": {"Q": (-np.eye(4)).tolist()}}, r"\[controller\] Q"),
    ({"controller": {"mu": 100.0}}, r"\[controller\] mu"),
    ({"controller": {"sigma0": "big"}}, r"\[controller\] sigma0.*number"),
    ({"simulation": {"t1": 0.0}}, r"\[simulation\] t1"),
    ({"simulation": {"t1": -3.0}}, r"\[simulation\] t1"),
    ({"simulation": {"save_dt": 50.0}}, r"\[simulation\] save_dt"),
    ({"simulation": {"rtol": float("nan")}}, r"\[simulation\] rtol"),
    ({"simulation": {"solver": "rk4"}}, r"\[simulation\] dt"),
    ({"simulation": {"max_steps": 10.5}}, r"\[simulation\] max_steps"),
    ({"plant": {"q0": [45.0, -45.0]}}, r"\[plant\] q0: the initial \|y\| = 45 rad is beyond \[simulation\] y_max"),
    ({"simulation": {"state_max": 10.0}}, r"\[simulation\] state_max: 10 is below the initial state"),
    ({"random_init": {"spread_K": -0.1}}, r"\[random_init\] spread_K"),
    ({"random_init": {"seed": 1.5}}, r"\[random_init\] seed"),
]


@pytest.mark.parametrize("raw,match", BAD)
def test_bad_scenario_names_the_field(raw, match):
    with pytest.raises(ScenarioError, match=match):
        from_dict(raw)


def test_defaults_are_valid_and_documented_values():
    sc = from_dict({})
    assert sc.config["controller"]["K0"] == 300.0 and sc.config["controller"]["switch"] == "continuous"
    assert sc.config["simulation"]["t1"] == 20.0 and sc.config["simulation"]["save_dt"] == 0.01
    np.testing.assert_allclose(
        np.sort(np.linalg.eigvals(sc.design.A + sc.design.G0 @ sc.design.C).real), [-6, -5, -4, -3], atol=1e-8
    )


def test_linear_plant_scenario():
    A = [[0.0, 1.0], [-2.0, -3.0]]
    sc = from_dict(
        {
            "plant": {"kind": "linear", "G": [[0.5], [0.1]], "B": [[0.0], [1.0]], "x0": [1.0, 0.0]},
            "observer": {"A": A, "C": [[1.0, 0.0]], "poles": [-2.0, -3.0]},
            "controller": {"A_m": [[-1.0, 0.0], [0.0, -2.0]]},
            "simulation": {"t1": 2.0},
        }
    )
    assert sc.design.A.shape == (2, 2) and sc.initial.K.shape == (1, 2)


def test_blow_up_is_reported_as_diverged_with_finite_data():
    sc = paper_scenario("fig6_7")
    loop = make_loop(sc.plant, sc.design)
    init = sc.initial._replace(K=jnp.zeros_like(sc.initial.K))  # no stabilising gain: the arm falls
    r = simulate(loop, initial_state(loop, init), jnp.asarray(sc.ts), sc.integrator)
    assert int(r.status) == 1
    assert 0.0 < float(r.t_final) < 5.0  # stopped early, at the fall
    valid = np.asarray(r.valid)
    assert valid.sum() > 10 and not valid.all()
    for leaf in (r.states.plant, r.states.regulator.K, r.states.observer.x_hat):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert np.max(np.abs(np.asarray(r.final.plant[:2]))) >= np.pi  # the event fired on |q| > y_max


def test_nonfinite_state_is_diverged_not_nan():
    sc = paper_scenario("fig6_7")
    loop = make_loop(sc.plant, sc.design)
    # initial_state refuses a NaN estimate (bad input); a state that overflows is data
    state0 = initial_state(loop, sc.initial)
    state0 = eqx.tree_at(lambda s: s.observer.x_hat, state0, state0.observer.x_hat.at[0].set(jnp.nan))
    for integrator in (sc.integrator, Integrator(solver="rk4", dt=0.01)):
        r = simulate(loop, state0, jnp.asarray(sc.ts[:101]), integrator)
        assert int(r.status) == 1
        assert np.all(np.isfinite(np.asarray(r.states.regulator.K)))


def test_scenario_round_trips_through_toml(tmp_path):
    from jaxadapt.scenario import to_toml

    sc = load(paper_scenario.__globals__["scenario_path"]("fig3_4_random_init"))
    path = tmp_path / "again.toml"
    path.write_text(to_toml(sc.config))
    again = load(path)
    for a, b in zip(sc.initial, again.initial):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(sc.design.A_m, again.design.A_m)
    assert dataclasses.asdict(sc.integrator) == dataclasses.asdict(again.integrator)


def test_public_constructors_validate():
    from jaxadapt import Design, LinearPlant, TwoLinkArm

    with pytest.raises(ValueError, match="M2"):
        TwoLinkArm(M2=-0.5)
    with pytest.raises(ValueError, match="L1"):
        TwoLinkArm(L1=float("nan"))
    with pytest.raises(ValueError, match="LinearPlant.B"):
        LinearPlant(np.zeros((2, 2)), np.ones((1, 2)), np.zeros((2, 1)), np.zeros((3, 1)))
    d = paper_scenario().design
    fields = {f: getattr(d, f) for f in d.__dataclass_fields__}
    with pytest.raises(ValueError, match="A_m must be Hurwitz"):
        Design(**{**fields, "A_m": jnp.eye(4)})
    with pytest.raises(ValueError, match="Design.G0"):
        Design(**{**fields, "G0": jnp.zeros((4, 3))})


def test_public_functions_refuse_bad_values_by_name():
    """What the file loader refuses is refused by the Python constructors too, where
    the values are concrete (a tuning step builds its Design from traced constants)."""
    from jaxadapt import AdaptiveRegulator, ClosedLoop, Design, Status, ThreeLinkArm, TwoLinkArm

    sc = paper_scenario()
    d = sc.design
    fields = {f: getattr(d, f) for f in d.__dataclass_fields__}
    for change, match in [
        ({"A": d.A.at[0, 0].set(jnp.nan)}, "Design.A must be finite"),
        ({"Q": -jnp.eye(4)}, "Design.Q must be symmetric positive definite"),
        ({"Q": jnp.eye(4).at[0, 1].set(0.5)}, "Design.Q must be symmetric"),
        ({"mu": jnp.asarray(-1.0)}, "Design.mu must be positive"),
        ({"K0": jnp.asarray(0.0)}, "Design.K0 must be positive"),
        ({"gamma_theta": jnp.asarray(-1.0)}, "Design.gamma_theta must be non-negative"),
        ({"sigma0": jnp.asarray(jnp.inf)}, "Design.sigma0 must be finite"),
        ({"switch": "soft"}, "Design.switch must be one of"),
    ]:
        with pytest.raises(ValueError, match=match):
            Design(**{**fields, **change})
    with pytest.raises(ValueError, match=r"ThreeLinkArm has \(n, m\) = \(6, 3\), the observer \(4, 2\)"):
        make_loop(ThreeLinkArm(), d)
    loop = make_loop(TwoLinkArm(), d)
    with pytest.raises(ValueError, match=r"ClosedLoop: the regulator has \(n, m\) = \(6, 3\), the observer \(4, 2\)"):
        ClosedLoop(loop.plant, loop.observer, AdaptiveRegulator(-jnp.eye(6), jnp.eye(3, 6)))
    with pytest.raises(ValueError, match="TwoLinkArm.M1 must be real numbers"):
        TwoLinkArm(M1=1 + 1j)
    for kwargs, match in [
        ({"max_steps": 10.5}, "max_steps must be an integer"),
        ({"max_steps": True}, "max_steps must be an integer"),
        ({"checkpoint": "yes"}, "checkpoint must be True or False"),
        ({"rtol": 1.0}, "rtol is a relative tolerance and must be below 1"),
    ]:
        with pytest.raises(ValueError, match=match):
            Integrator(**kwargs)
    loop = make_loop(sc.plant, d)
    s0 = initial_state(loop, sc.initial)
    for ts, match in [
        (jnp.linspace(1.0, 0.0, 11), "ts must increase strictly"),
        (jnp.array([0.0, jnp.nan, 1.0]), "ts must be finite"),
        (jnp.zeros((2, 3)), "1-D"),
    ]:
        with pytest.raises(ValueError, match=match):
            simulate(loop, s0, ts, sc.integrator)
    with pytest.raises(TypeError, match="integrator must be a jaxadapt.Integrator"):
        simulate(loop, s0, jnp.linspace(0.0, 1.0, 3), None)
    with pytest.raises(TypeError, match="state0 must be a jaxadapt.ClosedLoopState, got tuple"):
        simulate(loop, tuple(sc.initial), jnp.linspace(0.0, 1.0, 3), sc.integrator)
    for name, change, match in [
        ("plant", jnp.zeros(3), r"init: plant_state must have shape \(4,\), got \(3,\)"),
        ("plant", jnp.array([0.1, jnp.nan, 0.0, 0.0]), "init: plant_state must be finite"),
        ("B_hat", jnp.full((4, 2), jnp.inf), "init: B_hat must be finite"),
    ]:
        with pytest.raises(ValueError, match=match):
            initial_state(loop, sc.initial._replace(**{name: change}))
    for bad in (7, -1, 1.5, "ok"):
        with pytest.raises(ValueError, match="is not a valid Status"):
            Status(bad)
    with pytest.raises(ValueError, match=r"init: B_hat must have shape \(4, 2\), got \(2, 4\)"):
        initial_state(loop, sc.initial._replace(B_hat=sc.initial.B_hat.T))
    # integer initial estimates are promoted, not a state truncated to integers
    ints = initial_state(
        loop, sc.initial._replace(x_hat=[0, 0, 0, 0], K=np.round(np.asarray(sc.initial.K)).astype(int))
    )
    assert all(jnp.issubdtype(x.dtype, jnp.floating) for x in jax.tree_util.tree_leaves(ints))
    assert ints.plant.dtype == s0.plant.dtype and np.array_equal(ints.plant, s0.plant)


def test_angles_of_a_scenario_may_be_written_with_pi():
    """[plant] q0 reads "pi/4" as sweep files do; an angle's rate (rad/s) does not."""
    a, b = from_dict({"plant": {"q0": ["pi/4", "-pi/4"]}}), from_dict({"plant": {"q0": [np.pi / 4, -np.pi / 4]}})
    assert np.array_equal(a.initial.plant, b.initial.plant)
    with pytest.raises(ScenarioError, match=r"\[plant\] q0: cannot read 'pi/x' as an angle"):
        from_dict({"plant": {"q0": ["pi/x", 0.0]}})
    with pytest.raises(ScenarioError, match=r"\[plant\] qdot0"):
        from_dict({"plant": {"qdot0": ["pi", 0.0]}})


def test_design_helpers_and_the_engine_refuse_what_they_cannot_use():
    from jaxadapt import Multisine, perturb_estimates, place_observer_poles
    from jaxadapt.engine import simulate_batch

    sc = paper_scenario()
    A, C = sc.design.A, sc.design.C
    G0 = place_observer_poles(A, C, [-3 + 1j, -3 - 1j, -5.0, -6.0])  # a conjugate pair in one block is placed
    np.testing.assert_allclose(
        np.sort_complex(np.linalg.eigvals(A + G0 @ C)), np.sort_complex([-3 + 1j, -3 - 1j, -6, -5]), atol=1e-9
    )
    for args, match in [
        ((A, C, [-3 + 1j, -4.0, -5.0, -6.0]), "conjugate pairs"),
        ((A, C, [np.nan, -4.0, -5.0, -6.0]), "poles must be finite"),
        ((jnp.zeros((4, 4)), C, [-3.0, -4.0, -5.0, -6.0]), "not observable"),
        ((jnp.zeros((3, 3)), C, [-3.0, -4.0, -5.0]), "A must be square and C have as many columns"),
    ]:
        with pytest.raises(ValueError, match=match):
            place_observer_poles(*args)
    with pytest.raises(ValueError, match=r"Multisine: amplitudes \(m, k\)"):
        Multisine(jnp.ones((2, 3)), jnp.ones(2), jnp.ones(3))
    with pytest.raises(ValueError, match="Multisine.phases must be finite"):
        Multisine(jnp.ones((2, 3)), jnp.ones(3), jnp.full(3, jnp.inf))
    with pytest.raises(ValueError, match="spread_K must be non-negative"):
        perturb_estimates(jax.random.PRNGKey(0), sc.initial, spread_K=-1.0)
    loop = make_loop(sc.plant, sc.design)
    batch = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), initial_state(loop, sc.initial))
    for kwargs, match in [
        ({"t1": -0.2}, "t1 must be finite and after t0"),
        ({"t1": float("nan")}, "t1 must be finite"),
        ({"t1": 1.0, "lanes": 0}, "lanes must be a positive integer"),
        ({"t1": 1.0, "count": -1}, r"count must be in \[0, 2\]"),
    ]:
        with pytest.raises(ValueError, match=match):
            simulate_batch(loop, batch, integrator=sc.integrator, loop_axes=None, **kwargs)
    with pytest.raises(ValueError, match="state0 must be a batch"):
        simulate_batch(loop, initial_state(loop, sc.initial), 1.0, sc.integrator, loop_axes=None)


def test_linear_plant_and_summarise_say_what_they_take():
    from jaxadapt import LinearPlant, Rollout, summarise

    with pytest.raises(ValueError, match="A and C must be matrices"):
        LinearPlant(1.0, 1.0, 1.0, 1.0)
    sc = paper_scenario()
    loop = make_loop(sc.plant, sc.design)
    ts = jnp.linspace(0.0, 1.0, 3)
    traced = Rollout(ts, {"y": jnp.zeros((3, 2))}, ts >= 0, None, ts[-1], jnp.asarray(0), jnp.asarray(1))
    with pytest.raises(TypeError, match="give a saveat_fn=trace_fn.* rollout to summarise_trace"):
        summarise(loop, sc.design, traced)


def test_an_overflowed_row_reads_unbounded_not_nan():
    """A state whose arithmetic overflowed gives NaN signals (float32, a long RK4 step):
    the row's magnitudes read +inf and its margin -inf (both engines fold through
    `metrics.finish`), a NaN margin stays NaN on its way there (it read 'held'), and
    summary.json's certificate_held counts only rollouts that ran to the horizon."""
    from jaxadapt.design import safe_sqrt
    from jaxadapt.metrics import Trace, accumulate, empty, finish
    from jaxadapt.sweep.report import unit_summary

    assert np.isnan(safe_sqrt(jnp.nan)) and safe_sqrt(0.0) == 0 and jax.grad(safe_sqrt)(0.0) == 0
    m, n = 2, 4
    trace = Trace(
        jnp.zeros(m), jnp.ones(m), jnp.zeros(m), 1.0, 0.5, jnp.zeros((n, m)), jnp.zeros((n, m)), jnp.zeros((m, n))
    )
    ts = jnp.array([0.0, 0.5])
    acc = accumulate(empty(trace), 0.0, trace, 1)
    nan = trace._replace(u=jnp.full(m, jnp.nan), y=jnp.array([jnp.nan, 1.0]), K_norm=jnp.nan, margin=jnp.nan)
    acc = accumulate(acc, 0.5, nan, 1)
    truth = (jnp.zeros((n, m)), jnp.zeros((n, m)))
    row = finish(acc, ts, nan._replace(B_hat=jnp.full((n, m), jnp.nan)), 1, 0.5, 3, truth)._asdict()
    for name in ("final_max_abs_y", "peak_abs_u", "int_y2", "int_u2", "max_norm_K", "final_B_error"):
        assert row[name] == jnp.inf, name
    assert row["min_certificate_margin"] == -jnp.inf and row["final_G_error"] == 0
    rows = {
        "status": np.array(["ok", "diverged", "ok"]),
        "settled": np.array([True, False, False]),
        "min_certificate_margin": np.array([0.1, 0.2, -0.1]),
        **{k: np.zeros(3) for k in ("settling_time", "peak_abs_u", "int_u2", "max_norm_K", "final_B_error")},
        "final_G_error": np.zeros(3),
        "num_steps": np.ones(3, int),
    }
    assert unit_summary(rows, np.ones(3, bool))["certificate_held"] == 1


def test_a_fixed_step_longer_than_the_save_interval_warns():
    sc = from_dict({"simulation": {"solver": "rk4", "dt": 0.2, "save_dt": 0.05, "t1": 1.0}})
    assert any("dt = 0.2 is longer than save_dt = 0.05" in w for w in sc.warnings)
    assert not from_dict({"simulation": {"solver": "rk4", "dt": 0.05, "save_dt": 0.05, "t1": 1.0}}).warnings


def test_observer_and_regulator_built_by_hand_need_hurwitz_filters():
    from jaxadapt import AdaptiveObserver, AdaptiveRegulator, FilterBank

    d = paper_scenario().design
    with pytest.raises(ValueError, match="must be Hurwitz"):
        AdaptiveObserver(jnp.eye(4), d.C, jnp.zeros_like(d.G0))  # A + 0 C = I
    with pytest.raises(ValueError, match="must be Hurwitz"):
        AdaptiveRegulator(jnp.eye(4), d.C)
    assert AdaptiveObserver(d.A, d.C, d.G0).A0.shape == (4, 4)
    for build, match in [
        (lambda: AdaptiveObserver(d.A, d.C, d.G0[:3]), r"AdaptiveObserver.G0 must have shape \(4, 2\), got \(3, 2\)"),
        (lambda: AdaptiveRegulator(d.A_m, d.C[:, :3]), r"AdaptiveRegulator.C must have shape \(m, 4\), got \(2, 3\)"),
        (lambda: FilterBank(jnp.ones((3, 2))), r"FilterBank.A must have shape \(n, n\), got \(3, 2\)"),
    ]:
        with pytest.raises(ValueError, match=match):  # before: jax's broadcasting error, or accepted
            build()
    with pytest.raises(ValueError, match="AdaptiveObserver.gamma must be non-negative"):
        AdaptiveObserver(d.A, d.C, d.G0, gamma=-1.0)
    for kwargs, match in [({"sigma0": -0.1}, "sigma0 must be non-negative"), ({"K0": 0.0}, "K0 must be positive")]:
        with pytest.raises(ValueError, match=f"AdaptiveRegulator.{match}"):
            AdaptiveRegulator(d.A_m, d.C, **kwargs)


def test_design_functions_refuse_bad_arguments_by_name():
    """The public design computations check shapes always and values where concrete;
    before, a wrong shape was jax's dot_general error and a non-Hurwitz A_m a NaN."""
    import jaxadapt as ja

    d = paper_scenario().design
    nan = jnp.full((4, 2), jnp.nan)
    for call, match in [
        (lambda: ja.spr_pair(-d.A_m, d.C, d.Q), "spr_pair: A_m must be Hurwitz, but has an eigenvalue with real"),
        (lambda: ja.spr_pair(d.A_m, d.C, -d.Q), "spr_pair: Q must be symmetric positive definite"),
        (lambda: ja.spr_pair(d.A_m, d.C.T, d.Q), r"spr_pair: C must have shape \(m, 4\), got \(4, 2\)"),
        (lambda: ja.matching_gain(d.A, d.C, nan, d.G0, d.A_m), "matching_gain: G must be finite"),
        (lambda: ja.matching_gain(d.A, d.C, d.G0, d.G0[:3], d.A_m), r"matching_gain: B must have shape \(4, 2\)"),
        (lambda: ja.arm_reference_model(jnp.eye(4), [3.0, -3, -3, -3]), "poles must have negative real parts"),
        (lambda: ja.arm_reference_model(jnp.eye(3), [-3.0] * 3), "arm_reference_model: an arm has an even number"),
        (lambda: ja.solve_lyapunov(jnp.eye(3), jnp.eye(2)), r"solve_lyapunov: Q must have shape \(3, 3\)"),
        (lambda: ja.faddeev_leverrier(jnp.ones((3, 2))), r"faddeev_leverrier: A must have shape \(n, n\)"),
        (lambda: ja.plant_truth(ja.TwoLinkArm(), d.A[:3, :3], d.C[:, :3]), r"TwoLinkArm has \(n, m\) = \(4, 2\)"),
        (lambda: ja.to_observer_form(d.A, nan, d.C, d.A, d.C), "to_observer_form: B_p must be finite"),
    ]:
        with pytest.raises(ValueError, match=match):
            call()
    # traced (as in a tuning step), the values are the caller's: no check, no error
    mu = jax.jit(lambda A_m: ja.spr_pair(A_m, d.C, d.Q)[2])
    assert jnp.isnan(mu(-d.A_m)) and mu(d.A_m) > 0


_SPECS = st.lists(st.lists(st.sampled_from("nmk"), min_size=1, max_size=3).map(" ".join), min_size=1, max_size=4)


@given(_SPECS, st.data())
def test_arguments_accepts_consistent_shapes_and_names_the_first_conflict(specs, data):
    """`jaxadapt.checks.arguments` against a direct statement of its rule: the first
    array whose shape, with those before it, gives a letter two sizes (or has
    another number of axes than its spec) is named; consistent shapes pass."""
    from jaxadapt.checks import arguments

    sizes = {d: data.draw(st.integers(1, 4)) for d in "nmk"}
    arrays = {}
    for i, spec in enumerate(specs):
        shape = [sizes[d] for d in spec.split()]
        if data.draw(st.booleans()):  # perturb one axis, or the number of axes
            j = data.draw(st.integers(0, len(shape)))
            shape = shape[:j] + [data.draw(st.integers(1, 5))] + shape[j + 1 :]
        arrays[f"x{i}"] = (np.zeros(shape), spec)
    bound, culprit = {}, None
    for name, (value, spec) in arrays.items():
        pairs = list(zip(spec.split(), value.shape))
        if (
            value.ndim != len(pairs)
            or any(bound.get(d, s) != s for d, s in pairs)
            or len(dict(pairs)) < len(set(pairs))
        ):
            culprit = name
            break
        bound.update(pairs)
    if culprit is None:
        arguments("f", finite=False, **arrays)
    else:
        with pytest.raises(ValueError, match=f"^f: {culprit} must have shape"):
            arguments("f", finite=False, **arrays)
