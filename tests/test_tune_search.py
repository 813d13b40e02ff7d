"""Issue 11: the full-matrix leaves (G0_full, A_m_full: Hurwitz with a margin for every
raw value, the defaults reproduced, gradients against finite differences) and the
equal-budget baselines (random search, CMA-ES: no worse than the default, same seed
same result, exact budget accounting, resume, the command line)."""

import argparse
import json
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxadapt.design import matching_gain
from jaxadapt.scenario import load
from jaxadapt.tune import cli, search
from jaxadapt.tune.config import from_dict, load_problem
from jaxadapt.tune.hurwitz import EPS, full_observer_gain
from jaxadapt.tune.objective import make_batch
from jaxadapt.tune.params import filter_spec, tunable_from_scenario
from jaxadapt.tune.train import CheckpointError

ROOT = Path(__file__).resolve().parents[1]
BASE = ROOT / "jaxadapt" / "scenarios" / "fig5.toml"
OBSERVER, REFERENCE = [-3.0, -4.0, -5.0, -6.0], [-3.0, -3.0, -3.0, -3.0]
MARGIN = 0.5

# ---------------------------------------------------------------- the full-matrix leaves


@pytest.fixture(scope="module")
def base():
    return load(BASE)


@pytest.fixture(scope="module")
def full(base):
    return tunable_from_scenario(base, OBSERVER, REFERENCE, full=("G0_full", "A_m_full"), margin=MARGIN)


def _with_raw(tunable, g, a):
    return eqx.tree_at(lambda t: (t.G0_full.raw, t.A_m_full.raw), tunable, (g, a))


def _matrices(tunable, g, a):
    """G0, A_m and the four factors at raw leaves g, a."""
    t = _with_raw(tunable, g, a)
    return (t.G0(), t.A_m(), *t.G0_full.matrices(MARGIN), *t.A_m_full.matrices(MARGIN))


def _poly(M):
    return np.poly(np.asarray(M))


def test_full_leaves_are_hurwitz_with_the_margin_for_every_raw_value(full):
    """200 draws of raw leaves (numpy, fixed seed, two scales): A + G0 C and A_m have
    the characteristic polynomial det(sI - X1) det(sI - X2) of their factors, every
    eigenvalue has Re <= -(alpha + eps) (to 1e-9), the worst draw comes within 1e-2 of
    that bound (it is the margin, not a slack one), and A_m stays matchable."""
    rng = np.random.default_rng(0)
    frame = full.frame
    A, C = np.asarray(frame.A), np.asarray(frame.C)
    batched = jax.jit(jax.vmap(lambda g, a: _matrices(full, g, a)))
    worst = -np.inf
    for scale in (1.0, 3.0):
        g, a = scale * rng.standard_normal((2, 100, 2, 4))
        G0, A_m, X1, X2, Y1, Y2 = map(np.asarray, batched(g, a))
        for i in range(100):
            for M, F1, F2 in ((A + G0[i] @ C, X1[i], X2[i]), (A_m[i], Y1[i], Y2[i])):
                want = np.polymul(_poly(F1), _poly(F2))
                np.testing.assert_allclose(_poly(M), want, rtol=1e-11, atol=1e-11 * np.max(np.abs(want)))
                top = np.max(np.linalg.eigvals(M).real)
                assert top <= -(MARGIN + EPS) + 1e-9, top
                worst = max(worst, top)
            G, B = full.frame.G_nominal, full.frame.B_nominal
            assert float(matching_gain(A, C, G, B, A_m[i])[1]) < 1e-10 * np.max(np.abs(A_m[i]))
    assert worst > -(MARGIN + EPS) - 1e-2


def test_full_defaults_reproduce_the_base_design(base, full):
    """The base G0 is place_observer_poles(A, C, (-3, -4, -5, -6)), its A_m
    arm_reference_model(T, (-3, -3, -3, -3)): the diagonal factors reproduce both."""
    d, b = full.design(), base.design
    for name in ("G0", "A_m", "Q", "mu", "gamma_theta", "gamma_k", "sigma0", "K0"):
        want = np.asarray(getattr(b, name))
        np.testing.assert_allclose(getattr(d, name), want, rtol=1e-12, atol=1e-12 * np.max(np.abs(want)), err_msg=name)
    K = np.asarray(base.initial.K)
    np.testing.assert_allclose(full.initial_gain(), K, rtol=1e-12, atol=1e-12 * np.max(np.abs(K)))


def test_full_leaves_gradient_matches_central_differences(full):
    """A scalar of G0 and A_m, along a random direction of the raw leaves, to 1e-6 relative."""
    rng = np.random.default_rng(1)
    g0, a0 = full.G0_full.raw + 0.3 * rng.standard_normal((2, 4)), full.A_m_full.raw + 0.3 * rng.standard_normal((2, 4))
    R, S = jnp.asarray(rng.standard_normal((4, 2))), jnp.asarray(rng.standard_normal((4, 4)))

    def scalar(g, a):
        t = _with_raw(full, g, a)
        return jnp.sum(R * t.G0()) + jnp.sum(S * t.A_m())

    grads = jax.grad(scalar, argnums=(0, 1))(g0, a0)
    h = 1e-5
    for which in (0, 1):
        v = rng.standard_normal((2, 4))
        shift = [(h * v if k == which else 0.0) for k in (0, 1)]
        fd = (scalar(g0 + shift[0], a0 + shift[1]) - scalar(g0 - shift[0], a0 - shift[1])) / (2 * h)
        ad = float(jnp.sum(grads[which] * v))
        assert abs(ad) > 1e-3 and abs(ad - fd) <= 1e-6 * abs(fd), (which, ad, fd)


def test_full_observer_gain_needs_blocks_of_two():
    X = -jnp.eye(2)
    A3, C3 = np.zeros((3, 3)), np.array([[1.0, 0, 0], [0, 0, 1.0]])
    with pytest.raises(ValueError, match="blocks of size 2"):
        full_observer_gain(A3, C3, X, X)
    A = np.zeros((4, 4))  # a-states not driven by their b-states
    with pytest.raises(ValueError, match=r"A\[a, b\] = I"):
        full_observer_gain(A, np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]]), X, X)


def test_filter_spec_refuses_unbuilt_and_replaced_leaves(base, full):
    with pytest.raises(ValueError, match="were not built"):
        filter_spec(tunable_from_scenario(base, OBSERVER, REFERENCE), ["G0_full"])
    with pytest.raises(ValueError, match=r"\['observer_poles'\] are replaced"):
        filter_spec(full, ["observer_poles", "gamma_k"])


def test_margin_below_the_default_poles_is_required(base):
    with pytest.raises(
        ValueError, match=r"reference_poles: \[-3.0, -3.0, -3.0, -3.0\] must all lie below -hurwitz_margin = -3.5"
    ):
        tunable_from_scenario(base, OBSERVER, REFERENCE, full=("A_m_full",), margin=3.5)


def test_tune_file_trains_the_full_leaves():
    p = from_dict({"problem": {"base": str(BASE)}, "tunable": {"train": ["G0_full", "A_m_full", "gamma_k"]}})
    assert p.tunable.G0_full is not None and p.tunable.A_m_full is not None
    trained = jax.tree_util.tree_leaves(eqx.filter(p.tunable, p.spec))
    assert sum(x.size for x in trained) == 8 + 8 + 1
    assert p.config["search"]["population"] == 4 + int(np.floor(3 * np.log(17)))  # CMA-ES's default


# ---------------------------------------------------------------- the baselines

TINY = f"""
[problem]
base = "{BASE}"
[tunable]
train = ["G0_full", "A_m_full", "gamma_theta", "gamma_k"]
[batch]
size = {{size}}
seed = 5
resample = {{resample}}
q0_low = [-0.4, -0.4]
q0_high = [0.4, 0.4]
perturb = 0.2
spread_B_hat = 0.2
spread_G_hat = 0.2
spread_K = 0.0
[objective]
t1 = 1.0
save_dt = 0.05
[integrator]
dt = 0.025
batching = "vmap"
[optimizer]
method = "{{method}}"
iterations = 3
[search]
population = 3
rollouts = 60      # 3 steps of (3 + 1) x 4 rollouts, 12 left over
seed = 2
{{extra}}
[validate]
size = 4
chunk = 4
seed = 99
t1 = 1.5
switches = ["continuous"]
rtol = 1e-6
atol = 1e-8
check_training_solve = false  # test_tune.py checks it
"""
STEP = (3 + 1) * 4


def _tiny(folder: Path, method="cmaes", resample="false", extra="", size=4) -> Path:
    path = folder / f"{method}-{resample}.toml"
    path.write_text(TINY.format(method=method, resample=resample, extra=extra, size=size))
    return path


class _Count:
    """Counts the rollouts the search's evaluator really ran."""

    def __init__(self, mp):
        self.rollouts = 0
        call = search.Evaluator.__call__

        def counted(evaluator, x, batch):
            self.rollouts += batch.K_factor.shape[0]
            return call(evaluator, x, batch)

        mp.setattr(search.Evaluator, "__call__", counted)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """One run of each method on a fixed batch (resample = false), counted."""
    folder = tmp_path_factory.mktemp("search")
    out = {}
    for method in ("random", "cmaes"):
        problem = load_problem(_tiny(folder, method))
        with pytest.MonkeyPatch.context() as mp:
            count = _Count(mp)
            result = search.search(problem, folder / method, progress=False)
        out[method] = (problem, result, count.rollouts)
    return out


def _loss(problem, tunable, step=0):
    """The forward loss of `tunable` on the batch of step `step`, outside the search."""
    batch = make_batch(
        problem.sampler, problem.base, problem.config["batch"]["seed"], jnp.asarray(problem.batch_indices(step))
    )
    params, static = eqx.partition(tunable, problem.spec)
    loss, _ = search.forward_loss(
        params, static, batch, tuple(problem.ts.tolist()), problem.integrator, problem.objective
    )
    return float(loss)


@pytest.mark.parametrize("method", ["random", "cmaes"])
def test_baseline_is_no_worse_than_the_default_on_the_same_batch(runs, method):
    problem, result, _ = runs[method]
    default, tuned = _loss(problem, problem.tunable), _loss(problem, result.tunable)
    assert result.history[0]["previous_loss"] == pytest.approx(default, rel=1e-12)
    assert result.history[-1]["loss"] == pytest.approx(tuned, rel=1e-12)
    # the incumbent changes only for a candidate that is better on the step's batch
    assert tuned <= default
    for row in result.history:
        if row["replaced"]:
            assert row["loss"] < row["previous_loss"] and row["best_candidate_loss"] == pytest.approx(
                row["loss"], rel=1e-12
            )
        else:
            assert row["loss"] == row["previous_loss"] and row["best_candidate_loss"] >= row["previous_loss"]
    assert [r["loss"] for r in result.history] == sorted(r["loss"] for r in result.history)[::-1]


@pytest.mark.parametrize("method", ["random", "cmaes"])
def test_budget_accounting_is_exact(runs, method):
    _, result, counted = runs[method]
    b = result.budget
    assert b["steps"] == 60 // STEP == len(result.history) == 3
    assert counted == b["rollouts"] == 3 * STEP == result.history[-1]["rollouts"] <= b["rollouts_budget"]
    assert b["seconds"] == pytest.approx(sum(r["seconds"] for r in result.history)) and b["compile_seconds"] > 0
    assert b["dimension"] == 8 + 8 + 2 and b["method"] == method


def _same(a, b):
    drop = lambda r: {k: v for k, v in r.items() if k != "seconds"}  # noqa: E731
    assert [drop(r) for r in a.history] == [drop(r) for r in b.history]
    for x, y in zip(jax.tree_util.tree_leaves(a.tunable), jax.tree_util.tree_leaves(b.tunable)):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("method", ["random", "cmaes"])
def test_same_seed_gives_identical_results(runs, method, tmp_path):
    problem, result, _ = runs[method]
    np.random.seed(12345)  # numpy's global generator plays no part
    _same(search.search(problem, tmp_path, progress=False), result)


class _Killed(Exception):
    pass


@pytest.mark.parametrize("damage", ["intact", "truncated"])
def test_resume_continues_exactly(runs, tmp_path, damage, capsys):
    """Killed after two steps; a truncated latest checkpoint falls back to the previous
    one. Either way the resumed run ends where the uninterrupted one did."""
    problem, result, _ = runs["cmaes"]

    def kill(step, row):
        if step == 1:
            raise _Killed

    with pytest.raises(_Killed):
        search.search(problem, tmp_path, progress=False, callback=kill)
    with pytest.raises(CheckpointError, match="--resume"):
        search.search(problem, tmp_path, progress=False)
    if damage == "truncated":
        blob = (tmp_path / "search.pkl").read_bytes()
        (tmp_path / "search.pkl").write_bytes(blob[: len(blob) // 2])
    resumed = search.search(problem, tmp_path, resume=True, progress=False)
    assert resumed.resumed_from == (2 if damage == "intact" else 1)
    if damage == "truncated":
        assert "search.pkl: damaged" in capsys.readouterr().err
    _same(resumed, result)


def test_resume_refuses_the_checkpoint_of_the_other_method(runs, tmp_path):
    problem, _, _ = runs["cmaes"]
    (tmp_path / "checkpoint.npz").write_bytes(b"")
    with pytest.raises(CheckpointError, match="another \\[optimizer\\] method"):
        search.search(problem, tmp_path, resume=True, progress=False)


def test_seconds_budget_stops_at_the_first_step_past_it(tmp_path):
    """A wall-time budget, on batches of [search] batch_size = 4, not [batch] size = 8."""
    extra = 'budget = "seconds"\nseconds = 0.2\nbatch_size = 4'
    problem = load_problem(_tiny(tmp_path, "random", "true", extra, size=8))
    with pytest.MonkeyPatch.context() as mp:
        count = _Count(mp)
        result = search.search(problem, tmp_path / "run", progress=True)  # the bar's last step overruns
    b = result.budget
    assert b["budget"] == "seconds" and b["seconds"] >= 0.2
    assert b["seconds"] - result.history[-1]["seconds"] < 0.2  # no step started after the budget was spent
    assert count.rollouts == b["rollouts"] == len(result.history) * STEP and b["batch_size"] == 4


def test_cli_cmaes_writes_a_loadable_tuned_scenario(tmp_path):
    """`jaxadapt tune` with method = cmaes (fresh batches): history, tuned.toml that
    loads as a scenario with the incumbent's constants, validation with the budget."""
    path = _tiny(tmp_path, "cmaes", "true")
    assert cli.main(argparse.Namespace(file=str(path), out=str(tmp_path / "out"), resume=False)) == 0
    out = tmp_path / "out"
    for name in ("tuned.toml", "history.csv", "loss.png", "validation.json", "validation.md", "search.pkl"):
        assert (out / name).exists(), name
    tuned = load(out / "tuned.toml")
    report = json.loads((out / "validation.json").read_text())
    assert report["budget"]["method"] == "cmaes" and report["budget"]["rollouts"] == 3 * STEP
    assert set(report["rows"]) == {"default/continuous", "tuned/continuous"}
    G0 = np.array([[report["tuned_constants"][f"G0_{i}{j}"] for j in (1, 2)] for i in (1, 2, 3, 4)])
    np.testing.assert_allclose(np.asarray(tuned.design.G0), G0, rtol=1e-12)
    assert report["tuned_constants"]["observer_abscissa"] <= -MARGIN
    assert "Tuned by cmaes: 48 rollout evaluations" in (out / "validation.md").read_text()
