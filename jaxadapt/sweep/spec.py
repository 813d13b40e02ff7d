"""Sweep files (TOML): schema, validation, and the cases they define.

A sweep file names a base scenario (the schema of `jaxadapt simulate`), what
to sample around it, how many samples, one seed and a chunk size:

    [sweep]
    base = "../jaxadapt/scenarios/fig5.toml"   # relative to the sweep file
    n = 10000
    seed = 0
    chunk = 250
    controllers = ["adaptive", "frozen"]

    [sample]
    q0 = "uniform"                  # "base" | "uniform" | "grid" | "points"
    q0_low = ["-pi/3", "-pi/3"]
    q0_high = ["pi/3", "pi/3"]
    percent = 30                    # the plant's uncertain parameters (the arm: L1, L2, M1, M2)
                                    # each x U(1 - p/100, 1 + p/100)

    [scenario.simulation]           # inline overrides of the base scenario
    t1 = 20.0

    [cases.perturbed.scenario.plant] # optional: several cases in one sweep
    L1 = 0.7

Everything is validated before anything runs; errors are `ScenarioError`s that
name the field, e.g. "[sample] percent: must be non-negative, got -5.0".
docs/sweeps.md documents every key.
"""

import copy
import dataclasses
import hashlib
import json
import math
import re
from pathlib import Path
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .. import limits
from ..errors import SweepFileError, raises
from ..scenario import MAX_STEPS_LIMIT, SEED_LIMIT, Scenario, ScenarioError, _choice, from_dict, read_toml, to_toml
from ..scenario import SCHEMA as SCENARIO_SCHEMA
from ..scenario import number as _number
from .samplers import Sampler

#: "adaptive": the scenario as given; "frozen": gamma_theta = gamma_k = sigma0 = 0,
#: i.e. the fixed observer-based linear controller u = K(0) x_hat built from the
#: same initial estimates (issue 3, item 5)
CONTROLLERS = ("adaptive", "frozen")
Q0_KINDS = ("base", "uniform", "grid", "points")
#: "unrolled": jaxadapt.engine.simulate_batch, metrics folded in the integration;
#: "diffrax": jax.vmap(simulate) with a saved trace, the reference path
ENGINES = ("unrolled", "diffrax")
DEFAULT_LANES = {"unrolled": 128, "diffrax": 16}
#: the most grid points a q0 = "grid" sampling may define
MAX_GRID = 10**7

SWEEP_SCHEMA: dict[str, dict[str, Any]] = {
    "sweep": {
        "base": None,  # path of the base scenario, relative to the sweep file (None: the defaults)
        "n": None,  # samples per case; derived from the grid/points for q0 = "grid" | "points"
        "seed": 0,
        "chunk": 256,  # rollouts per stored chunk (resume granularity)
        "lanes": None,  # rollouts at once per device (fixes the compiled batch); default 128 unrolled, 16 diffrax
        "engine": "unrolled",  # "unrolled" (jaxadapt.engine) or "diffrax" (jax.vmap(simulate), the reference)
        "controllers": ["adaptive"],
        "trajectories": 0,  # downsampled trajectories of the first samples, as npz
        "trajectory_dt": 0.1,
        "steps_per_second": 500,  # max_steps = this x t1 unless the scenario sets max_steps
        "title": None,
    },
    "sample": {
        "q0": "base",
        "q0_low": None,
        "q0_high": None,
        "q0_num": None,
        "q0_points": None,
        "percent": 0.0,
        "parameters": None,  # the plant's uncertain parameters to perturb (None: all of them)
        "spread_B_hat": 0.0,
        "spread_G_hat": 0.0,
        "spread_K": 0.0,
    },
}
CASE_KEYS = ("scenario", "sample", "title")
_NAME = re.compile(r"^[A-Za-z0-9_-]+$")
_ANGLE = re.compile(r"^\s*([+-]?)\s*(\d+(?:\.\d*)?|\.\d+)?\s*\*?\s*pi\s*(?:/\s*(\d+(?:\.\d*)?))?\s*$")


@dataclasses.dataclass(frozen=True)
class Case:
    """One base scenario of a sweep with its sampler; `n` samples."""

    name: str
    title: str
    scenario: Scenario
    raw_scenario: dict  # the merged scenario dict that `scenario` was built from
    sampler: Sampler
    sample: dict  # the validated [sample] settings
    n: int


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A validated sweep: cases x controllers, each `n` samples in chunks."""

    path: Path | None
    name: str
    title: str
    seed: int
    chunk: int
    lanes: int
    engine: str
    lanes_given: bool  # [sweep] lanes set in the file (else the engine's default)
    controllers: tuple[str, ...]
    trajectories: int
    trajectory_dt: float
    cases: tuple[Case, ...]
    hashes: dict  # "config": sha256 of the parsed table; "sweep", "base": {path, sha256} of the files

    def with_engine(self, engine: str) -> "SweepSpec":
        """The same sweep on another engine (its default lanes, unless the file set them)."""
        lanes = self.lanes if self.lanes_given else DEFAULT_LANES[engine]
        return dataclasses.replace(self, engine=engine, lanes=lanes)

    def units(self):
        """(case, controller) pairs in table order."""
        return [(c, k) for c in self.cases for k in self.controllers]

    @property
    def total(self) -> int:
        return sum(c.n for c in self.cases) * len(self.controllers)


def sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@raises(SweepFileError)
def load_spec(path) -> SweepSpec:
    """Read and validate a sweep file."""
    path = Path(path)
    raw, _ = read_toml(path)
    return from_spec_dict(raw, path.parent, name=path.stem, path=path)


def angle(value, where) -> float:
    """A number, or a string such as "pi/2", "-pi/3", "2*pi/3", "0.25 pi"."""
    if isinstance(value, str):
        m = _ANGLE.match(value)
        if not m:
            raise ScenarioError(f'{where}: cannot read {value!r} as an angle (a number or e.g. "-pi/3")')
        sign, factor, denom = m.groups()
        x = (float(factor) if factor else 1.0) * math.pi / (float(denom) if denom else 1.0)
        if denom is not None and float(denom) == 0:
            raise ScenarioError(f"{where}: division by zero in {value!r}")
        return -x if sign == "-" else x
    return _number(value, where)


def _vector(value, where, d: int, stem: str, read=angle) -> np.ndarray:
    """d numbers (the plant's start: an arm's q(0), a linear plant's x(0))."""
    if not isinstance(value, list | tuple) or len(value) != d:
        names = ", ".join(f"{stem}{i + 1}" for i in range(d))
        raise ScenarioError(f"{where}: expected {'two' if d == 2 else d} values ({names}), got {value!r}")
    return np.array([read(v, f"{where}[{i}]") for i, v in enumerate(value)])


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _check_keys(table, known, where):
    if not isinstance(table, dict):
        raise ScenarioError(f"{where}: expected a table")
    for key in table:
        if key not in known:
            raise ScenarioError(f"{where} {key}: unknown key (known: {', '.join(known)})")


def _sample_settings(raw: dict, where: str, scenario: Scenario) -> tuple[dict, Sampler, int | None]:
    """Validate a [sample] table for `scenario`'s plant; returns (settings, sampler,
    number of q0 points or None). q0 keys set the plant's `start` (d numbers)."""
    plant = scenario.plant
    d = plant.start_size(scenario.design.A.shape[0], scenario.design.C.shape[0])
    stem = plant.coordinate
    vector = lambda value, w: _vector(value, w, d, stem)  # noqa: E731
    uncertain = [f.name for f in plant.parameters if f.uncertain]
    _check_keys(raw, SWEEP_SCHEMA["sample"], where)
    get = lambda k: raw.get(k, SWEEP_SCHEMA["sample"][k])  # noqa: E731
    f = lambda k: f"{where} {k}"  # noqa: E731
    kind = get("q0")
    if kind not in Q0_KINDS:
        raise ScenarioError(f"{f('q0')}: must be one of {list(Q0_KINDS)}, got {kind!r}")
    needs = {
        "base": (),
        "uniform": ("q0_low", "q0_high"),
        "grid": ("q0_low", "q0_high", "q0_num"),
        "points": ("q0_points",),
    }
    for key in ("q0_low", "q0_high", "q0_num", "q0_points"):
        if key in raw and key not in needs[kind]:
            raise ScenarioError(f"{f(key)}: not used by q0 = {kind!r} (it uses {', '.join(needs[kind]) or 'no keys'})")
        if key not in raw and key in needs[kind]:
            raise ScenarioError(f"{f(key)}: required for q0 = {kind!r}")
    s: dict[str, Any] = {"q0": kind}
    grid = None
    count = None
    low = high = None
    if kind in ("uniform", "grid"):
        low, high = vector(get("q0_low"), f("q0_low")), vector(get("q0_high"), f("q0_high"))
        if np.any(low > high):
            raise ScenarioError(f"{f('q0_high')}: must not be below q0_low, got {high.tolist()} < {low.tolist()}")
        s.update(q0_low=low.tolist(), q0_high=high.tolist())
    if kind == "grid":
        num = get("q0_num")
        num = [num] * d if isinstance(num, int) and not isinstance(num, bool) else num
        if not isinstance(num, list | tuple) or len(num) != d:
            axes = ", ".join(f"{stem}{i + 1}" for i in range(d))
            raise ScenarioError(
                f"{f('q0_num')}: expected an integer or {'two' if d == 2 else d} (points along {axes}), got {num!r}"
            )
        num = [_number(v, f"{f('q0_num')}[{i}]", integer=True) for i, v in enumerate(num)]
        for i, v in enumerate(num):
            if v <= 0:
                raise ScenarioError(
                    f"{f('q0_num')}[{i}]: empty grid, need at least one point along {stem}{i + 1}, got {v}"
                )
            if v == 1 and low[i] != high[i]:
                raise ScenarioError(f"{f('q0_num')}[{i}]: one point along {stem}{i + 1} needs q0_low = q0_high")
        if math.prod(num) > MAX_GRID:
            raise ScenarioError(f"{f('q0_num')}: {math.prod(num):,} grid points, more than {MAX_GRID:,}")
        axes = [np.linspace(low[i], high[i], num[i]) for i in range(d)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, d)  # the first coordinate varies slowest
        s["q0_num"] = num
    if kind == "points":
        pts = get("q0_points")
        if not isinstance(pts, list):
            raise ScenarioError(f"{f('q0_points')}: expected a list of starts ({d} values each)")
        if not pts:
            raise ScenarioError(f"{f('q0_points')}: empty, need at least one start")
        grid = np.stack([vector(p, f"{f('q0_points')}[{i}]") for i, p in enumerate(pts)])
        s["q0_points"] = grid.tolist()
    if grid is not None:
        count = grid.shape[0]
    percent = _number(get("percent"), f("percent"), nonnegative=True)
    if percent >= 100:
        raise ScenarioError(f"{f('percent')}: must be below 100 (a parameter would reach zero), got {percent}")
    params = uncertain if get("parameters") is None else get("parameters")
    if not isinstance(params, list) or not params or any(p not in uncertain for p in params):
        raise ScenarioError(f"{f('parameters')}: expected a non-empty list from {uncertain}, got {params!r}")
    if len(set(params)) != len(params):
        raise ScenarioError(f"{f('parameters')}: repeated names in {params!r}")
    s.update(percent=percent, parameters=list(params))
    for key in ("spread_B_hat", "spread_G_hat", "spread_K"):
        s[key] = _number(get(key), f(key), nonnegative=True)
    sampler = Sampler(
        q0_grid=None if grid is None else jnp.asarray(grid),
        q0_low=None if kind != "uniform" else jnp.asarray(low),
        q0_high=None if kind != "uniform" else jnp.asarray(high),
        perturb=percent / 100.0,
        perturb_keys=tuple(params),
        spread_B_hat=s["spread_B_hat"],
        spread_G_hat=s["spread_G_hat"],
        spread_K=s["spread_K"],
    )
    return s, sampler, count


def _layout(scenario: Scenario) -> tuple:
    return scenario.plant.kind, scenario.design.A.shape[0], scenario.design.C.shape[0]


def _scenario_dict(raw, where) -> dict:
    if not isinstance(raw, dict):
        raise ScenarioError(f"{where}: expected a table of scenario sections")
    for section, values in raw.items():
        if section not in SCENARIO_SCHEMA:
            raise ScenarioError(f"{where}: unknown section [{section}] (known: {', '.join(SCENARIO_SCHEMA)})")
        if not isinstance(values, dict):
            raise ScenarioError(f"{where}.{section}: expected a table")
    return raw


def _build_scenario(raw: dict, where: str, steps_per_second: float) -> tuple[Scenario, dict]:
    raw = copy.deepcopy(raw)
    if any(v != 0 for k, v in raw.get("random_init", {}).items() if k.startswith("spread")):
        raise ScenarioError(
            f"{where} [random_init]: a sweep draws initial estimates per sample; use [sample] spread_B_hat, "
            "spread_G_hat, spread_K instead"
        )
    raw.pop("random_init", None)
    sim = raw.setdefault("simulation", {})
    if "max_steps" not in sim:
        t1 = sim.get("t1", SCENARIO_SCHEMA["simulation"]["t1"])
        if isinstance(t1, int | float) and not isinstance(t1, bool) and math.isfinite(t1) and t1 > 0:
            steps = steps_per_second * t1
            if not steps < MAX_STEPS_LIMIT:
                raise ScenarioError(
                    f"{where} [simulation] t1: {t1!r} s at [sweep] steps_per_second = "
                    f"{steps_per_second:g} is {steps:.3g} steps, more than max_steps allows"
                )
            sim["max_steps"] = max(1000, int(math.ceil(steps)))
    try:
        scenario = from_dict(raw)
    except ScenarioError as e:
        raise ScenarioError(f"{where} {e}") from None
    return scenario, raw


@raises(SweepFileError)
def from_spec_dict(raw: dict, base_dir=".", *, name="sweep", path=None) -> SweepSpec:
    """Validate a sweep given as nested dicts (the parsed TOML); `base_dir` resolves `base`."""
    base_dir = Path(base_dir)
    for section in raw:
        if section not in ("sweep", "sample", "scenario", "cases"):
            raise ScenarioError(f"unknown section [{section}] (known: sweep, sample, scenario, cases)")
    sw = raw.get("sweep", {})
    _check_keys(sw, SWEEP_SCHEMA["sweep"], "[sweep]")
    get = lambda k: sw.get(k, SWEEP_SCHEMA["sweep"][k])  # noqa: E731
    hashes = {"config": hashlib.sha256(json.dumps(raw, sort_keys=True, default=str).encode()).hexdigest()}
    if path is not None:
        hashes["sweep"] = {"path": str(path), "sha256": sha256(path)}
    base_raw: dict = {}
    if get("base") is not None:
        if not isinstance(get("base"), str):
            raise ScenarioError(f"[sweep] base: expected a path, got {get('base')!r}")
        base_path = base_dir / get("base")
        base_raw, _ = read_toml(base_path, "[sweep] base")
        hashes["base"] = {"path": str(base_path), "sha256": sha256(base_path)}
    seed = _number(get("seed"), "[sweep] seed", nonnegative=True, integer=True, below=SEED_LIMIT)
    chunk = _number(get("chunk"), "[sweep] chunk", positive=True, integer=True)
    engine = _choice(get("engine"), "[sweep] engine", ENGINES)
    lanes = DEFAULT_LANES[engine] if get("lanes") is None else get("lanes")
    lanes = _number(lanes, "[sweep] lanes", positive=True, integer=True)
    trajectories = _number(get("trajectories"), "[sweep] trajectories", nonnegative=True, integer=True)
    trajectory_dt = _number(get("trajectory_dt"), "[sweep] trajectory_dt", positive=True)
    steps_per_second = _number(get("steps_per_second"), "[sweep] steps_per_second", positive=True)
    controllers = get("controllers")
    if isinstance(controllers, str):
        controllers = [controllers]
    if (
        not isinstance(controllers, list)
        or not controllers
        or any(c not in CONTROLLERS for c in controllers)
        or len(set(controllers)) != len(controllers)
    ):
        raise ScenarioError(
            f"[sweep] controllers: expected distinct names from {list(CONTROLLERS)}, got {controllers!r}"
        )
    n_given = None
    if get("n") is not None:
        n_given = _number(get("n"), "[sweep] n", positive=True, integer=True)

    sample_raw = raw.get("sample", {})
    scenario_raw = _scenario_dict(raw.get("scenario", {}), "[scenario]")
    cases_raw = raw.get("cases", {"default": {}})
    if not isinstance(cases_raw, dict) or not cases_raw:
        raise ScenarioError("[cases]: expected at least one [cases.NAME] table")
    cases = []
    for cname, craw in cases_raw.items():
        where = f"[cases.{cname}]"
        if not _NAME.match(cname):
            raise ScenarioError(f"{where}: case names may use letters, digits, '_' and '-' only")
        _check_keys(craw, CASE_KEYS, where)
        swhere = "[sample]" if "sample" not in craw else f"[cases.{cname}.sample] (merged with [sample])"
        if not isinstance(craw.get("sample", {}), dict):
            raise ScenarioError(f"[cases.{cname}.sample]: expected a table")
        merged = _merge(base_raw, scenario_raw)
        merged = _merge(merged, _scenario_dict(craw.get("scenario", {}), f"[cases.{cname}.scenario]"))
        swhere_sc = "[scenario]" if "scenario" not in craw else f"[cases.{cname}.scenario] (merged with [scenario])"
        scenario, merged = _build_scenario(merged, swhere_sc, steps_per_second)
        if cases and _layout(cases[0].scenario) != _layout(scenario):
            raise ScenarioError(
                f"{swhere_sc} [plant] kind: every case of a sweep needs the same plant kind and sizes "
                f"(one table), got {_layout(scenario)} and {_layout(cases[0].scenario)}"
            )
        settings, sampler, count = _sample_settings(_merge(sample_raw, craw.get("sample", {})), swhere, scenario)
        if count is not None:
            if n_given is not None and n_given != count:
                raise ScenarioError(f"[sweep] n: q0 = {settings['q0']!r} defines {count} samples, got n = {n_given}")
            n = count
        elif n_given is None:
            raise ScenarioError(f"[sweep] n: required (the number of samples) for q0 = {settings['q0']!r}")
        else:
            n = n_given
        title = craw.get("title", cname if "cases" in raw else (get("title") or name))
        if not isinstance(title, str):
            raise ScenarioError(f"{where} title: expected a string")
        cases.append(Case(cname, title, scenario, merged, sampler, settings, n))
    title = get("title") or name
    if not isinstance(title, str):
        raise ScenarioError("[sweep] title: expected a string")
    spec = SweepSpec(
        path=None if path is None else Path(path),
        name=name,
        title=title,
        seed=seed,
        chunk=chunk,
        lanes=lanes,
        engine=engine,
        lanes_given=get("lanes") is not None,
        controllers=tuple(controllers),
        trajectories=trajectories,
        trajectory_dt=trajectory_dt,
        cases=tuple(cases),
        hashes=hashes,
    )
    check_sweep_memory(spec, 1)
    return spec


def check_sweep_memory(spec: SweepSpec, devices: int) -> None:
    """Refuse a sweep whose kept trajectories or, on the "diffrax" engine, whose
    in-flight batch (`lanes` rollouts per device, each saving its trace at every
    save time) exceed the memory limit (`jaxadapt.limits`). The streaming engine
    keeps no trace."""
    for case in spec.cases:
        sc = case.scenario
        n, m = sc.design.A.shape[0], sc.design.C.shape[0]
        per_time = limits.trace_size(n, m) * limits.ITEM * 2  # the buffer and a copy
        t1 = float(sc.ts[-1])
        if getattr(spec, "engine", "diffrax") == "diffrax":
            where = f"[sweep] lanes = {spec.lanes} x {devices} device(s), [simulation] save_dt (case {case.name})"
            batch = spec.lanes * devices * len(sc.ts)
            limits.check_memory(batch * per_time, f"the batch in flight ({batch:,} saved rollout-times)", where)
        if spec.trajectories:
            count = limits.save_count(t1, spec.trajectory_dt, "[sweep] trajectory_dt")
            kept = min(spec.trajectories, case.n) * count
            limits.check_memory(
                kept * per_time,
                f"the kept trajectories ({kept:,} rollout-times)",
                f"[sweep] trajectories, trajectory_dt (case {case.name})",
            )


def controller_design(design, controller: str):
    """The design a controller runs: "frozen" switches adaptation off
    (gamma_theta = gamma_k = 0, and sigma0 = 0 so that K(t) = K(0) exactly)."""
    if controller == "adaptive":
        return design
    zero = lambda x: jnp.zeros_like(x)  # noqa: E731
    return eqx.tree_at(
        lambda d: (d.gamma_theta, d.gamma_k, d.sigma0),
        design,
        (zero(design.gamma_theta), zero(design.gamma_k), zero(design.sigma0)),
    )


def sample_scenario_dict(case: Case, controller: str, sample) -> dict:
    """A scenario (the schema of `jaxadapt simulate`) reproducing one drawn sample:
    its plant, initial state, initial estimates and controller. `sample` is a `Sample`
    for one index (from `draw`)."""
    raw = copy.deepcopy(case.raw_scenario)
    plant = raw.setdefault("plant", {})
    for k, v in sample.plant.uncertain().items():
        plant[k] = np.asarray(v).tolist()
    plant.update(
        {k: np.asarray(v).tolist() for k, v in sample.plant.initial_values(np.asarray(sample.initial.plant)).items()}
    )
    obs = raw.setdefault("observer", {})
    ctl = raw.setdefault("controller", {})
    obs["B_hat_init"] = np.asarray(sample.initial.B_hat).tolist()
    obs["G_hat_init"] = np.asarray(sample.initial.G_hat).tolist()
    ctl["K_init"] = np.asarray(sample.initial.K).tolist()
    if not isinstance(obs.get("x_hat_init"), str):
        obs["x_hat_init"] = np.asarray(sample.initial.x_hat).tolist()
    if controller == "frozen":
        obs["gamma"], ctl["gamma"], ctl["sigma0"] = 0.0, 0.0, 0.0
    return raw


def sample_scenario_toml(case: Case, controller: str, sample) -> str:
    """`sample_scenario_dict` as a scenario file for `jaxadapt simulate`."""
    return to_toml(sample_scenario_dict(case, controller, sample))
