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

`SweepFile` (pydantic, `jaxadapt.schema`) holds every key's type, default and range,
the scenario tables' too; the code here checks what depends on the merged scenario
(the start's size, the plant's uncertain parameters, the q0 kind's keys). Everything is
validated before anything runs; errors are `SweepFileError`s that name the field, e.g.
"[sample] percent: must be non-negative, got -5.0". docs/sweeps.md documents every key.
"""

import copy
import dataclasses
import hashlib
import itertools
import math
import re
from pathlib import Path
from typing import Annotated, Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from pydantic import BeforeValidator, Field

from .. import limits
from ..errors import SweepFileError, raises
from ..files import table_sha256
from ..scenario import PartialScenario, Scenario, ScenarioError, Simulation, from_dict, read_toml, to_toml
from ..schema import (
    MAX_STEPS_LIMIT,
    Angle,
    Count,
    File,
    FilePath,
    Integer,
    NonNegative,
    Positive,
    Seed,
    Table,
    Text,
    choice,
    fail,
    names,
    number,
    parse,
    tagged,
)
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

_NAME = re.compile(r"^[A-Za-z0-9_-]+$")


class SweepSection(Table):
    """[sweep]: the samples, their seed, how they run and are stored."""

    base: FilePath | None = Field(
        None, description="the base scenario, relative to the sweep file (default: the defaults)"
    )
    n: Count | None = Field(
        None, description='samples per case; derived from the grid/points for q0 = "grid" | "points"'
    )
    seed: Seed = 0
    chunk: Count = Field(256, description="rollouts per stored chunk (the unit of --resume)")
    lanes: Count | None = Field(
        None, description='rollouts at once per device; default 128, 16 with engine = "diffrax"'
    )
    engine: choice(*ENGINES) = Field("unrolled", description='"unrolled" (jaxadapt.engine) or "diffrax", the reference')
    controllers: tagged(
        lambda v: "one" if isinstance(v, str) else "many",
        {"one": choice(*CONTROLLERS), "many": names(*CONTROLLERS)},
    ) = ["adaptive"]
    trajectories: number(nonnegative=True, integer=True) = Field(
        0, description="downsampled traces of the first samples"
    )
    trajectory_dt: Positive = 0.1
    steps_per_second: Positive = Field(500.0, description="max_steps = this x t1 unless the scenario sets max_steps")
    title: Text | None = None


class Sample(Table):
    """[sample]: what varies from sample to sample (q0* keys set the plant's start)."""

    q0: choice(*Q0_KINDS) = "base"
    q0_low: list[Angle] = Field(None, description='uniform, grid: the box\'s corner; numbers or e.g. "-pi/3"')
    q0_high: list[Angle] = None
    q0_num: tagged(lambda v: "each" if isinstance(v, list) else "all", {"all": Integer, "each": list[Integer]}) = Field(
        None, description="grid: points along each coordinate (an integer: along every one)"
    )
    q0_points: list[list[Angle]] = Field(None, description="points: the starts")
    percent: number(nonnegative=True, below=100, hint="a parameter would reach zero") = Field(
        0.0, description="the uncertain parameters each x U(1 - p/100, 1 + p/100)"
    )
    parameters: list[Text] | None = Field(None, description="which uncertain parameters (default: all)")
    spread_B_hat: NonNegative = 0.0
    spread_G_hat: NonNegative = 0.0
    spread_K: NonNegative = 0.0


class CaseTable(Table):
    """[cases.NAME]: one base scenario of the sweep, merged over [scenario] and [sample]."""

    scenario: PartialScenario = Field(default_factory=PartialScenario)
    sample: Sample = Field(default_factory=Sample)
    title: Text = None

    @classmethod
    def note(cls, key):
        return f" (merged with [{key}])" if key in ("scenario", "sample") else ""


def _some(cases):
    if not isinstance(cases, dict) or not cases:
        fail("expected at least one [cases.NAME] table")
    return cases


class SweepFile(File):
    """A sweep file (`jaxadapt sweep`): docs/sweeps.md."""

    command = "sweep"

    sweep: SweepSection = Field(default_factory=SweepSection)
    sample: Sample = Field(default_factory=Sample)
    scenario: PartialScenario = Field(default_factory=PartialScenario)
    cases: Annotated[dict[str, CaseTable], BeforeValidator(_some)] = Field(
        None, description="several base scenarios in one sweep (default: one, named default)"
    )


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


def _vector(value: list, where: str, d: int, stem: str) -> np.ndarray:
    """d numbers (the plant's start: an arm's q(0), a linear plant's x(0))."""
    if len(value) != d:
        names = ", ".join(f"{stem}{i + 1}" for i in range(d))
        raise ScenarioError(f"{where}: expected {'two' if d == 2 else d} values ({names}), got {value!r}")
    return np.array(value)


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


#: the keys each q0 kind uses
Q0_KEYS = {
    "base": (),
    "uniform": ("q0_low", "q0_high"),
    "grid": ("q0_low", "q0_high", "q0_num"),
    "points": ("q0_points",),
}


def _sample_settings(sample: Sample, where: str, scenario: Scenario) -> tuple[dict, Sampler, int | None]:
    """Check a [sample] table against `scenario`'s plant; returns (settings, sampler,
    number of q0 points or None). q0 keys set the plant's `start` (d numbers)."""
    plant = scenario.plant
    d = plant.start_size(scenario.design.A.shape[0], scenario.design.C.shape[0])
    stem = plant.coordinate
    uncertain = [f.name for f in plant.parameters if f.uncertain]
    kind = sample.q0
    needs = Q0_KEYS[kind]
    for key in ("q0_low", "q0_high", "q0_num", "q0_points"):
        if key in sample.model_fields_set and key not in needs:
            raise ScenarioError(f"{where} {key}: not used by q0 = {kind!r} (it uses {', '.join(needs) or 'no keys'})")
        if key not in sample.model_fields_set and key in needs:
            raise ScenarioError(f"{where} {key}: required for q0 = {kind!r}")
    s: dict[str, Any] = {"q0": kind}
    grid = low = high = None
    if kind in ("uniform", "grid"):
        low = _vector(sample.q0_low, f"{where} q0_low", d, stem)
        high = _vector(sample.q0_high, f"{where} q0_high", d, stem)
        if np.any(low > high):
            raise ScenarioError(f"{where} q0_high: must not be below q0_low, got {high.tolist()} < {low.tolist()}")
        s.update(q0_low=low.tolist(), q0_high=high.tolist())
    if kind == "grid":
        num = sample.q0_num if isinstance(sample.q0_num, list) else [sample.q0_num] * d
        if len(num) != d:
            axes = ", ".join(f"{stem}{i + 1}" for i in range(d))
            raise ScenarioError(
                f"{where} q0_num: expected an integer or {'two' if d == 2 else d} (points along {axes}), got {num!r}"
            )
        for i, v in enumerate(num):
            if v <= 0:
                raise ScenarioError(
                    f"{where} q0_num[{i}]: empty grid, need at least one point along {stem}{i + 1}, got {v}"
                )
            if v == 1 and low[i] != high[i]:
                raise ScenarioError(f"{where} q0_num[{i}]: one point along {stem}{i + 1} needs q0_low = q0_high")
        if math.prod(num) > MAX_GRID:
            raise ScenarioError(f"{where} q0_num: {math.prod(num):,} grid points, more than {MAX_GRID:,}")
        axes = [np.linspace(low[i], high[i], num[i]) for i in range(d)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, d)  # the first coordinate varies slowest
        s["q0_num"] = num
    if kind == "points":
        if not sample.q0_points:
            raise ScenarioError(f"{where} q0_points: empty, need at least one start")
        grid = np.stack([_vector(p, f"{where} q0_points[{i}]", d, stem) for i, p in enumerate(sample.q0_points)])
        s["q0_points"] = grid.tolist()
    if kind == "points":
        starts = [(f"q0_points[{i}]", p) for i, p in enumerate(grid)]
    elif low is not None:  # a box: its corners (the output is linear in the start for the shipped plants)
        corners = itertools.product(*zip(low, high))
        starts = [("q0_low, q0_high", np.array(c)) for c in corners]
    else:
        starts = []
    base = jnp.asarray(scenario.initial.plant)
    y_max = scenario.integrator.y_max
    for key, start in starts:
        y0 = float(np.max(np.abs(np.asarray(plant.output(plant.with_start(base, jnp.asarray(start, base.dtype)))))))
        if not y0 <= y_max:
            raise ScenarioError(
                f"{where} {key}: the start {np.round(start, 6).tolist()} has |y| = {y0:g}, beyond [simulation] "
                f"y_max = {y_max:g}: its rollouts would stop as diverged at t = 0"
            )
    params = uncertain if sample.parameters is None else sample.parameters
    if not params or any(p not in uncertain for p in params):
        raise ScenarioError(f"{where} parameters: expected a non-empty list from {uncertain}, got {params!r}")
    if len(set(params)) != len(params):
        raise ScenarioError(f"{where} parameters: repeated names in {params!r}")
    s.update(percent=sample.percent, parameters=list(params))
    s.update(spread_B_hat=sample.spread_B_hat, spread_G_hat=sample.spread_G_hat, spread_K=sample.spread_K)
    sampler = Sampler(
        q0_grid=None if grid is None else jnp.asarray(grid),
        q0_low=None if kind != "uniform" else jnp.asarray(low),
        q0_high=None if kind != "uniform" else jnp.asarray(high),
        perturb=sample.percent / 100.0,
        perturb_keys=tuple(params),
        spread_B_hat=sample.spread_B_hat,
        spread_G_hat=sample.spread_G_hat,
        spread_K=sample.spread_K,
    )
    return s, sampler, None if grid is None else grid.shape[0]


def _layout(scenario: Scenario) -> tuple:
    return scenario.plant.kind, scenario.design.A.shape[0], scenario.design.C.shape[0]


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
        t1 = sim.get("t1", Simulation.model_fields["t1"].default)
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
    file = parse(SweepFile, raw, SweepFileError)
    sw = file.sweep
    hashes = {"config": table_sha256(raw)}
    if path is not None:
        hashes["sweep"] = {"path": str(path), "sha256": sha256(path)}
    base_raw: dict = {}
    if sw.base is not None:
        base_path = Path(base_dir) / sw.base
        base_raw, _ = read_toml(base_path, "[sweep] base")
        hashes["base"] = {"path": str(base_path), "sha256": sha256(base_path), "config_sha256": table_sha256(base_raw)}
    controllers = [sw.controllers] if isinstance(sw.controllers, str) else sw.controllers
    cases = []
    for cname, craw in raw.get("cases", {"default": {}}).items():
        where = f"[cases.{cname}]"
        if not _NAME.match(cname):
            raise ScenarioError(f"{where}: case names may use letters, digits, '_' and '-' only")
        if twin := next((c.name for c in cases if c.name.casefold() == cname.casefold()), None):
            raise ScenarioError(
                f"{where}: differs from [cases.{twin}] only in case; their files would be one on a "
                "case-insensitive file system (macOS, Windows)"
            )
        case = file.cases[cname] if file.cases else CaseTable()
        swhere = "[sample]" if "sample" not in craw else f"[cases.{cname}.sample] (merged with [sample])"
        merged = _merge(_merge(base_raw, raw.get("scenario", {})), craw.get("scenario", {}))
        swhere_sc = "[scenario]" if "scenario" not in craw else f"[cases.{cname}.scenario] (merged with [scenario])"
        if sw.base is not None:  # the value may be the base file's
            swhere_sc += f" (over [sweep] base {sw.base})"
        scenario, merged = _build_scenario(merged, swhere_sc, sw.steps_per_second)
        if cases and _layout(cases[0].scenario) != _layout(scenario):
            raise ScenarioError(
                f"{swhere_sc} [plant] kind: every case of a sweep needs the same plant kind and sizes "
                f"(one table), got {_layout(scenario)} and {_layout(cases[0].scenario)}"
            )
        sample = Sample.model_validate(_merge(raw.get("sample", {}), craw.get("sample", {})))
        settings, sampler, count = _sample_settings(sample, swhere, scenario)
        if count is not None:
            if sw.n is not None and sw.n != count:
                raise ScenarioError(f"[sweep] n: q0 = {settings['q0']!r} defines {count} samples, got n = {sw.n}")
            n = count
        elif sw.n is None:
            raise ScenarioError(f"[sweep] n: required (the number of samples) for q0 = {settings['q0']!r}")
        else:
            n = sw.n
        title = case.title if case.title is not None else cname if file.cases else sw.title or name
        cases.append(Case(cname, title, scenario, merged, sampler, settings, n))
    spec = SweepSpec(
        path=None if path is None else Path(path),
        name=name,
        title=sw.title or name,
        seed=sw.seed,
        chunk=sw.chunk,
        lanes=DEFAULT_LANES[sw.engine] if sw.lanes is None else sw.lanes,
        engine=sw.engine,
        lanes_given=sw.lanes is not None,
        controllers=tuple(controllers),
        trajectories=sw.trajectories,
        trajectory_dt=sw.trajectory_dt,
        cases=tuple(cases),
        hashes=hashes,
    )
    check_sweep_memory(spec, 1)
    return spec


def check_engine(spec: SweepSpec) -> None:
    """Refuse a fixed step longer than a case's save interval on the streaming engine,
    which folds at most one saved time into each step (`jaxadapt.engine.simulate_batch`).
    Checked once the engine is final (`run_sweep`, the command line's `--engine`)."""
    if spec.engine == "diffrax":
        return
    for case in spec.cases:
        dt, ts = case.scenario.integrator.dt, np.asarray(case.scenario.ts)
        if dt is not None and ts.shape[0] > 1 and dt > float(np.min(np.diff(ts))) * (1 + 1e-9):
            raise SweepFileError(
                f"[simulation] dt (case {case.name}): {dt:g} s is longer than the save interval "
                f"{float(np.min(np.diff(ts))):g} s, and the sweep's engine folds at most one saved time "
                "into a step; use dt <= save_dt, or --engine diffrax"
            )


#: copies of a queued rollout's state and row the streaming engine holds (its inputs,
#: the queue, the outputs, the host copy: a sweep with lanes = 100,000 on 2 devices peaked
#: at 18.6 GB, 3.5 copies)
ENGINE_COPIES = 4
#: copies of the table held at the end (the rows, the columns, the CSV text)
TABLE_COPIES = 4


def check_sweep_memory(spec: SweepSpec, devices: int) -> None:
    """Refuse a sweep whose table, kept trajectories or in-flight batch exceed the
    memory limit (`jaxadapt.limits`). In flight: on the "diffrax" engine `lanes`
    rollouts per device, each saving its trace at every save time; on the
    streaming engine a queue of `QUEUE_LANES` x `lanes` rollouts per device, each
    its state and row in a few copies (`ENGINE_COPIES`)."""
    from .runner import QUEUE_LANES
    from .store import RESULTS, columns

    for case in spec.cases:
        sc = case.scenario
        n, m = sc.design.A.shape[0], sc.design.C.shape[0]
        per_time = limits.trace_size(n, m) * limits.ITEM * 2  # the buffer and a copy
        t1 = float(sc.ts[-1])
        if getattr(spec, "engine", "diffrax") == "diffrax":
            where = f"[sweep] lanes = {spec.lanes} x {devices} device(s), [simulation] save_dt (case {case.name})"
            batch = spec.lanes * devices * len(sc.ts)
            limits.check_memory(batch * per_time, f"the batch in flight ({batch:,} saved rollout-times)", where)
        else:
            p = np.asarray(sc.initial.plant).shape[0]
            per_rollout = limits.state_size(n, m, p, sc.design.realisation) + len(RESULTS) + 3 * n * m
            queued = spec.lanes * QUEUE_LANES * devices
            limits.check_memory(
                ENGINE_COPIES * queued * per_rollout * limits.ITEM,
                f"the engine's queues ({queued:,} rollouts of {per_rollout} values)",
                f"[sweep] lanes = {spec.lanes} x {devices} device(s) (case {case.name})",
            )
        if spec.trajectories:
            count = limits.save_count(t1, spec.trajectory_dt, "[sweep] trajectory_dt")
            kept = min(spec.trajectories, case.n) * count
            limits.check_memory(
                kept * per_time,
                f"the kept trajectories ({kept:,} rollout-times)",
                f"[sweep] trajectories, trajectory_dt (case {case.name})",
            )
    width = len(columns(spec))
    limits.check_memory(
        TABLE_COPIES * spec.total * width * limits.ITEM,
        f"the table ({spec.total:,} rows of {width} columns)",
        "[sweep] n (or [cases.NAME] n, the grid's size)",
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
