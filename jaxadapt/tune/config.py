"""Tune files (TOML): schema, defaults, validation, and the `Problem` they describe.

Like scenario files, every key is listed in `SCHEMA`; an unknown section or key,
a wrong type or an out-of-range value raises `ScenarioError` naming the field.
"""

import dataclasses
import hashlib
import math
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import limits
from ..errors import TuneFileError, raises
from ..filters import REALISATIONS
from ..regulator import SWITCHES
from ..scenario import MAX_MAGNITUDE, MAX_STEPS_LIMIT, SEED_LIMIT, Scenario, ScenarioError, check_keys, load, read_toml
from ..scenario import number as _number
from ..simulate import BATCHINGS, SOLVERS, Integrator, save_times
from ..sweep.samplers import Sampler
from .hurwitz import MARGIN
from .objective import SATURATIONS, Objective, check_output_matrix
from .params import FULL_LEAVES, TRAINABLE, Tunable, filter_spec, tunable_from_scenario

REQUIRED = object()
SCHEMA: dict[str, dict[str, Any]] = {
    "problem": {"base": REQUIRED},
    "tunable": {
        "train": ["observer_poles", "reference_poles", "gamma_theta", "gamma_k", "sigma0", "K0"],
        "observer_poles": None,  # n poles; None: -3, -4, ..., -(n + 2) (the paper's for n = 4)
        "reference_poles": None,  # n poles; None: -3 each
        "hurwitz_margin": MARGIN,
    },
    "batch": {
        "size": 64,
        "seed": 1,
        "resample": True,
        "q0_low": None,
        "q0_high": None,
        "perturb": 0.3,
        "spread_B_hat": 0.2,
        "spread_G_hat": 0.2,
        "spread_K": 0.2,
    },
    "objective": {
        "t1": 10.0,
        "save_dt": 0.05,
        "rho": 1e-4,
        "cvar_alpha": 0.0,
        "settle_weight": 1.0,
        "settle_tol": 0.05,
        "settle_window": 0.2,
        "fall_weight": 10.0,
        "cost_cap": 10.0,
        "certificate_weight": 0.0,
        "saturation": "tanh",
        "barrier_weight": 0.0,
        "barrier_angle": 1.0,
    },
    "integrator": {
        "solver": "rk4",
        "rtol": 1e-6,
        "atol": 1e-8,
        "dt": 0.01,
        "max_steps": 4000,
        "y_max": math.pi,
        "state_max": 1e4,
        "realisation": "reduced",
        "batching": "vmap",
    },
    "optimizer": {
        "method": "adam",
        "iterations": 60,
        "learning_rate": 0.05,
        "schedule": "cosine",
        "warmup": 5,
        "clip_norm": 1.0,
    },
    "search": {
        "budget": "rollouts",
        "rollouts": None,
        "seconds": None,
        "population": None,
        "batch_size": None,
        "sigma": 0.3,
        "seed": 0,
    },
    "validate": {
        "size": 512,
        "seed": 1000,
        "t1": None,
        "switches": ["continuous", "hard"],
        "rtol": 1e-8,
        "atol": 1e-10,
        "max_steps": 100_000,
        "chunk": 128,
        "cvar_alpha": 0.8,
    },
}
SCHEDULES = ("constant", "cosine")
#: "adam": the gradient path (train.py); "random", "cmaes": the baselines (search.py)
METHODS = ("adam", "random", "cmaes")
#: the resource a baseline is given as much of as the gradient path
BUDGETS = ("rollouts", "seconds")


def default_population(dimension: int) -> int:
    """CMA-ES's default population size, 4 + floor(3 ln d) (Hansen), for both baselines."""
    return 4 + int(math.floor(3 * math.log(dimension)))


@dataclasses.dataclass(frozen=True)
class Problem:
    """A validated tune file."""

    path: Path
    config: dict  # every value, defaults filled in
    fingerprint: str  # of the file and its base scenario: a checkpoint belongs to one problem
    base: Scenario
    tunable: Tunable  # the defaults, as unconstrained leaves
    spec: Tunable  # which leaves train
    sampler: Sampler
    objective: Objective
    integrator: Integrator
    ts: np.ndarray

    def batch_indices(self, iteration: int) -> np.ndarray:
        """Indices of the training batch of `iteration` (a fresh batch each iteration
        when `resample`, else the same one)."""
        n = self.config["batch"]["size"]
        start = iteration * n if self.config["batch"]["resample"] else 0
        return np.arange(start, start + n)


def _where(section, key):
    return f"[{section}] {key}"


def _vector(v, where, n):
    try:
        a = np.array(v, dtype=float)
    except (TypeError, ValueError):
        raise ScenarioError(f"{where}: expected {n} numbers") from None
    if a.shape != (n,) or not np.all(np.isfinite(a)) or np.any(np.abs(a) > MAX_MAGNITUDE):
        raise ScenarioError(f"{where}: expected {n} finite numbers of magnitude at most {MAX_MAGNITUDE:g}, got {v!r}")
    return a


def _choice(v, where, options):
    if v not in options:
        raise ScenarioError(f"{where}: must be one of {list(options)}, got {v!r}")
    return v


@raises(TuneFileError)
def load_problem(path) -> Problem:
    path = Path(path)
    raw, text = read_toml(path)
    return from_dict(raw, path.parent, path=path, text=text)


@raises(TuneFileError)
def from_dict(raw: dict, root=".", path=None, text=None) -> Problem:
    """Validate a tune file given as nested dicts; `base` is relative to `root`."""
    check_keys(raw, SCHEMA)
    get = lambda s, k: raw.get(s, {}).get(k, SCHEMA[s][k])  # noqa: E731
    cfg = {s: {} for s in SCHEMA}

    base_path = get("problem", "base")
    if base_path is REQUIRED:
        raise ScenarioError("[problem] base: required (the base scenario file)")
    if not isinstance(base_path, str):
        raise ScenarioError(f"[problem] base: expected a path, got {base_path!r}")
    resolved = (Path(root) / base_path).resolve()
    try:
        base = load(resolved)
    except ScenarioError as e:
        raise ScenarioError(f"[problem] base: {e}") from None
    if base.nominal is None:
        raise ScenarioError(
            f"[problem] base: tuning needs a plant with a nominal model (an arm), not kind {base.plant.kind!r}"
        )
    try:
        check_output_matrix(base.design.C)
    except ValueError as e:
        raise ScenarioError(f"[problem] base: {e}") from None
    cfg["problem"]["base"] = base_path

    # ---- tunable
    train = get("tunable", "train")
    if not isinstance(train, list) or not all(isinstance(x, str) for x in train):
        raise ScenarioError(f"[tunable] train: expected a list of names out of {list(TRAINABLE)}")
    for name in train:
        if name not in TRAINABLE:
            raise ScenarioError(f"[tunable] train: unknown leaf {name!r} (known: {', '.join(TRAINABLE)})")
    if not train:
        raise ScenarioError("[tunable] train: name at least one leaf")
    for full, poles in FULL_LEAVES.items():
        if full in train and poles in train:
            raise ScenarioError(f"[tunable] train: {full} replaces {poles}; train one of them, not both")
    margin = _number(get("tunable", "hurwitz_margin"), "[tunable] hurwitz_margin", positive=True)
    poles = {}
    for key in ("observer_poles", "reference_poles"):
        n = base.design.A.shape[0]
        default = [-3.0 - i for i in range(n)] if key == "observer_poles" else [-3.0] * n
        poles[key] = _vector(default if get("tunable", key) is None else get("tunable", key), _where("tunable", key), n)
        if np.any(poles[key] >= 0):
            raise ScenarioError(f"{_where('tunable', key)}: must be negative")
    cfg["tunable"] = {"train": list(train), **{k: v.tolist() for k, v in poles.items()}, "hurwitz_margin": margin}

    # ---- integrator (training)
    ic = cfg["integrator"]
    ic["solver"] = _choice(get("integrator", "solver"), "[integrator] solver", sorted(SOLVERS))
    ic["rtol"] = _number(get("integrator", "rtol"), "[integrator] rtol", positive=True)
    ic["atol"] = _number(get("integrator", "atol"), "[integrator] atol", positive=True)
    # the gradient runs through the engine's lockstep integration: fixed steps, with
    # every saved time on the step grid (docs/tuning.md)
    ic["dt"] = _number(get("integrator", "dt"), "[integrator] dt", positive=True)
    ic["max_steps"] = _number(
        get("integrator", "max_steps"), "[integrator] max_steps", positive=True, integer=True, below=MAX_STEPS_LIMIT
    )
    ic["y_max"] = _number(get("integrator", "y_max"), "[integrator] y_max", positive=True)
    ic["state_max"] = _number(get("integrator", "state_max"), "[integrator] state_max", positive=True)
    ic["realisation"] = _choice(get("integrator", "realisation"), "[integrator] realisation", REALISATIONS)
    ic["batching"] = _choice(get("integrator", "batching"), "[integrator] batching", BATCHINGS)
    try:
        tunable = tunable_from_scenario(
            base,
            poles["observer_poles"],
            poles["reference_poles"],
            switch="continuous",
            realisation=ic["realisation"],
            full=[x for x in train if x in FULL_LEAVES],
            margin=margin,
        )
    except ValueError as e:
        raise ScenarioError(f"[tunable] {e}") from None

    # ---- batch
    bc = cfg["batch"]
    bc["size"] = _number(get("batch", "size"), "[batch] size", positive=True, integer=True)
    bc["seed"] = _number(get("batch", "seed"), "[batch] seed", nonnegative=True, integer=True, below=SEED_LIMIT)
    if not isinstance(get("batch", "resample"), bool):
        raise ScenarioError(f"[batch] resample: expected true or false, got {get('batch', 'resample')!r}")
    bc["resample"] = get("batch", "resample")
    d = base.plant.start_size(base.design.A.shape[0], base.design.C.shape[0])
    lo = _vector([-0.5] * d if get("batch", "q0_low") is None else get("batch", "q0_low"), "[batch] q0_low", d)
    hi = _vector([0.5] * d if get("batch", "q0_high") is None else get("batch", "q0_high"), "[batch] q0_high", d)
    if np.any(hi < lo):
        raise ScenarioError("[batch] q0_high: must not be below q0_low")
    bc["q0_low"], bc["q0_high"] = lo.tolist(), hi.tolist()
    bc["perturb"] = _number(get("batch", "perturb"), "[batch] perturb", nonnegative=True, below=1.0)
    for key in ("spread_B_hat", "spread_G_hat", "spread_K"):
        bc[key] = _number(get("batch", key), f"[batch] {key}", nonnegative=True)
    uncertain = tuple(f.name for f in base.plant.parameters if f.uncertain)
    sampler = Sampler(
        q0_low=jnp.asarray(lo),
        q0_high=jnp.asarray(hi),
        perturb=bc["perturb"],
        perturb_keys=uncertain,
        spread_B_hat=bc["spread_B_hat"],
        spread_G_hat=bc["spread_G_hat"],
        spread_K=bc["spread_K"],
    )

    # ---- objective
    oc = cfg["objective"]
    oc["t1"] = _number(get("objective", "t1"), "[objective] t1", positive=True)
    oc["save_dt"] = _number(get("objective", "save_dt"), "[objective] save_dt", positive=True)
    per_save = oc["save_dt"] / ic["dt"]
    if abs(per_save - round(per_save)) > 1e-9 * per_save or round(per_save) < 1:
        raise ScenarioError(
            f"[integrator] dt: must divide [objective] save_dt = {oc['save_dt']:g} into whole steps, got {ic['dt']:g}"
        )
    if oc["save_dt"] > oc["t1"]:
        raise ScenarioError(f"[objective] save_dt: must not exceed t1 = {oc['t1']}")
    per_t1 = oc["t1"] / oc["save_dt"]
    if abs(per_t1 - round(per_t1)) > 1e-9 * per_t1:
        raise ScenarioError(f"[objective] t1: must be a whole number of save_dt = {oc['save_dt']:g}, got {oc['t1']:g}")
    oc["cvar_alpha"] = _number(get("objective", "cvar_alpha"), "[objective] cvar_alpha", nonnegative=True, below=1.0)
    for key in ("rho", "settle_weight", "fall_weight", "certificate_weight", "barrier_weight"):
        oc[key] = _number(get("objective", key), f"[objective] {key}", nonnegative=True)
    for key in ("settle_tol", "cost_cap", "barrier_angle"):
        oc[key] = _number(get("objective", key), f"[objective] {key}", positive=True)
    oc["settle_window"] = _number(get("objective", "settle_window"), "[objective] settle_window", positive=True)
    if oc["settle_window"] > 1:
        raise ScenarioError("[objective] settle_window: a fraction of the horizon, at most 1")
    oc["saturation"] = _choice(get("objective", "saturation"), "[objective] saturation", SATURATIONS)
    objective = Objective(**{k: oc[k] for k in oc if k not in ("t1", "save_dt")})
    if oc["certificate_weight"] == 0 and any(x in train for x in ("Q", "mu")):
        raise ScenarioError(
            "[tunable] train: Q and mu act only through the certificate term; "
            "set [objective] certificate_weight > 0 or do not train them"
        )

    # ---- optimizer
    pc = cfg["optimizer"]
    pc["iterations"] = _number(get("optimizer", "iterations"), "[optimizer] iterations", positive=True, integer=True)
    pc["learning_rate"] = _number(get("optimizer", "learning_rate"), "[optimizer] learning_rate", positive=True)
    pc["schedule"] = _choice(get("optimizer", "schedule"), "[optimizer] schedule", SCHEDULES)
    pc["warmup"] = _number(get("optimizer", "warmup"), "[optimizer] warmup", nonnegative=True, integer=True)
    pc["clip_norm"] = _number(get("optimizer", "clip_norm"), "[optimizer] clip_norm", positive=True)
    pc["method"] = _choice(get("optimizer", "method"), "[optimizer] method", METHODS)
    spec = filter_spec(tunable, train)
    cfg["search"] = _search(get, pc, bc, _dimension(tunable, spec))

    # ---- validate
    vc = cfg["validate"]
    vc["size"] = _number(get("validate", "size"), "[validate] size", positive=True, integer=True)
    vc["seed"] = _number(get("validate", "seed"), "[validate] seed", nonnegative=True, integer=True, below=SEED_LIMIT)
    if vc["seed"] == bc["seed"]:
        raise ScenarioError("[validate] seed: must differ from [batch] seed (held-out rollouts)")
    t1 = get("validate", "t1")
    vc["t1"] = oc["t1"] if t1 is None else _number(t1, "[validate] t1", positive=True)
    switches = get("validate", "switches")
    if not isinstance(switches, list) or not switches:
        raise ScenarioError(f"[validate] switches: expected a non-empty list out of {list(SWITCHES)}")
    vc["switches"] = [_choice(s, "[validate] switches", SWITCHES) for s in switches]
    vc["rtol"] = _number(get("validate", "rtol"), "[validate] rtol", positive=True)
    vc["atol"] = _number(get("validate", "atol"), "[validate] atol", positive=True)
    vc["max_steps"] = _number(
        get("validate", "max_steps"), "[validate] max_steps", positive=True, integer=True, below=MAX_STEPS_LIMIT
    )
    vc["chunk"] = _number(get("validate", "chunk"), "[validate] chunk", positive=True, integer=True)
    vc["cvar_alpha"] = _number(get("validate", "cvar_alpha"), "[validate] cvar_alpha", nonnegative=True, below=1.0)

    check_tune_memory(cfg, base)
    integrator = Integrator(
        solver=ic["solver"],
        rtol=ic["rtol"],
        atol=ic["atol"],
        dt=ic["dt"],
        batching=ic["batching"],
        max_steps=ic["max_steps"],
        y_max=ic["y_max"],
        state_max=ic["state_max"],
    )
    base_text = resolved.read_text()
    fingerprint = hashlib.sha256(((text or repr(sorted(raw.items()))) + base_text).encode()).hexdigest()[:16]
    return Problem(
        path=Path(path) if path else Path(root),
        config=cfg,
        fingerprint=fingerprint,
        base=base,
        tunable=tunable,
        spec=spec,
        sampler=sampler,
        objective=objective,
        integrator=integrator,
        ts=save_times(oc["t1"], oc["save_dt"]),
    )


def _dimension(tunable: Tunable, spec: Tunable) -> int:
    """The number of raw numbers that train (the length of the baselines' search vector)."""
    return sum(int(np.size(x)) for x in jax.tree_util.tree_leaves(eqx.filter(tunable, spec)))


def _search(get, pc: dict, bc: dict, dimension: int) -> dict:
    """[search]: the baselines' budget, population, batch size, scale and seed (search.py).
    The default rollout budget is the gradient path's, [optimizer] iterations x [batch]
    size; the default batch size is [batch] size."""
    sc = {"budget": _choice(get("search", "budget"), "[search] budget", BUDGETS)}
    population = get("search", "population")
    sc["population"] = (
        default_population(dimension)
        if population is None
        else _number(population, "[search] population", positive=True, integer=True)
    )
    if pc["method"] == "cmaes" and sc["population"] < 2:
        raise ScenarioError(f"[search] population: CMA-ES needs at least 2, got {sc['population']}")
    size = get("search", "batch_size")
    sc["batch_size"] = bc["size"] if size is None else _number(size, "[search] batch_size", positive=True, integer=True)
    sc["sigma"] = _number(get("search", "sigma"), "[search] sigma", positive=True)
    sc["seed"] = _number(get("search", "seed"), "[search] seed", nonnegative=True, integer=True, below=SEED_LIMIT)
    rollouts = get("search", "rollouts")
    sc["rollouts"] = (
        pc["iterations"] * bc["size"]
        if rollouts is None
        else _number(rollouts, "[search] rollouts", positive=True, integer=True)
    )
    step = (sc["population"] + 1) * sc["batch_size"]
    if pc["method"] != "adam" and sc["budget"] == "rollouts" and sc["rollouts"] < step:
        raise ScenarioError(
            f"[search] rollouts: {sc['rollouts']} is less than one step, (population + 1) x batch_size = {step}"
        )
    seconds = get("search", "seconds")
    if sc["budget"] == "seconds" and seconds is None:
        raise ScenarioError('[search] seconds: required with budget = "seconds"')
    sc["seconds"] = None if seconds is None else _number(seconds, "[search] seconds", positive=True)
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
    # vmap layout keeps each step's residuals too
    steps = int(round(oc["t1"] / ic["dt"]))
    per_step = state * (VMAP_RESIDUALS if ic["batching"] == "vmap" else 1)
    train_bytes = b["size"] * ((steps + count + 2) * per_step + 2 * count * trace) * limits.ITEM
    limits.check_memory(
        train_bytes, f"a training batch ({b['size']} rollouts x {steps:,} steps of dt)", "[batch] size, [integrator] dt"
    )
    count = limits.save_count(vc["t1"], oc["save_dt"], "[validate] t1, [objective] save_dt")
    limits.check_memory(
        vc["chunk"] * count * trace * limits.ITEM * 2,
        f"a validation chunk ({vc['chunk']} rollouts x {count:,} save times)",
        "[validate] chunk, t1",
    )
