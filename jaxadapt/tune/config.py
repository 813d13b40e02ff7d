"""Tune files (TOML): their model, defaults, validation, and the `Problem` they describe.

`TuneFile` (pydantic, `jaxadapt.schema`) holds every section and key with its type,
default and range; the code here checks what needs the base scenario or several keys
(pole counts, the save grid on the step grid, the baselines' budget, memory). Every
error is a `TuneFileError` naming the field (`[section] key: ...`).
"""

import dataclasses
import hashlib
import math
from pathlib import Path
from typing import Annotated

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from pydantic import BeforeValidator, Field

from .. import limits
from ..errors import TuneFileError, raises
from ..files import table_sha256
from ..filters import REALISATIONS
from ..integrate import BATCHINGS, SOLVERS, Integrator, save_times
from ..regulator import SWITCHES
from ..scenario import Scenario, ScenarioError, read_toml
from ..scenario import from_dict as scenario_from_dict
from ..schema import (
    Count,
    File,
    FilePath,
    Flag,
    Fraction,
    NonNegative,
    Positive,
    RelTol,
    Seed,
    Steps,
    Table,
    array,
    choice,
    fail,
    names,
    number,
    parse,
)
from ..sweep.samplers import Sampler
from .hurwitz import MARGIN
from .objective import SATURATIONS, Objective, check_output_matrix
from .params import FULL_LEAVES, TRAINABLE, Tunable, filter_spec, tunable_from_scenario

SCHEDULES = ("constant", "cosine")
#: "adam": the gradient path (train.py); "random", "cmaes": the baselines (search.py)
METHODS = ("adam", "random", "cmaes")
#: the resource a baseline is given as much of as the gradient path
BUDGETS = ("rollouts", "seconds")


def _train(value):
    if not isinstance(value, list) or not all(isinstance(x, str) for x in value):
        fail(f"expected a list of names out of {list(TRAINABLE)}")
    for name in value:
        if name not in TRAINABLE:
            fail(f"unknown leaf {name!r} (known: {', '.join(TRAINABLE)})")
    if not value:
        fail("name at least one leaf")
    if twice := sorted({x for x in value if value.count(x) > 1}):
        fail(f"{', '.join(twice)} named more than once")
    return value


class ProblemSection(Table):
    """[problem]: what is tuned."""

    base: FilePath = Field(description="the base scenario file")


class TunableSection(Table):
    """[tunable]: which leaves train (jaxadapt/tune/params.py), and their starting poles."""

    train: Annotated[list[choice(*TRAINABLE)], BeforeValidator(_train)] = [
        "observer_poles",
        "reference_poles",
        "gamma_theta",
        "gamma_k",
        "sigma0",
        "K0",
    ]
    observer_poles: array("n") | None = Field(None, description="n poles; default -3, -4, ..., -(n + 2)")
    reference_poles: array("n") | None = Field(None, description="n poles; default -3 each")
    hurwitz_margin: Positive = MARGIN


class BatchSection(Table):
    """[batch]: the training rollouts (starts, perturbed arms, random initial estimates)."""

    size: Count = 64
    seed: Seed = 1
    resample: Flag = Field(True, description="a fresh batch every iteration")
    q0_low: array("d") | None = Field(None, description="the start's box; default -0.5 each")
    q0_high: array("d") | None = Field(None, description="default 0.5 each")
    perturb: Fraction = 0.3
    spread_B_hat: NonNegative = 0.2
    spread_G_hat: NonNegative = 0.2
    spread_K: NonNegative = 0.2
    curriculum: Fraction = Field(
        0.0,
        description="the first fraction of the iterations draws from a narrower distribution, "
        "growing linearly from curriculum_start to the full one (adam only); 0: off",
    )
    curriculum_start: Positive = Field(0.25, description="the first iteration's scale of every spread, at most 1")


class ObjectiveSection(Table):
    """[objective]: the training loss (jaxadapt/tune/objective.py)."""

    t1: Positive = 10.0
    save_dt: Positive = 0.05
    cvar_alpha: Fraction = Field(0.0, description="0: the mean; e.g. 0.5: the mean of the worst half")
    rho: NonNegative = 1e-4
    settle_weight: NonNegative = 1.0
    fall_weight: NonNegative = 10.0
    certificate_weight: NonNegative = 0.0
    barrier_weight: NonNegative = 0.0
    settle_tol: Positive = 0.05
    cost_cap: Positive = 10.0
    barrier_angle: Positive = 1.0
    settle_window: Positive = Field(0.2, description="a fraction of the horizon, at most 1")
    saturation: choice(*SATURATIONS) = "tanh"


class IntegratorSection(Table):
    """[integrator]: the training solve (fixed steps: the gradient runs through the engine's lockstep)."""

    solver: choice(*sorted(SOLVERS)) = "rk4"
    rtol: RelTol = 1e-6
    atol: Positive = 1e-8
    dt: Positive = 0.01
    max_steps: Steps = 4000
    y_max: Positive = math.pi
    state_max: Positive = 1e4
    realisation: choice(*REALISATIONS) = "reduced"
    batching: choice(*BATCHINGS) = "vmap"
    checkpoint: Flag = Field(True, description="reverse mode recomputes the steps between saved times")


class OptimizerSection(Table):
    """[optimizer]: the gradient path, or a baseline (`method`)."""

    iterations: Count = 60
    learning_rate: Positive = 0.05
    schedule: choice(*SCHEDULES) = "cosine"
    warmup: number(nonnegative=True, integer=True) = 5
    clip_norm: Positive = 1.0
    method: choice(*METHODS) = Field("adam", description='"adam": the gradient; "random", "cmaes": the baselines')


class SearchSection(Table):
    """[search]: the baselines' budget, population, batch size, scale and seed (search.py)."""

    budget: choice(*BUDGETS) = "rollouts"
    rollouts: Count | None = Field(None, description="default: [optimizer] iterations x [batch] size")
    seconds: Positive | None = Field(None, description='required with budget = "seconds"')
    population: Count | None = Field(None, description="default: 4 + floor(3 ln d), d the raw numbers trained")
    batch_size: Count | None = Field(None, description="default: [batch] size")
    sigma: Positive = 0.3
    seed: Seed = 0


class ValidateSection(Table):
    """[validate]: the held-out rollouts, with a tighter solve."""

    size: Count = 512
    seed: Seed = Field(1000, description="must differ from [batch] seed")
    t1: Positive | None = Field(None, description="default: [objective] t1")
    switches: names(*SWITCHES) = ["continuous", "hard"]
    rtol: RelTol = 1e-8
    atol: Positive = 1e-10
    max_steps: Steps = 100_000
    chunk: Count = 128
    cvar_alpha: Fraction = 0.8
    check_training_solve: Flag = Field(
        True, description="also run the first training batch with the training and the accurate solve"
    )


class TuneFile(File):
    """A tune file (`jaxadapt tune`): docs/tuning.md."""

    command = "tune"

    problem: ProblemSection
    tunable: TunableSection = Field(default_factory=TunableSection)
    batch: BatchSection = Field(default_factory=BatchSection)
    objective: ObjectiveSection = Field(default_factory=ObjectiveSection)
    integrator: IntegratorSection = Field(default_factory=IntegratorSection)
    optimizer: OptimizerSection = Field(default_factory=OptimizerSection)
    search: SearchSection = Field(default_factory=SearchSection)
    validate_: ValidateSection = Field(default_factory=ValidateSection, alias="validate")


def default_population(dimension: int) -> int:
    """CMA-ES's default population size, 4 + floor(3 ln d) (Hansen), for both baselines."""
    return 4 + int(math.floor(3 * math.log(dimension)))


@dataclasses.dataclass(frozen=True)
class Problem:
    """A validated tune file."""

    path: Path
    config: dict  # every value, defaults filled in
    fingerprint: str  # of the file's and its base scenario's tables: a checkpoint belongs to one problem
    text_fingerprint: str  # of their text, as checkpoints written before 2026-12-22 recorded
    base: Scenario
    tunable: Tunable  # the defaults, as unconstrained leaves
    spec: Tunable  # which leaves train
    sampler: Sampler
    objective: Objective
    integrator: Integrator
    ts: np.ndarray
    warnings: tuple[str, ...] = ()  # valid but unused settings (printed on stderr, kept in validation.json)

    def owns(self, fingerprint: str) -> bool:
        """Whether a checkpoint with this fingerprint belongs to this problem."""
        return fingerprint in (self.fingerprint, self.text_fingerprint)

    def sampler_at(self, iteration: int) -> Sampler:
        """The training distribution of `iteration`: the full one, or under a curriculum
        ([batch] curriculum = c > 0) for the first c x iterations a narrower one, every
        spread (the q(0) box about its centre, the arm's perturbation, the initial
        estimates') scaled by s growing linearly from curriculum_start to 1."""
        b = self.config["batch"]
        ramp = b["curriculum"] * self.config["optimizer"]["iterations"]
        if ramp <= 0 or iteration >= ramp:
            return self.sampler
        s = b["curriculum_start"] + (1 - b["curriculum_start"]) * iteration / ramp
        sm = self.sampler
        mid, half = (sm.q0_low + sm.q0_high) / 2, (sm.q0_high - sm.q0_low) / 2
        return dataclasses.replace(
            sm,
            q0_low=mid - s * half,
            q0_high=mid + s * half,
            perturb=s * sm.perturb,
            spread_B_hat=s * sm.spread_B_hat,
            spread_G_hat=s * sm.spread_G_hat,
            spread_K=s * sm.spread_K,
        )

    def batch_indices(self, iteration: int) -> np.ndarray:
        """Indices of the training batch of `iteration` (a fresh batch each iteration
        when `resample`, else the same one)."""
        n = self.config["batch"]["size"]
        start = iteration * n if self.config["batch"]["resample"] else 0
        return np.arange(start, start + n)


@raises(TuneFileError)
def load_problem(path) -> Problem:
    path = Path(path)
    raw, text = read_toml(path)
    return from_dict(raw, path.parent, path=path, text=text)


@raises(TuneFileError)
def from_dict(raw: dict, root=".", path=None, text=None) -> Problem:
    """Validate a tune file given as nested dicts; `base` is relative to `root`."""
    file = parse(TuneFile, raw, TuneFileError)
    t, b, o, i, p, v = file.tunable, file.batch, file.objective, file.integrator, file.optimizer, file.validate_
    if "\0" in file.problem.base:
        raise ScenarioError(f"[problem] base: the path {file.problem.base!r} holds a NUL character")
    resolved = (Path(root) / file.problem.base).resolve()
    try:
        base_table, base_text = read_toml(resolved)
        base = scenario_from_dict(base_table)
    except ScenarioError as e:
        raise ScenarioError(f"[problem] base: {e}") from None
    if base.nominal is None:
        raise ScenarioError(f"[problem] base: tuning needs a plant with a nominal model, not kind {base.plant.kind!r}")
    try:
        check_output_matrix(base.design.C)
    except ValueError as e:
        raise ScenarioError(f"[problem] base: {e}") from None

    # ---- tunable
    for full, replaced in FULL_LEAVES.items():
        if full in t.train and replaced in t.train:
            raise ScenarioError(f"[tunable] train: {full} replaces {replaced}; train one of them, not both")
    n = base.design.A.shape[0]
    poles = {}
    for key, default in (("observer_poles", [-3.0 - k for k in range(n)]), ("reference_poles", [-3.0] * n)):
        poles[key] = np.array(default) if getattr(t, key) is None else _vector(getattr(t, key), f"[tunable] {key}", n)
        if np.any(poles[key] >= 0):
            raise ScenarioError(f"[tunable] {key}: must be negative")
    try:
        tunable = tunable_from_scenario(
            base,
            poles["observer_poles"],
            poles["reference_poles"],
            switch="continuous",
            realisation=i.realisation,
            full=[x for x in t.train if x in FULL_LEAVES],
            margin=t.hurwitz_margin,
        )
    except ValueError as e:
        raise ScenarioError(f"[tunable] {e}") from None

    # ---- batch
    d = base.plant.start_size(n, base.design.C.shape[0])
    lo = np.full(d, -0.5) if b.q0_low is None else _vector(b.q0_low, "[batch] q0_low", d)
    hi = np.full(d, 0.5) if b.q0_high is None else _vector(b.q0_high, "[batch] q0_high", d)
    if np.any(hi < lo):
        raise ScenarioError("[batch] q0_high: must not be below q0_low")
    if b.curriculum_start > 1:
        raise ScenarioError(f"[batch] curriculum_start: must be at most 1, got {b.curriculum_start}")
    if b.curriculum > 0 and p.method != "adam":
        raise ScenarioError(
            f'[batch] curriculum: only for [optimizer] method = "adam" (the baselines draw the full distribution), '
            f"got method = {p.method!r}"
        )
    sampler = Sampler(
        q0_low=jnp.asarray(lo),
        q0_high=jnp.asarray(hi),
        perturb=b.perturb,
        perturb_keys=tuple(f.name for f in base.plant.parameters if f.uncertain),
        spread_B_hat=b.spread_B_hat,
        spread_G_hat=b.spread_G_hat,
        spread_K=b.spread_K,
    )

    # ---- objective: the gradient runs through the engine's lockstep integration, fixed
    # steps with every saved time on the step grid (docs/tuning.md)
    per_save = o.save_dt / i.dt
    if abs(per_save - round(per_save)) > 1e-9 * per_save or round(per_save) < 1:
        raise ScenarioError(
            f"[integrator] dt: must divide [objective] save_dt = {o.save_dt:g} into whole steps, got {i.dt:g}"
        )
    if o.save_dt > o.t1:
        raise ScenarioError(f"[objective] save_dt: must not exceed t1 = {o.t1}")
    per_t1 = o.t1 / o.save_dt
    if abs(per_t1 - round(per_t1)) > 1e-9 * per_t1:
        raise ScenarioError(f"[objective] t1: must be a whole number of save_dt = {o.save_dt:g}, got {o.t1:g}")
    if v.t1 is not None and (
        v.t1 < o.save_dt or abs(v.t1 / o.save_dt - round(v.t1 / o.save_dt)) > 1e-9 * v.t1 / o.save_dt
    ):
        raise ScenarioError(
            f"[validate] t1: must be a whole number of [objective] save_dt = {o.save_dt:g} (the validation's save "
            f"grid), got {v.t1:g}"
        )
    if o.settle_window > 1:
        raise ScenarioError("[objective] settle_window: a fraction of the horizon, at most 1")
    objective = Objective(**o.model_dump(exclude={"t1", "save_dt"}))
    if o.certificate_weight == 0 and any(x in t.train for x in ("Q", "mu")):
        raise ScenarioError(
            "[tunable] train: Q and mu act only through the certificate term; "
            "set [objective] certificate_weight > 0 or do not train them"
        )

    # ---- optimizer, search, validate
    spec = filter_spec(tunable, t.train)
    if v.seed == b.seed:
        raise ScenarioError("[validate] seed: must differ from [batch] seed (held-out rollouts)")
    cfg = {
        "problem": {"base": file.problem.base},
        "tunable": {
            "train": list(t.train),
            **{k: x.tolist() for k, x in poles.items()},
            "hurwitz_margin": t.hurwitz_margin,
        },
        "batch": {**b.model_dump(), "q0_low": lo.tolist(), "q0_high": hi.tolist()},
        "objective": o.model_dump(),
        "integrator": i.model_dump(),
        "optimizer": p.model_dump(),
        "search": _search(file.search, p, b, _dimension(tunable, spec)),
        "validate": {**v.model_dump(), "t1": o.t1 if v.t1 is None else v.t1},
    }
    check_tune_memory(cfg, base)
    integrator = Integrator(
        solver=i.solver,
        rtol=i.rtol,
        atol=i.atol,
        dt=i.dt,
        batching=i.batching,
        checkpoint=i.checkpoint,
        max_steps=i.max_steps,
        y_max=i.y_max,
        state_max=i.state_max,
    )
    # of what the files say, not how (a comment edit resumes); `text_fingerprint`, of
    # their text, is what checkpoints written before 2026-12-22 hold
    fingerprint = hashlib.sha256((table_sha256(raw) + table_sha256(base_table)).encode()).hexdigest()[:16]
    text_fingerprint = hashlib.sha256(((text or repr(sorted(raw.items()))) + base_text).encode()).hexdigest()[:16]
    return Problem(
        path=Path(path) if path else Path(root),
        config=cfg,
        fingerprint=fingerprint,
        text_fingerprint=text_fingerprint,
        base=base,
        tunable=tunable,
        spec=spec,
        sampler=sampler,
        objective=objective,
        integrator=integrator,
        ts=save_times(o.t1, o.save_dt),
        warnings=_unused(file.search, p) + _warmup(p),
    )


#: the [optimizer] settings of the gradient path alone
GRADIENT_ONLY = ("learning_rate", "schedule", "warmup", "clip_norm")


def _unused(s: SearchSection, p: OptimizerSection) -> tuple[str, ...]:
    """Settings the file gives that its method never reads: [search] with the gradient,
    the optimiser's with a baseline."""
    given = sorted(s.model_fields_set) if p.method == "adam" else [k for k in GRADIENT_ONLY if k in p.model_fields_set]
    if not given:
        return ()
    section = "[search]" if p.method == "adam" else "[optimizer]"
    reader = 'the baselines (method = "random" or "cmaes")' if p.method == "adam" else 'method = "adam"'
    return (f"{section} {', '.join(given)}: unused with [optimizer] method = {p.method!r}; only {reader} read them",)


def _warmup(p: OptimizerSection) -> tuple[str, ...]:
    """A warmup as long as the run: valid (short trial runs), but the rate never peaks."""
    if p.method != "adam" or p.warmup < p.iterations:
        return ()
    return (
        f"[optimizer] warmup = {p.warmup} is not below iterations = {p.iterations}: the learning rate rises "
        f"for the whole run and never reaches learning_rate = {p.learning_rate:g}",
    )


def _vector(value: np.ndarray, where: str, n: int) -> np.ndarray:
    if value.shape != (n,):
        raise ScenarioError(f"{where}: expected {n} numbers, got {value.tolist()!r}")
    return value


def _dimension(tunable: Tunable, spec: Tunable) -> int:
    """The number of raw numbers that train (the length of the baselines' search vector)."""
    return sum(int(np.size(x)) for x in jax.tree_util.tree_leaves(eqx.filter(tunable, spec)))


def _search(s: SearchSection, p: OptimizerSection, b: BatchSection, dimension: int) -> dict:
    """[search]: the baselines' budget, population, batch size, scale and seed (search.py).
    The default rollout budget is the gradient path's, [optimizer] iterations x [batch]
    size; the default batch size is [batch] size."""
    sc = {
        "budget": s.budget,
        "population": default_population(dimension) if s.population is None else s.population,
        "batch_size": b.size if s.batch_size is None else s.batch_size,
        "sigma": s.sigma,
        "seed": s.seed,
        "rollouts": p.iterations * b.size if s.rollouts is None else s.rollouts,
        "seconds": s.seconds,
    }
    if p.method == "cmaes" and sc["population"] < 2:
        raise ScenarioError(f"[search] population: CMA-ES needs at least 2, got {sc['population']}")
    step = (sc["population"] + 1) * sc["batch_size"]
    if p.method != "adam" and s.budget == "rollouts" and sc["rollouts"] < step:
        raise ScenarioError(
            f"[search] rollouts: {sc['rollouts']} is less than one step, (population + 1) x batch_size = {step}"
        )
    if s.budget == "seconds" and s.seconds is None:
        raise ScenarioError('[search] seconds: required with budget = "seconds"')
    return sc


#: reverse mode in the vmap layout keeps about this many state-sized residuals per
#: rollout and step (measured: 11.3 GB peak for 1024 rollouts x 1000 RK4 steps of the
#: arm's 64-float state, 22 states' worth; benchmarks/results/commands.md)
VMAP_RESIDUALS = 24


def check_tune_memory(cfg: dict, base: Scenario) -> None:
    """Refuse a training batch (every rollout keeps its state at every step for
    reverse mode, `jaxadapt.engine.simulate_lockstep`) or a validation chunk above
    the memory limit (`jaxadapt.limits`)."""
    n, m = base.design.A.shape[0], base.design.C.shape[0]
    p = np.asarray(base.initial.plant).shape[0]
    b, ic, oc, vc = cfg["batch"], cfg["integrator"], cfg["objective"], cfg["validate"]
    state = limits.state_size(n, m, p, ic["realisation"])
    trace = limits.trace_size(n, m)
    count = limits.save_count(oc["t1"], oc["save_dt"], "[objective] t1, save_dt")
    # reverse mode through the engine's lockstep steps keeps every step's input state
    # (and every saved time's), and holds one state-sized cotangent per rollout; the
    # vmap layout keeps each step's residuals too. Checkpointed, it keeps the state at
    # the saved times and one save interval's steps at a time.
    steps = int(round(oc["t1"] / ic["dt"]))
    per_step = state * (VMAP_RESIDUALS if ic["batching"] == "vmap" else 1)
    if ic["checkpoint"]:
        interval = max(1, int(round(oc["save_dt"] / ic["dt"])))
        kept = (count + 2) * state + (interval + 2) * per_step
    else:
        kept = (steps + count + 2) * per_step
    train_bytes = b["size"] * (kept + 2 * count * trace) * limits.ITEM
    limits.check_memory(
        train_bytes, f"a training batch ({b['size']} rollouts x {steps:,} steps of dt)", "[batch] size, [integrator] dt"
    )
    count = limits.save_count(vc["t1"], oc["save_dt"], "[validate] t1, [objective] save_dt")
    limits.check_memory(
        vc["chunk"] * count * trace * limits.ITEM * 2,
        f"a validation chunk ({vc['chunk']} rollouts x {count:,} save times)",
        "[validate] chunk, t1",
    )
