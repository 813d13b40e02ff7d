"""Tuning (issue 4): parametrisations, gradient against finite differences, the
certificate channel, optimiser steps, no recompilation, resume, the CLI.

Every gradient test shares the compiled programs of `loss_and_grad` (same problem statics)."""

import argparse
import csv
import dataclasses
import io
import json
import tomllib
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SolvedArm
from jax.dtypes import float0

from jaxadapt.design import certificate_margin, matching_gain, place_observer_poles, spr_pair
from jaxadapt.errors import TuneFileError
from jaxadapt.integrate import Integrator
from jaxadapt.scenario import load
from jaxadapt.tune import cli
from jaxadapt.tune.config import from_dict, load_problem
from jaxadapt.tune.objective import make_batch, split_blocks
from jaxadapt.tune.params import LEAVES, inverse_positive
from jaxadapt.tune.train import (
    CHECKPOINT,
    PREVIOUS,
    CheckpointError,
    _block_parts,
    _Damaged,
    _load_latest,
    _read_checkpoint,
    _save_checkpoint,
    apply_update,
    loss_and_grad,
    train,
)
from jaxadapt.unroll import batched_lapack_calls

ROOT = Path(__file__).resolve().parents[1]
BASE = ROOT / "jaxadapt" / "scenarios" / "fig5.toml"

SMALL = f"""
[problem]
base = "{BASE}"
[tunable]
train = {json.dumps(list(LEAVES))}
[batch]
size = 3
seed = 5
resample = false
q0_low = [-0.4, -0.4]
q0_high = [0.4, 0.4]
perturb = 0.2
spread_B_hat = 0.1
spread_G_hat = 0.1
spread_K = 0.03
[objective]
t1 = 1.5
save_dt = 0.05
certificate_weight = 0.01
[integrator]
batching = "vmap"   # the plain layout compiles in seconds; test_engine.py checks the unrolled VJP
[optimizer]
iterations = 3
learning_rate = 0.01
warmup = 0
schedule = "constant"
[validate]
size = 4
chunk = 4
seed = 99
t1 = 1.5
switches = ["continuous"]
rtol = 1e-6
atol = 1e-8
"""


@pytest.fixture(scope="module")
def tune_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("tune") / "small.toml"
    path.write_text(SMALL)
    return path


@pytest.fixture(scope="module")
def problem(tune_file):
    return load_problem(tune_file)


def _evaluate(problem, tunable, batch, objective=None):
    params, static = eqx.partition(tunable, problem.spec)
    loss, parts, grads = loss_and_grad(
        params, static, batch, tuple(problem.ts.tolist()), problem.integrator, objective or problem.objective
    )
    return float(loss), jax.device_get(parts), grads


def _off_default(problem):
    """Asymmetric constants (so that no eigenvalue of P is repeated) with the sigma
    term active: K0 = 150 < ||k(0)|| ~ 229 < 2 K0."""
    t = problem.tunable
    k = jax.random.split(jax.random.PRNGKey(3), 4)
    return eqx.tree_at(
        lambda t: (t.observer_poles, t.reference_poles, t.Q, t.K0, t.K_offset, t.mu),
        t,
        (
            t.observer_poles + 0.2 * jax.random.normal(k[0], (4,)),
            t.reference_poles + 0.3 * jax.random.normal(k[1], (4,)),
            t.Q + 0.3 * jnp.tril(jax.random.normal(k[2], (4, 4))),
            jnp.asarray(inverse_positive(150.0, 300.0)),
            0.02 * jax.random.normal(k[3], (2, 4)),
            jnp.full_like(t.mu, 0.3),  # full_like: the same (not weak) type, so the same compiled program
        ),
    )


# ---------------------------------------------------------------- parametrisations


def test_defaults_reproduce_the_base_design(problem):
    d, base = problem.tunable.design(), problem.base.design
    for name in ("G0", "A_m", "Q", "gamma_theta", "gamma_k", "sigma0", "K0", "mu"):
        np.testing.assert_allclose(getattr(d, name), getattr(base, name), rtol=1e-9, atol=1e-9, err_msg=name)
    np.testing.assert_allclose(problem.tunable.initial_gain(), problem.base.initial.K, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("scale", [1.0, 10.0, 40.0])
def test_every_real_input_gives_valid_constants(problem, scale):
    leaves, treedef = jax.tree_util.tree_flatten(eqx.filter(problem.tunable, problem.spec))
    keys = jax.random.split(jax.random.PRNGKey(int(scale)), len(leaves))
    for trial in range(3):
        keys = jax.vmap(lambda k: jax.random.fold_in(k, trial))(keys)
        raw = [scale * jax.random.normal(k, jnp.shape(x)) for k, x in zip(keys, leaves)]
        t = eqx.combine(jax.tree_util.tree_unflatten(treedef, raw), problem.tunable)
        d = t.design()
        assert np.max(np.linalg.eigvals(np.asarray(d.A + d.G0 @ d.C)).real) < 0, "A0 not Hurwitz"
        assert np.max(np.linalg.eigvals(np.asarray(d.A_m)).real) < 0, "A_m not Hurwitz"
        Q = np.asarray(d.Q)
        np.testing.assert_allclose(Q, Q.T, atol=1e-12)
        assert np.min(np.linalg.eigvalsh(Q)) > 0
        for name in ("gamma_theta", "gamma_k", "sigma0", "K0"):
            assert float(getattr(d, name)) > 0 and np.isfinite(float(getattr(d, name))), name
        mu_sup = float(spr_pair(d.A_m, d.C, d.Q)[2])
        if np.isfinite(mu_sup) and mu_sup > 0:  # P's Cholesky can fail for extreme A_m; mu is then undefined anyway
            assert 0 < float(d.mu) < mu_sup
        assert np.all(np.isfinite(np.asarray(t.initial_gain())))


def test_pole_placement_is_traceable(problem):
    """The core's placement runs under jit with traced poles (tuning needs it)."""
    A, C = problem.tunable.frame.A, problem.tunable.frame.C
    poles = jnp.array([-1.5, -2.5, -7.0, -7.0])
    G0 = jax.jit(lambda p: place_observer_poles(A, C, p))(poles)
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(A + G0 @ C).real), np.sort(poles), atol=1e-5)


def test_certificate_margin_matches_its_literal_form(problem):
    """The closed-form margin (engine, objective, metrics) equals (35) written with
    an SVD spectral norm, at an off-default design with the sigma term active."""
    d = _off_default(problem).design()
    from jaxadapt.assemble import make_loop

    loop = make_loop(problem.base.plant, d)
    filters = loop.regulator.filters
    k = jax.random.split(jax.random.PRNGKey(0), 3)
    state = loop.init(
        jnp.zeros(4), jnp.zeros(4), problem.base.initial.B_hat, problem.base.initial.G_hat, problem.base.initial.K
    )
    obs, reg = state.observer, state.regulator
    state = state._replace(
        observer=obs._replace(B_hat=obs.B_hat * (1 + 0.1 * jax.random.normal(k[1], obs.B_hat.shape))),
        regulator=reg._replace(Y=jax.random.normal(k[0], reg.Y.shape)),
    )
    P = spr_pair(d.A_m, d.C, d.Q)[0]
    Yi, B, K, C = filters.matrices(state.regulator.Y), state.observer.B_hat, state.regulator.K, d.C
    YB = jnp.concatenate([Yi[i] @ B for i in range(Yi.shape[0])], axis=1)
    YBk = sum(Yi[i] @ B @ K[:, i] for i in range(Yi.shape[0]))
    literal = (
        d.mu * jnp.min(jnp.linalg.eigvalsh(P))
        - jnp.linalg.norm(P @ YB @ YB.T @ C.T @ C, ord=2)
        - d.sigma0 * jnp.linalg.norm(P @ YBk) * jnp.linalg.norm(C, ord=2)
    )
    ours = certificate_margin(P, d.mu, C, d.sigma0, Yi, B, K)
    np.testing.assert_allclose(ours, literal, rtol=1e-10)
    assert float(literal) < 0  # a margin that is violated, so both norms matter


# ---------------------------------------------------------------- gradients


@pytest.fixture(scope="module")
def batch(problem):
    return make_batch(problem.sampler, problem.base, 5, jnp.arange(3))


def test_block_programs_take_no_batch_of_matrices(problem, batch):
    """A block's forward and reverse passes run on every device at once
    (`loss_and_grad`), so they must hold no batched LAPACK call
    (`jaxadapt.unroll.batched_lapack_calls`: one can hang XLA's CPU client). The design's
    solves, shared by the block, take one matrix each."""
    params, static = eqx.partition(problem.tunable, problem.spec)
    ts = tuple(problem.ts.tolist())

    def both(p, b):  # as loss_and_grad: the vjp of the block in the parameters and the block
        fn = lambda p_, b_: _block_parts(p_, static, b_, ts, problem.integrator, problem.objective)  # noqa: E731
        out, pullback = jax.vjp(fn, p, b)
        ct = jax.tree_util.tree_map(
            lambda x: jnp.ones_like(x) if jnp.issubdtype(x.dtype, jnp.floating) else np.zeros(x.shape, float0), out
        )
        return pullback(ct)

    assert batched_lapack_calls(jax.jit(both).lower(params, split_blocks(batch)[0])) == []


def test_a_plant_calling_lapack_tunes_one_program_at_a_time(batch, monkeypatch):
    """Tuning vmaps the plant: a batch whose plant's vector field calls LAPACK
    (jnp.linalg) runs its blocks on one place and its forward passes on a one-device
    mesh (batched LAPACK calls side by side can hang XLA's CPU client); the arm's
    use them all."""
    from jaxadapt.tune.objective import batch_mesh, places, serial

    arms = batch.plant
    solved = batch._replace(plant=SolvedArm(L1=arms.L1, L2=arms.L2, M1=arms.M1, M2=arms.M2, g=arms.g))
    assert serial(solved) and not serial(batch)
    monkeypatch.setattr(jax, "devices", lambda *_: [jax.local_devices()[0]] * 2)  # two places, as on 2 cores
    assert len(places(4)) == 2 and len(places(4, one=True)) == 1
    assert batch_mesh(512, one=True).size == 1


def test_validation_chunks_take_no_batch_of_matrices(problem, monkeypatch):
    """The validation's chunks run on every device at once as well
    (`validate.rollouts`): the same rule for their program (lowered, not run)."""
    from jaxadapt.tune import validate

    real, lowered = validate._chunk, []

    def spy(*args):
        lowered.append(real.lower(*args))
        raise _Killed

    monkeypatch.setattr(validate, "_chunk", spy)
    with pytest.raises(_Killed):
        validate.held_out(problem, problem.base, "continuous")
    assert len(lowered) == 1 and batched_lapack_calls(lowered[0]) == []


def test_training_solve_check_takes_no_batch_of_matrices(problem, batch):
    """The check of the training solve runs the forward loss with the adaptive solver
    on every device at once (`validate.training_solve`): the same rule (lowered, not run)."""
    from jaxadapt.tune.search import forward_loss

    params, static = eqx.partition(problem.tunable, problem.spec)
    accurate = Integrator(solver="tsit5", rtol=1e-6, atol=1e-8)
    lowered = forward_loss.lower(params, static, batch, tuple(problem.ts.tolist()), accurate, problem.objective)
    assert batched_lapack_calls(lowered) == []


def test_training_solve_check_takes_trained_constants_from_any_device(problem, monkeypatch):
    """`train` leaves its constants on the first device; the check must hand them to
    the batch's program uncommitted, or on 2 devices jit refuses them (seen)."""
    from jaxadapt.tune import validate

    params, static = eqx.partition(problem.tunable, problem.spec)
    on_first = eqx.combine(jax.device_put(params, jax.devices()[0]), static)
    seen = []

    def spy(params, *args):
        seen.extend(getattr(x, "committed", False) for x in jax.tree_util.tree_leaves(params))
        raise _Killed

    monkeypatch.setattr(validate, "forward_loss", spy)
    with pytest.raises(_Killed):
        validate.training_solve(problem, {"tuned": on_first}, progress=lambda m: None)
    assert seen and not any(seen)


@pytest.fixture(scope="module")
def fell(batch):
    """`batch` with its first rollout started far out, so that it falls (stopped early)."""
    plant0 = batch.initial.plant.at[0].set(jnp.array([1.9, -1.9, 0.0, 0.0]))
    return batch._replace(initial=batch.initial._replace(plant=plant0))


def test_fallen_rollouts_fold_only_states_within_the_limits(problem):
    """A fall ends with a step that can leave the limits by orders of magnitude (RK4:
    |y| 4e7 rad seen). The stop state is not folded, so every fallen rollout's cost
    parts are bounded by what the limits allow, and the loss and gradient stay finite.
    The same compiled program as the gradient test (a batch of 3)."""
    from jaxadapt.sweep.samplers import Sampler

    # sweeps/tune.toml's sampler and seed: its first batch's rollout 372 falls at
    # t = 1.1 s with |y| = 4e7 rad at the stop (the defaults, RK4 at h = 0.01 s)
    shipped = Sampler(
        q0_low=jnp.array([-0.5, -0.5]), q0_high=jnp.array([0.5, 0.5]), perturb=0.3, spread_B_hat=0.2, spread_G_hat=0.2
    )
    batch = make_batch(shipped, problem.base, 1, jnp.array([372, 337, 0]))
    loss, parts, grads = _evaluate(problem, problem.tunable, batch)
    assert parts.status[0] != 0 and parts.final_max_abs_y[0] > 1e6  # the case at issue is in the batch
    integ = problem.integrator
    n, m = problem.base.design.A.shape[0], problem.base.design.C.shape[0]
    # y'y + rho u'u for states within |y| <= y_max and |x| <= state_max (u = -K x_hat)
    bound = m * integ.y_max**2 + float(problem.objective.rho) * m * (n * integ.state_max**2) ** 2
    assert np.all(parts.track <= parts.t_final * bound)
    assert np.isfinite(parts.certificate).all()
    objective = problem.objective
    cap = float(objective.cost_cap)
    assert np.isfinite(loss) and loss <= cap + float(objective.fall_weight) + float(objective.certificate_weight) * cap
    assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree_util.tree_leaves(grads))


def test_gradient_matches_central_differences(problem, batch):
    """Every trained leaf, along a random direction, to 1e-4 relative (float64)."""
    tunable = _off_default(problem)
    loss, parts, grads = _evaluate(problem, tunable, batch)
    assert np.all(parts.status == 0)
    assert np.isfinite(loss)
    h = 1e-5
    keys = jax.random.split(jax.random.PRNGKey(11), len(LEAVES))
    for key, name in zip(keys, LEAVES):
        leaf = getattr(tunable, name)
        v = jax.random.normal(key, jnp.shape(leaf))
        if name == "Q":
            v = jnp.tril(v)  # only the lower triangle is a parameter
        shifted = lambda s: eqx.tree_at(lambda t: getattr(t, name), tunable, leaf + s * v)  # noqa: E731
        fd = (_evaluate(problem, shifted(h), batch)[0] - _evaluate(problem, shifted(-h), batch)[0]) / (2 * h)
        ad = float(jnp.sum(getattr(grads, name) * v))
        assert abs(ad) > 1e-8, f"{name}: gradient vanishes here"
        assert abs(ad - fd) <= 1e-4 * abs(fd), f"{name}: AD {ad:.10g} vs FD {fd:.10g}"


def _device_digests(tune_file) -> tuple[int, str, int, str]:
    """(devices, digest) of the gradient's outputs (loss, every rollout's parts, the
    gradient) for 12 rollouts in 4 blocks of 3, and of the validation's rows for 8
    held-out rollouts in 2 chunks of 4: on 2 devices, 2 blocks and 1 chunk each. Blocks
    of 3 and chunks of 4 are this module's other programs (the `batch` fixture, the
    CLI's validation), so on one device nothing compiles again."""
    import hashlib

    from jaxadapt.tune import objective
    from jaxadapt.tune.validate import held_out

    def digest(tree):
        return hashlib.sha256(b"".join(np.asarray(x).tobytes() for x in jax.tree_util.tree_leaves(tree))).hexdigest()

    problem = load_problem(tune_file)
    params, static = eqx.partition(problem.tunable, problem.spec)
    block, objective.BLOCK = objective.BLOCK, 3
    try:
        batch = make_batch(problem.sampler, problem.base, 5, jnp.arange(12))
        out = loss_and_grad(params, static, batch, tuple(problem.ts.tolist()), problem.integrator, problem.objective)
    finally:
        objective.BLOCK = block
    rows = held_out(problem, problem.base, "continuous", size=8)
    assert rows["J"].shape == (8,) and np.all(rows["num_steps"] > 0)
    # the threads each ran on (4 blocks, 2 chunks), all the first device's on the CPU
    used = objective.places(4), objective.places(2)
    assert all(d == jax.devices()[0] for d in used[0] + used[1])
    return len(used[0]), digest(out), len(used[1]), digest([rows[k] for k in sorted(rows)])


def test_gradient_is_the_same_on_one_and_two_devices(tune_file):
    """The batch's blocks are shared by a thread per device, and the loss, every
    rollout's parts and the gradient come out bitwise the same on 2 devices (a
    subprocess) as on this process's one; so do the validation's rows, whose chunks
    the threads share too."""
    import os
    import subprocess
    import sys

    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2"
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": flags}
    script = (
        "import sys, jax; jax.config.update('jax_enable_x64', True); sys.path.insert(0, sys.argv[1]);"
        "from jaxadapt.cache import enable_cache; enable_cache();"
        "from test_tune import _device_digests; print(*_device_digests(sys.argv[2]))"
    )
    one = _device_digests(tune_file)
    run = subprocess.run(
        [sys.executable, "-c", script, str(Path(__file__).parent), str(tune_file)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    two = run.stdout.split()
    assert two[0::2] == ["2", "2"] and one[0::2] == (1, 1)  # really 2 devices, then 1
    assert two[1::2] == list(one[1::2])


@pytest.mark.parametrize("barrier_weight", [0.0, 10.0])
def test_gradient_with_a_falling_rollout_matches_central_differences(problem, fell, barrier_weight):
    """One rollout starts far out and falls (stopped early, frozen): the batch gradient
    stays finite and matches finite differences; the fallen rollout is data. With the
    barrier on, the fallen rollout's approach to the fall adds to the loss and to its
    gradient (weights are data: the same compiled program)."""
    tunable = _off_default(problem)
    objective = eqx.tree_at(
        lambda o: o.barrier_weight, problem.objective, jnp.full_like(problem.objective.barrier_weight, barrier_weight)
    )
    loss, parts, grads = _evaluate(problem, tunable, fell, objective)
    assert list(parts.status) == [1, 0, 0] and parts.t_final[0] < 1.45 and parts.fall[0] > 0
    # only the rollout past barrier_angle = 1 rad pays the barrier, at most (pi - 1)^2 t_f / T
    assert parts.barrier[0] > 0 and np.all(parts.barrier[1:] == 0)
    assert parts.barrier[0] <= (np.pi - 1) ** 2 * parts.t_final[0] / 1.5
    if barrier_weight:
        plain = _evaluate(problem, tunable, fell)
        assert loss == pytest.approx(plain[0] + barrier_weight * parts.barrier[0] / 3, rel=1e-12)
    h = 1e-5
    for name in ("observer_poles", "reference_poles", "gamma_k", "K_offset"):
        leaf = getattr(tunable, name)
        v = jax.random.normal(jax.random.PRNGKey(len(name)), jnp.shape(leaf))
        shifted = lambda s: eqx.tree_at(lambda t: getattr(t, name), tunable, leaf + s * v)  # noqa: E731
        fd = (
            _evaluate(problem, shifted(h), fell, objective)[0] - _evaluate(problem, shifted(-h), fell, objective)[0]
        ) / (2 * h)
        ad = float(jnp.sum(getattr(grads, name) * v))
        assert np.isfinite(ad) and abs(ad) > 1e-8, name
        assert abs(ad - fd) <= 1e-4 * abs(fd), f"{name}: AD {ad:.10g} vs FD {fd:.10g}"


def test_checkpointed_gradient_is_the_stored_one(problem, fell):
    """`[integrator] checkpoint` (the default) recomputes each save interval's steps in
    reverse mode instead of storing them: the same loss, parts and gradient, to
    rounding, on a batch with a rollout stopped early."""
    assert problem.integrator.checkpoint
    tunable = _off_default(problem)
    params, static = eqx.partition(tunable, problem.spec)
    ts = tuple(problem.ts.tolist())
    stored = dataclasses.replace(problem.integrator, checkpoint=False)
    a = loss_and_grad(params, static, fell, ts, problem.integrator, problem.objective)
    b = loss_and_grad(params, static, fell, ts, stored, problem.objective)
    assert list(a[1].status) == [1, 0, 0]
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-14 * float(np.max(np.abs(y))))


def test_certificate_is_the_only_channel_of_Q_and_mu(problem, batch):
    tunable = _off_default(problem)
    obj = problem.objective
    _, parts, on = _evaluate(problem, tunable, batch)
    assert np.all(parts.certificate > 0)  # the margin is violated along these rollouts
    _, _, off = _evaluate(
        problem, tunable, batch, eqx.tree_at(lambda o: o.certificate_weight, obj, jnp.zeros((), float))
    )
    for name in ("Q", "mu"):
        assert float(jnp.max(jnp.abs(getattr(on, name)))) > 0, name
        assert float(jnp.max(jnp.abs(getattr(off, name)))) == 0.0, name
    assert float(jnp.max(jnp.abs(off.gamma_k))) > 0  # the loop's constants still have a gradient
    # near the upright (both violating terms scale with the state) the certificate holds everywhere:
    # active weight, no violation, no gradient
    tiny = batch._replace(
        initial=batch.initial._replace(plant=1e-9 * batch.initial.plant, x_hat=1e-9 * batch.initial.x_hat)
    )
    _, parts, held = _evaluate(problem, tunable, tiny)
    assert np.all(parts.certificate == 0)
    for name in ("Q", "mu"):
        assert float(jnp.max(jnp.abs(getattr(held, name)))) == 0.0, name


# ---------------------------------------------------------------- training


@pytest.fixture(scope="module")
def trained(problem, tmp_path_factory):
    sizes = []
    out = tmp_path_factory.mktemp("run")
    result = train(
        problem,
        out,
        progress=False,
        callback=lambda it, row: sizes.append((_block_parts._cached._cache_size(), apply_update._cached._cache_size())),
    )
    return result, sizes, out


def test_optimiser_steps_decrease_the_training_loss(problem, batch, trained):
    result, _, out = trained
    first = result.history[0]["loss"]
    last, _, _ = _evaluate(problem, result.tunable, batch)
    assert last < first
    rows = list(csv.DictReader(io.StringIO((out / "history.csv").read_text())))
    assert len(rows) == 3 and float(rows[0]["loss"]) == pytest.approx(first)


def test_second_step_does_not_recompile(trained):
    _, sizes, _ = trained
    assert len(sizes) == 3
    assert sizes[1] == sizes[0] and sizes[2] == sizes[0]


class _Killed(Exception):
    pass


@pytest.mark.parametrize("damage", ["intact", "truncated"])
def test_resume_continues_from_the_last_checkpoint(problem, trained, tmp_path, damage, capsys):
    """Killed after two iterations; a truncated latest checkpoint falls back to the
    previous one. Either way the resumed run ends where an uninterrupted one does."""
    result, _, _ = trained

    def kill(it, row):
        if it == 1:
            raise _Killed

    with pytest.raises(_Killed):
        train(problem, tmp_path, progress=False, callback=kill)
    with pytest.raises(CheckpointError, match="--resume"):
        train(problem, tmp_path, progress=False)  # not asked to resume: refused, nothing trained over
    if damage == "truncated":
        blob = (tmp_path / "checkpoint.npz").read_bytes()
        (tmp_path / "checkpoint.npz").write_bytes(blob[: len(blob) // 3])
    seen = []
    resumed = train(problem, tmp_path, resume=True, progress=False, callback=lambda it, row: seen.append(it))
    start = 2 if damage == "intact" else 1
    assert resumed.resumed_from == start and seen == list(range(start, 3))
    if damage == "truncated":
        err = capsys.readouterr().err
        assert "checkpoint.npz: damaged" in err and "resuming from the previous checkpoint" in err
    a = jax.tree_util.tree_leaves(eqx.filter(resumed.tunable, problem.spec))
    b = jax.tree_util.tree_leaves(eqx.filter(result.tunable, problem.spec))
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-14)
    assert [r["loss"] for r in resumed.history] == pytest.approx([r["loss"] for r in result.history], rel=1e-12)


def test_a_comment_edit_keeps_the_problem_s_fingerprint(problem, tune_file, tmp_path):
    """A checkpoint belongs to what the tune file and its base say, not to how they are
    written: a comment or a layout change keeps the fingerprint (a resume goes on), a
    changed value does not; checkpoints that recorded the text's fingerprint still load."""
    edited = tmp_path / "edited.toml"
    edited.write_text("# tried on 2026-12-22\n" + tune_file.read_text().replace("[batch]", "[batch]  # the batch"))
    again = load_problem(edited)
    assert again.fingerprint == problem.fingerprint and again.text_fingerprint != problem.text_fingerprint
    assert problem.owns(problem.text_fingerprint) and not problem.owns(again.text_fingerprint)
    changed = tmp_path / "changed.toml"
    changed.write_text(tune_file.read_text().replace("[objective]", "[objective]\nsettle_weight = 3.0"))
    assert load_problem(changed).fingerprint != problem.fingerprint
    # saved with a byte-order mark (as Windows editors write), tune file and base alike
    marked = tmp_path / "marked.toml"
    marked.write_bytes(b"\xef\xbb\xbf" + tune_file.read_bytes())
    assert load_problem(marked).fingerprint == problem.fingerprint
    base = tmp_path / "base.toml"
    base.write_bytes(BASE.read_bytes())
    marked.write_bytes(b"\xef\xbb\xbf" + tune_file.read_text().replace(str(BASE), str(base)).encode())
    plain = load_problem(marked).fingerprint
    base.write_bytes(b"\xef\xbb\xbf" + BASE.read_bytes())
    assert load_problem(marked).fingerprint == plain


def test_cli_writes_a_loadable_tuned_scenario(tune_file, problem, tmp_path):
    code = cli.main(argparse.Namespace(file=str(tune_file), out=str(tmp_path), resume=False))
    assert code == 0
    for name in ("tuned.toml", "history.csv", "loss.png", "validation.json", "validation.md", "checkpoint.npz"):
        assert (tmp_path / name).exists(), name
    tuned = load(tmp_path / "tuned.toml")
    strict = lambda c: pytest.fail(f"validation.json holds {c}, not JSON")  # noqa: E731
    report = json.loads((tmp_path / "validation.json").read_text(), parse_constant=strict)
    assert set(report["rows"]) == {"default/continuous", "tuned/continuous"}
    assert report["rows"]["tuned/continuous"]["n"] == 4
    # the scenario holds the tuned constants
    assert report["tuned_constants"]["gamma_k"] == pytest.approx(float(tuned.design.gamma_k), rel=1e-12)
    assert report["tuned_constants"]["K0"] == pytest.approx(float(tuned.design.K0), rel=1e-12)
    # the training solve's check: its training loss at the defaults is iteration 0's (the
    # same batch and solve, forward only), and on these mild rollouts the accurate solve
    # (another solve) agrees with it on every fall and to 1e-3 in the loss
    check = report["training_solve"]
    assert check["n"] == 3 and set(check["rows"]) == {"default", "tuned"}
    assert check["rows"]["default"]["loss_training"] == pytest.approx(report["training"]["first_loss"], rel=1e-12)
    for r in check["rows"].values():
        assert 0 < abs(r["loss_relative_error"]) < 1e-3  # two solves, close
        assert r["fall_only_in_training"] == r["fall_only_in_accurate"] == 0
    assert "The training solve (rk4, dt 0.01 s) against tsit5 rtol 1e-06" in (tmp_path / "validation.md").read_text()


def test_training_solve_warns_past_one_percent_of_disagreeing_falls():
    from jaxadapt.tune.validate import training_solve_warning

    def check(only_training, only_accurate, n=400):
        row = {
            "fall_only_in_training": only_training,
            "fall_only_in_accurate": only_accurate,
            "loss_relative_error": 0.05,
        }
        return {"n": n, "training": {"solver": "rk4", "dt": 0.01}, "rows": {"tuned": row, "default": {}}}

    assert training_solve_warning(check(3, 1)) is None  # 4 of 400: 1 %
    w = training_solve_warning(check(4, 1))
    assert "4 of 400 rollouts" in w and "1 only in the accurate one" in w and "dt 0.01" in w


# ---------------------------------------------------------------- the tune file


@pytest.mark.parametrize(
    "patch, message",
    [
        ({"batch": {"sizes": 3}}, "[batch] sizes: unknown key"),
        ({"optimiser": {}}, "unknown section [optimiser]"),
        ({"batch": {"perturb": 1.5}}, "[batch] perturb"),
        ({"tunable": {"train": ["poles"]}}, "[tunable] train: unknown leaf 'poles'"),
        ({"tunable": {"train": ["mu"]}, "objective": {"certificate_weight": 0.0}}, "certificate_weight"),
        ({"validate": {"seed": 5}}, "[validate] seed"),
        ({"tunable": {"reference_poles": [-1.0, -2.0, -3.0, 1.0]}}, "[tunable] reference_poles"),
        (
            {"tunable": {"observer_poles": [-2.0, -3.0, -3.0, -3.0]}},
            "[tunable] observer_poles: [-2.0, -3.0, -3.0, -3.0] do not",
        ),
        ({"objective": {"saturation": "clip"}}, "[objective] saturation: must be one of ['tanh', 'log']"),
        ({"objective": {"barrier_angle": 0.0}}, "[objective] barrier_angle"),
        ({"objective": {"barrier_weight": -1.0}}, "[objective] barrier_weight"),
        # the full leaves and the baselines (test_tune_search.py)
        ({"tunable": {"train": ["G0_full", "observer_poles"]}}, "[tunable] train: G0_full replaces observer_poles"),
        ({"tunable": {"train": ["A_m_full", "reference_poles"]}}, "A_m_full replaces reference_poles"),
        ({"tunable": {"train": ["G0_full", "poles"]}}, "[tunable] train: unknown leaf 'poles'"),
        (
            {"tunable": {"train": ["G0_full"], "hurwitz_margin": 3.5}},
            "[tunable] observer_poles: [-3.0, -4.0, -5.0, -6.0] must all lie below",
        ),
        ({"tunable": {"hurwitz_margin": 0.0}}, "[tunable] hurwitz_margin"),
        ({"optimizer": {"method": "sgd"}}, "[optimizer] method"),
        ({"optimizer": {"method": "cmaes"}, "search": {"rollouts": 10}}, "[search] rollouts: 10 is less than one step"),
        ({"search": {"budget": "seconds"}}, "[search] seconds: required"),
        ({"optimizer": {"method": "cmaes"}, "search": {"population": 1}}, "[search] population"),
        ({"search": {"batch_size": 0}}, "[search] batch_size"),
        ({"search": {"budgets": 1}}, "[search] budgets: unknown key"),
        ({"batch": {"curriculum": 1.0}}, "[batch] curriculum"),
        ({"batch": {"curriculum_start": 0.0}}, "[batch] curriculum_start"),
        ({"batch": {"curriculum_start": 1.5}}, "[batch] curriculum_start: must be at most 1"),
        ({"batch": {"curriculum": 0.5}, "optimizer": {"method": "cmaes"}}, "[batch] curriculum: only for"),
    ],
)
def test_tune_file_errors_name_the_field(patch, message):
    raw = {"problem": {"base": str(BASE)}, "batch": {"seed": 5}}
    for section, values in patch.items():
        raw.setdefault(section, {}).update(values)
    with pytest.raises(TuneFileError) as e:
        from_dict(raw)
    assert message in str(e.value)


def test_settings_the_method_never_reads_are_warned_of():
    """[search] with the gradient, the optimiser's settings with a baseline: valid, but
    unused, and said so (the CLI prints `Problem.warnings`); so is a warmup as long as the run."""
    base = {"problem": {"base": str(BASE)}, "batch": {"seed": 5}}
    assert from_dict(base).warnings == ()
    (w,) = from_dict({**base, "search": {"sigma": 0.5, "seed": 3}}).warnings
    assert w.startswith("[search] seed, sigma: unused with [optimizer] method = 'adam'")
    (w,) = from_dict({**base, "optimizer": {"method": "cmaes", "learning_rate": 0.1, "iterations": 40}}).warnings
    assert w.startswith("[optimizer] learning_rate: unused with [optimizer] method = 'cmaes'")
    assert from_dict({**base, "optimizer": {"method": "random"}, "search": {"sigma": 0.5}}).warnings == ()
    (w,) = from_dict({**base, "optimizer": {"iterations": 40, "warmup": 40}}).warnings
    assert w.startswith("[optimizer] warmup = 40 is not below iterations = 40: the learning rate rises")
    assert from_dict({**base, "optimizer": {"iterations": 40, "warmup": 39}}).warnings == ()


def test_curriculum_narrows_every_spread_and_then_draws_the_full_distribution(tune_file):
    """[batch] curriculum = 0.5 over 3 iterations, from a quarter: iteration 0 draws
    q(0), the arm's factors and the estimates' errors within a quarter of their full
    spreads; from iteration 1.5 on, the full distribution, the very same draws."""
    raw = tomllib.loads(tune_file.read_text())
    raw["batch"].update(curriculum=0.5, curriculum_start=0.25, size=64)
    p = from_dict(raw)
    full = make_batch(p.sampler, p.base, 5, jnp.arange(64))
    first = make_batch(p.sampler_at(0), p.base, 5, jnp.arange(64))
    q = np.asarray(first.initial.plant)[:, :2]
    assert np.all(np.abs(q) <= 0.25 * 0.4) and np.max(np.abs(q)) > 0.5 * 0.25 * 0.4
    assert p.sampler.perturb_keys  # the arm's parameters really are perturbed
    for name in p.sampler.perturb_keys:
        factor = np.asarray(getattr(first.plant, name)) / float(getattr(p.base.plant, name))
        assert np.all(np.abs(factor - 1) <= 0.25 * 0.2 + 1e-12)
    spread = lambda b: np.abs(np.asarray(b.initial.B_hat) / np.asarray(p.base.initial.B_hat) - 1)  # noqa: E731
    nz = np.abs(np.asarray(p.base.initial.B_hat)) > 0
    assert np.std(spread(first)[:, nz]) < 0.4 * np.std(spread(full)[:, nz])
    later = make_batch(p.sampler_at(2), p.base, 5, jnp.arange(64))
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(later), jax.tree.leaves(full), strict=True))


def test_saturations_bound_the_cost_and_keep_its_slope():
    """tanh saturates at cap and its slope vanishes like exp(-2 J / cap); log1p keeps
    a slope of about cap / J, which is what still steers a rollout heading for a fall."""
    from jaxadapt.tune.objective import Objective

    x = jnp.array([0.0, 1.0, 50.0, 1e3])
    for sat, value, slope in (
        ("tanh", lambda v: 10 * np.tanh(v / 10), lambda v: 1 - np.tanh(v / 10) ** 2),
        ("log", lambda v: 10 * np.log1p(v / 10), lambda v: 10 / (10 + v)),
    ):
        o = Objective(cost_cap=10.0, saturation=sat)
        np.testing.assert_allclose(o.saturate(x), value(np.asarray(x)), rtol=1e-14)
        np.testing.assert_allclose(jax.vmap(jax.grad(o.saturate))(x), slope(np.asarray(x)), rtol=1e-12, atol=1e-300)
    assert float(jax.grad(Objective(saturation="log").saturate)(1e3)) > 1e6 * float(jax.grad(Objective().saturate)(1e3))


def test_shipped_tune_file_loads():
    p = load_problem(ROOT / "sweeps" / "tune.toml")
    assert p.config["validate"]["size"] > p.config["batch"]["size"]
    assert p.config["validate"]["seed"] != p.config["batch"]["seed"]


def test_linear_plant_tunes_in_its_output_coordinates():
    """A linear plant of form (2) declares x = T (y, y') (C T = [I 0], C A_p T = [0 I]),
    so that the per-output reference model of any reference poles is matched by its
    nominal model: the tuned map's A_m always has a K* (residual 0), and the defaults
    reproduce the base scenario."""
    p = load_problem(ROOT / "sweeps" / "tune_linear.toml")
    assert p.base.plant.kind == "linear"
    G, B, T = (np.asarray(x) for x in p.base.nominal)
    d = p.base.design
    A_p, C, m = np.asarray(d.A) + G @ np.asarray(d.C), np.asarray(d.C), 2
    np.testing.assert_allclose(C @ T, np.eye(2 * m)[:m], atol=1e-12)
    np.testing.assert_allclose(C @ A_p @ T, np.eye(2 * m)[m:], atol=1e-12)
    design = p.tunable.design()
    np.testing.assert_allclose(design.A_m, d.A_m, atol=1e-9)
    np.testing.assert_allclose(p.tunable.initial_gain(), p.base.initial.K, rtol=1e-9, atol=1e-9)
    for seed in range(5):  # random reference poles: matchable, and Hurwitz with those poles
        raw = p.tunable.reference_poles + jax.random.normal(jax.random.PRNGKey(seed), (4,))
        t = eqx.tree_at(lambda t: t.reference_poles, p.tunable, raw)
        A_m = np.asarray(t.A_m())
        K, residual = matching_gain(d.A, d.C, G, B, A_m)
        assert float(residual) < 1e-9 * np.linalg.norm(A_m)
        poles = np.sort_complex(np.linalg.eigvals(A_m))
        np.testing.assert_allclose(poles, np.sort_complex(np.asarray(t.reference_pole_values())), rtol=1e-6)


@pytest.mark.parametrize("damage", ["zeroed", "bit-flipped", "truncated", "emptied"])
def test_damaged_checkpoint_is_detected(problem, tmp_path, damage, capsys):
    """Every kind of damage is caught (by the zip format or the checkpoint's own
    sha256); with both checkpoints damaged, a resume starts over instead of crashing."""
    params, _ = eqx.partition(problem.tunable, problem.spec)
    opt_state = jax.tree_util.tree_map(jnp.zeros_like, params)
    for it in (1, 2):
        _save_checkpoint(tmp_path, problem, it, params, opt_state, [{"iteration": it, "loss": 1.0}])
    assert int(_read_checkpoint(tmp_path / PREVIOUS)["iteration"]) == 1
    for name in (CHECKPOINT, PREVIOUS):
        path = tmp_path / name
        blob = bytearray(path.read_bytes())
        if damage == "zeroed":
            blob = bytearray(len(blob))
        elif damage == "bit-flipped":
            blob[len(blob) // 2] ^= 0x01
        elif damage == "truncated":
            blob = blob[:-20]
        else:
            blob = bytearray()
        path.write_bytes(bytes(blob))
        with pytest.raises(_Damaged):
            _read_checkpoint(path)
    assert _load_latest(tmp_path, problem, params, opt_state) is None
    err = capsys.readouterr().err
    assert err.count(": damaged, ") == 2 and "no usable checkpoint left; starting from iteration 0" in err


def test_validation_json_has_null_for_non_finite_numbers():
    """A median settling time where half never settle is inf: JSON has no Infinity,
    so validation.json holds null there (as reproduce's summary does)."""
    from jaxadapt.tune.validate import _json_ready

    report = {"p50": np.float64(np.inf), "rows": [np.nan, np.int64(3), jnp.asarray(2.5)], "ok": (True, "x", None)}
    assert json.loads(json.dumps(_json_ready(report), allow_nan=False)) == {
        "p50": None,
        "rows": [None, 3, 2.5],
        "ok": [True, "x", None],
    }


def test_tuned_constants_that_make_no_scenario_are_not_written(problem, tmp_path):
    """A diverged training (learning_rate 1e11 was seen) gives constants no scenario
    accepts: tuned.toml is checked before it is written, and the error names the
    optimiser's settings, not a field of the user's file."""
    from jaxadapt.errors import ScenarioError
    from jaxadapt.tune.cli import write_tuned

    wild = eqx.tree_at(lambda t: t.observer_poles, problem.tunable, jnp.full_like(problem.tunable.observer_poles, 1e9))
    with pytest.raises(ScenarioError, match=r"tuned.toml: not written.*G0.*learning_rate"):
        write_tuned(tmp_path, problem, wild)
    assert list(tmp_path.iterdir()) == []
    tuned = write_tuned(tmp_path, problem, problem.tunable)  # the defaults: written and loaded
    assert [p.name for p in tmp_path.iterdir()] == ["tuned.toml"]
    np.testing.assert_allclose(tuned.design.G0, problem.base.design.G0, rtol=1e-9)


def test_resume_of_a_folder_with_no_checkpoint_says_it_starts(tmp_path, capsys):
    from jaxadapt.tune.train import check_fresh

    check_fresh(tmp_path, resume=True)
    assert "nothing to resume in" in capsys.readouterr().err
    check_fresh(tmp_path, resume=False)
    assert capsys.readouterr().err == ""
