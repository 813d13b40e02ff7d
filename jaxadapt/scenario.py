"""Scenario files (TOML): their model, defaults, validation, and the `Scenario` they build.

`ScenarioFile` (pydantic, `jaxadapt.schema`) holds every section and key with its
type, default and range; the [plant] table is generated per plant kind from the plant
class's declaration. `from_dict` then checks what needs several fields (shapes from
the observer's n and m, observability, Hurwitz matrices, the SPR construction, the
save grid's memory) and builds the plant, design and initial state. Every error is a
`ScenarioError` naming the field (`[section] key: ...`).
"""

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any, ClassVar, Literal

import jax
import jax.numpy as jnp
import numpy as np
from pydantic import Field, create_model

from .assemble import Design, Initial, perturb_estimates
from .design import matching_gain, place_observer_poles, plant_truth, spr_pair
from .errors import ScenarioError, raises
from .filters import REALISATIONS
from .integrate import SOLVERS, Integrator, save_times
from .plants import PLANTS, TwoLinkArm
from .plants.base import REQUIRED
from .regulator import SWITCHES
from .schema import File, NonNegative, Positive, RelTol, Seed, Steps, Table, array, choice, number, parse, tagged

#: the paper's observer poles for n = 4; n states get -3, -4, ..., -(n + 2)
PAPER_OBSERVER_POLES = [-3.0, -4.0, -5.0, -6.0]
#: default reference model: each joint q'' = -9 q - 6 q' (double pole at -3)
DEFAULT_REFERENCE_POLE = -3.0
PAPER_A, PAPER_C = TwoLinkArm.default_observer()
DEFAULT_KIND = "two_link_arm"


def _declared(cls) -> tuple:
    return (*cls.parameters, *cls.initial)


def _plant_type(f) -> Any:
    if not f.shape:
        return number(positive=f.positive)
    return array(*f.shape.split(), positive=f.positive, angles=f.unit == "rad")  # q0 = ["pi/4", "-pi/4"]


class PlantTable(Table):
    """[plant] of one kind: its keys are what the plant class declares (`plants.base.Field`)."""

    plant: ClassVar[type]

    @classmethod
    def unknown_key(cls, key):
        if key in PartialPlant.model_fields:
            own = ", ".join(f.name for f in _declared(cls.plant))
            return f"not a key of plant kind {cls.plant.kind!r} (its keys: {own})"
        return PartialPlant.unknown_key(key)

    @classmethod
    def required_key(cls, key):
        return f"required for plant kind {cls.plant.kind!r}"


def plant_table(cls) -> type[PlantTable]:
    """The [plant] model of a plant class, from its declaration: a new plant needs no schema edit."""
    fields = {
        f.name: (
            _plant_type(f),
            Field(description=f.unit or None)
            if f.default is REQUIRED
            else Field(f.default, validate_default=f.default is not None, description=f.unit or None),
        )
        for f in _declared(cls)
    }
    kind = (Literal[cls.kind], cls.kind if cls.kind == DEFAULT_KIND else ...)
    doc = f"[plant] kind = {cls.kind!r}: {cls.__doc__.splitlines()[0]}"
    return create_model(
        cls.__name__, __base__=PlantTable, __doc__=doc, plant=(ClassVar[type], cls), kind=kind, **fields
    )


def _any_kind() -> dict:
    """Every kind's [plant] keys, optional (a key that kinds declare differently takes any value)."""
    fields: dict[str, Any] = {"kind": (choice(*sorted(PLANTS)), None)}
    declared = {}
    for f in (f for cls in PLANTS.values() for f in _declared(cls)):
        sig = (len(f.shape.split()), f.positive)
        if declared.setdefault(f.name, sig) != sig:
            fields[f.name] = (Any, Field(None, description=f.unit or None))
        fields.setdefault(f.name, (_plant_type(f), Field(None, description=f.unit or None)))
    return fields


PartialPlant = create_model(
    "PartialPlant", __base__=Table, __doc__="[plant] keys of any kind (merged into a base scenario)", **_any_kind()
)


def _kind(value) -> str:
    kind = value.get("kind", DEFAULT_KIND) if isinstance(value, dict) else DEFAULT_KIND
    return kind if isinstance(kind, str) else ""


Plant = tagged(
    _kind,
    {kind: plant_table(PLANTS[kind]) for kind in sorted(PLANTS)},
    custom_error_type="config",
    custom_error_message=f"must be one of {sorted(PLANTS)}",
    custom_error_context={"field": "kind"},
)


class Observer(Table):
    """[observer]: the adaptive observer's structure (A, C fix n and m), gain and initial estimates."""

    A: array("n", "n") = Field(None, description="default: the plant kind's")
    C: array("m", "n") = Field(None, description="default: the plant kind's")
    G0: array("n", "m") = Field(None, description="G0 or poles, not both")
    poles: array("n") = Field(None, description="default -3, -4, ..., -(n + 2); G0 by per-output Ackermann")
    gamma: NonNegative = Field(1.0, description="gamma_theta of (7)")
    B_hat_init: array("n", "m") = Field(None, description="default: the nominal model's")
    G_hat_init: array("n", "m") = Field(None, description="default: the nominal model's")
    x_hat_init: tagged(
        lambda v: "name" if isinstance(v, str) else "values", {"name": choice("at_rest"), "values": array("n")}
    ) = Field(None, description='default zeros; "at_rest": the plant\'s start at rest, in observer coordinates')


class Controller(Table):
    """[controller]: the adaptive regulator."""

    A_m: array("n", "n") = Field(None, description="Hurwitz; default: each joint q'' = -9 q - 6 q'")
    gamma: NonNegative = Field(1.0, description="gamma_k of (31)")
    sigma0: NonNegative = 0.1
    K0: Positive = Field(300.0, description="switching threshold of (32)")
    switch: choice(*SWITCHES) = "continuous"
    K_init: array("m", "n") = Field(None, description="default: K* of the nominal model")
    Q: array("n", "n") = Field(None, description="symmetric positive definite; default I")
    mu: Positive = Field(None, description="default 0.9 of its supremum")


class Simulation(Table):
    """[simulation]: the integration and its save grid."""

    t1: Positive = 20.0
    save_dt: Positive = 0.01
    rtol: RelTol = 1e-8
    atol: Positive = 1e-10
    solver: choice(*sorted(SOLVERS)) = "tsit5"
    dt: Positive | None = Field(None, description="a fixed step (any solver); adaptive when absent")
    max_steps: Steps = 200_000
    y_max: Positive = Field(None, description="stop as diverged once max|y| exceeds it; default: the plant kind's")
    state_max: Positive = 1e6
    realisation: choice(*REALISATIONS) = "full"


class RandomInit(Table):
    """[random_init]: random initial estimates around B_hat_init, G_hat_init, K_init."""

    seed: Seed = 0
    spread_B_hat: NonNegative = 0.0
    spread_G_hat: NonNegative = 0.0
    spread_K: NonNegative = 0.0


class ScenarioFile(File):
    """A scenario file (`jaxadapt simulate`): every key is optional."""

    command = "simulate"

    plant: Plant = Field(default_factory=dict, validate_default=True)
    observer: Observer = Field(default_factory=Observer)
    controller: Controller = Field(default_factory=Controller)
    simulation: Simulation = Field(default_factory=Simulation)
    random_init: RandomInit = Field(default_factory=RandomInit)


class PartialScenario(File):
    """Scenario sections merged into a base scenario (a sweep's [scenario] and its cases'):
    the keys of a scenario file, [plant] of any kind."""

    plant: PartialPlant = Field(default_factory=PartialPlant)
    observer: Observer = Field(default_factory=Observer)
    controller: Controller = Field(default_factory=Controller)
    simulation: Simulation = Field(default_factory=Simulation)
    random_init: RandomInit = Field(default_factory=RandomInit)


def _hurwitz(M, where):
    M = np.asarray(M)
    if not np.all(np.isfinite(M)):
        raise ScenarioError(f"{where}: not finite (the inputs it is computed from are too extreme)")
    worst = float(np.max(np.linalg.eigvals(M).real))
    if worst >= 0:
        raise ScenarioError(f"{where}: must be Hurwitz, but has an eigenvalue with real part {worst:.4g}")


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A validated scenario: `config` holds every value (defaults filled in and
    derived matrices computed), so `to_toml(config)` reproduces it exactly."""

    config: dict
    plant: Any
    design: Design
    initial: Initial
    integrator: Integrator
    ts: np.ndarray
    nominal: Any  # the designer's model: (G, B, T) of the nominal arm, or None
    warnings: tuple[str, ...] = ()  # valid but questionable settings (printed on stderr, kept in summaries)

    @property
    def truth(self):
        """The plant's true (G, B) in observer coordinates (an arm: linearised at the upright)."""
        return plant_truth(self.plant, self.design.A, self.design.C)[:2]


def read_toml(path, field: str | None = None) -> tuple[dict, str]:
    """(parsed, text) of a TOML file; a missing or malformed file is a ScenarioError
    naming the file, or the `field` that pointed to it."""
    path = Path(path)
    if "\0" in str(path):
        raise ScenarioError(
            f"{field}: the path {str(path)!r} holds a NUL character" if field else "the path holds a NUL"
        )
    try:
        text = path.read_bytes().decode("utf-8-sig")  # a byte-order mark, as Windows editors write, is dropped
        return tomllib.loads(text), text
    except FileNotFoundError:
        raise ScenarioError(f"{field}: no such file {path}" if field else f"{path}: no such file") from None
    except IsADirectoryError:
        msg = f"{path} is a directory, not a file"
        raise ScenarioError(f"{field}: {msg}" if field else f"{path}: is a directory, not a file") from None
    except OSError as e:
        msg = f"cannot read {path} ({e.strerror or e})"
        raise ScenarioError(f"{field}: {msg}" if field else f"{path}: {msg}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        msg = f"{field}: {path} is not valid TOML ({e})" if field else f"{path}: not valid TOML ({e})"
        raise ScenarioError(msg) from None


#: (plant class, state shape, m, leaf shapes) already checked by `_check_plant_shapes`
_SHAPES_CHECKED: set = set()


def _check_plant_shapes(plant, shape: tuple, m: int, kind: str) -> None:
    """The plant's methods give the shapes the closed loop needs, for a state of
    `shape` and m inputs and outputs: a plant file's mistake named here, not met as a
    broadcasting error deep inside a trace. Checked once per plant class and shapes."""
    key = (type(plant), shape, m, tuple(np.shape(x) for x in jax.tree_util.tree_leaves(plant)))
    if key in _SHAPES_CHECKED:
        return
    p = shape[0] if len(shape) == 1 else None
    x, u = jax.ShapeDtypeStruct(shape, float), jax.ShapeDtypeStruct((m,), float)
    expected = {
        "vector_field(state, u)": (plant.vector_field, (x, u), [shape]),
        "output(state)": (plant.output, (x,), [(m,)]),
        "linearisation()": (plant.linearisation, (), [(p, p), (p, m), (m, p)]),
    }
    for name, (method, args, shapes) in expected.items():
        try:
            out = jax.eval_shape(method, *args)
        except Exception as e:  # the plant's own code failed on these shapes
            raise ScenarioError(
                f"[plant] kind {kind!r}: {name} fails for a state of shape {shape} and {m} inputs: {e}"
            ) from None
        got = [tuple(o.shape) for o in (out if isinstance(out, tuple | list) else [out])]
        if got != shapes:
            want = ", ".join(map(str, shapes))
            raise ScenarioError(
                f"[plant] kind {kind!r}: {name} gives shape(s) {', '.join(map(str, got))}, expected {want}"
            )
    _SHAPES_CHECKED.add(key)


@raises(ScenarioError)
def load(path) -> Scenario:
    """Read and validate a scenario file."""
    return from_dict(read_toml(path)[0])


def _shaped(value: np.ndarray, where: str, shape: tuple) -> np.ndarray:
    if value.shape != shape:
        raise ScenarioError(f"{where}: expected shape {shape}, got {value.shape}")
    return value


@raises(ScenarioError)
def from_dict(raw: dict) -> Scenario:
    """Validate a scenario given as nested dicts (the parsed TOML)."""
    file = parse(ScenarioFile, raw, ScenarioError)
    p, o, c, s, r = file.plant, file.observer, file.controller, file.simulation, file.random_init
    cls = p.plant
    kind = cls.kind

    # ---- observer's structure: it fixes n and m
    A_default, C_default = cls.default_observer()
    for key, value, default in (("A", o.A, A_default), ("C", o.C, C_default)):
        if value is None and default is None:
            raise ScenarioError(f"[observer] {key}: required for plant kind {kind!r}")
    A = np.array(A_default, dtype=float) if o.A is None else o.A
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ScenarioError(f"[observer] A: must be square, got shape {A.shape}")
    n = A.shape[0]
    C = np.array(C_default, dtype=float) if o.C is None else o.C
    if C.ndim != 2 or C.shape[1] != n:
        raise ScenarioError(f"[observer] C: expected shape (m, {n}), got {C.shape}")
    m = C.shape[0]
    with np.errstate(all="ignore"):
        obs = np.vstack([C @ np.linalg.matrix_power(A, k) for k in range(n)])
    if not np.all(np.isfinite(obs)) or np.linalg.matrix_rank(obs) < n:
        raise ScenarioError("[observer] C: (C, A) must be observable")

    # ---- plant
    if cls.size is not None and (n, m) != cls.size:
        raise ScenarioError(
            f"[observer] A, C: plant kind {kind!r} needs n = {cls.size[0]}, m = {cls.size[1]}, got n = {n}, m = {m}"
        )
    values = {}
    for f in _declared(cls):
        shape = f.resolved(n, m)
        value = getattr(p, f.name)
        values[f.name] = (
            _shaped(np.zeros(shape) if value is None else value, f"[plant] {f.name}", shape) if shape else value
        )
    try:
        plant = cls.build({f.name: values[f.name] for f in cls.parameters}, A, C)
    except ValueError as e:
        raise ScenarioError(f"[plant] {e}") from None
    plant_state = np.asarray(cls.initial_state(values), dtype=float)
    _check_plant_shapes(plant, plant_state.shape, m, kind)
    model = cls.nominal(values, A, C)  # the designer's model (the arm: L = M = 1), or None
    nominal = None if model is None else plant_truth(model, A, C)
    if nominal is not None and not all(np.all(np.isfinite(np.asarray(x))) for x in nominal):
        known = ", ".join(f.name for f in cls.parameters if not f.uncertain)
        raise ScenarioError(f"[plant] {known}: the nominal model's linearisation is not finite for these values")

    # ---- observer gain and initial estimates
    if o.G0 is not None and o.poles is not None:
        raise ScenarioError("[observer] G0, poles: give one, not both")
    if o.G0 is not None:
        G0 = _shaped(o.G0, "[observer] G0", (n, m))
        where_G0 = "[observer] G0"
    else:
        poles = (
            np.array([-3.0 - i for i in range(n)]) if o.poles is None else _shaped(o.poles, "[observer] poles", (n,))
        )
        if np.any(poles >= 0):
            raise ScenarioError(f"[observer] poles: must be negative, got {poles.tolist()}")
        try:
            G0 = np.asarray(place_observer_poles(A, C, poles))
        except ValueError as e:
            raise ScenarioError(f"[observer] {e}") from None
        where_G0 = "[observer] poles"
    _hurwitz(A + G0 @ C, f"{where_G0}: A0 = A + G0 C")
    estimates = {}
    for key, default in (("B_hat_init", 1), ("G_hat_init", 0)):
        if getattr(o, key) is not None:
            estimates[key] = _shaped(getattr(o, key), f"[observer] {key}", (n, m))
        else:
            estimates[key] = np.zeros((n, m)) if nominal is None else np.asarray(nominal[default])
    if isinstance(o.x_hat_init, str):
        rest = None if nominal is None else plant.at_rest(plant_state)
        if rest is None:
            raise ScenarioError(
                f"[observer] x_hat_init: 'at_rest' needs a plant with a nominal model and velocities, not kind {kind!r}"
            )
        x_hat = np.asarray(nominal[2]) @ np.asarray(rest)
    else:
        x_hat = np.zeros(n) if o.x_hat_init is None else _shaped(o.x_hat_init, "[observer] x_hat_init", (n,))

    # ---- controller
    if c.A_m is not None:
        A_m = _shaped(c.A_m, "[controller] A_m", (n, n))
    elif nominal is not None and (A_m := cls.reference_model(nominal[2], [DEFAULT_REFERENCE_POLE] * n)) is not None:
        A_m = np.array(A_m)
        A_m[np.abs(A_m) < 1e-12] = 0.0
    else:
        raise ScenarioError(f"[controller] A_m: required for plant kind {kind!r}")
    _hurwitz(A_m, "[controller] A_m")
    if c.K_init is not None:
        K = _shaped(c.K_init, "[controller] K_init", (m, n))
    elif nominal is not None:  # = design.nominal_initialisation of the nominal arm
        K = np.asarray(matching_gain(A, C, nominal[0], nominal[1], A_m)[0])
    else:
        K = np.zeros((m, n))
    Q = np.eye(n) if c.Q is None else _shaped(c.Q, "[controller] Q", (n, n))
    if not np.allclose(Q, Q.T) or np.min(np.linalg.eigvalsh(0.5 * (Q + Q.T))) <= 0:
        raise ScenarioError("[controller] Q: must be symmetric positive definite")
    _, _, mu_sup = spr_pair(A_m, C, Q)
    mu_sup = float(mu_sup)
    if not (math.isfinite(mu_sup) and mu_sup > 0):
        raise ScenarioError(f"[controller] A_m, Q: the SPR construction (16) fails for them (mu's bound is {mu_sup})")
    if c.mu is not None and c.mu >= mu_sup:
        raise ScenarioError(f"[controller] mu: must be below lambda_min(P^-1/2 Q P^-1/2)/2 = {mu_sup:.6g}")
    mu = 0.9 * mu_sup if c.mu is None else c.mu

    # ---- simulation
    if s.save_dt > s.t1:
        raise ScenarioError(f"[simulation] save_dt: must not exceed t1 = {s.t1}")
    if s.solver == "rk4" and s.dt is None:
        raise ScenarioError("[simulation] dt: solver 'rk4' is fixed-step and needs dt")
    y_max = cls.y_max if s.y_max is None else s.y_max
    check_save_grid(s.t1, s.save_dt, n, m, plant_state.shape[0], s.realisation, "[simulation] t1, save_dt")

    x_hat_cfg = o.x_hat_init if isinstance(o.x_hat_init, str) else x_hat
    cfg = {
        "plant": {"kind": kind, **values},
        "observer": {"A": A, "C": C, "G0": G0, "gamma": o.gamma, **estimates, "x_hat_init": x_hat_cfg},
        "controller": {**c.model_dump(), "A_m": A_m, "K_init": K, "Q": Q, "mu": mu},
        "simulation": {**s.model_dump(), "y_max": y_max},
        "random_init": r.model_dump(),
    }
    design = Design(
        A=jnp.asarray(A),
        C=jnp.asarray(C),
        G0=jnp.asarray(G0),
        gamma_theta=jnp.asarray(o.gamma),
        A_m=jnp.asarray(A_m),
        gamma_k=jnp.asarray(c.gamma),
        sigma0=jnp.asarray(c.sigma0),
        K0=jnp.asarray(c.K0),
        Q=jnp.asarray(Q),
        mu=jnp.asarray(mu),
        switch=c.switch,
        realisation=s.realisation,
    )
    initial = Initial(*map(jnp.asarray, (plant_state, x_hat, estimates["B_hat_init"], estimates["G_hat_init"], K)))
    if "random_init" in file.model_fields_set:
        initial = perturb_estimates(jax.random.PRNGKey(r.seed), initial, r.spread_B_hat, r.spread_G_hat, r.spread_K)
    y0 = float(np.max(np.abs(np.asarray(plant.output(jnp.asarray(plant_state))))))
    if not y0 <= y_max:
        raise ScenarioError(
            f"[plant] {cls.start}: the initial |y| = {y0:g}{' ' + cls.output_unit if cls.output_unit else ''} is beyond "
            f"[simulation] y_max = {y_max:g}: the run would stop as diverged at t = 0"
        )
    x0 = max(float(np.max(np.abs(np.asarray(x)))) for x in initial)
    if not x0 <= s.state_max:
        raise ScenarioError(
            f"[simulation] state_max: {s.state_max:g} is below the initial state's largest entry {x0:g}: "
            "the run would stop as diverged at t = 0"
        )
    integrator = Integrator(
        solver=s.solver,
        rtol=s.rtol,
        atol=s.atol,
        dt=s.dt,
        max_steps=s.max_steps,
        y_max=y_max,
        state_max=s.state_max,
    )
    warnings = k0_warnings(A, C, plant, A_m, c.K0, nominal if _same(plant, model) else None)
    if s.dt is not None and s.dt > s.save_dt * (1 + 1e-9):
        warnings += (
            f"[simulation] dt = {s.dt:g} is longer than save_dt = {s.save_dt:g}: the divergence test runs at the "
            "end of each step, so saved times inside the stopping step can lie beyond y_max (a sweep refuses it)",
        )
    if s.dt is None and s.rtol < FLOAT32_RTOL and not jax.config.jax_enable_x64:
        warnings += (
            f"[simulation] rtol = {s.rtol:g} in float32 (--float32): below what float32 resolves, so steps "
            f"shrink until max_steps stops the run; use rtol >= {FLOAT32_RTOL:g}, or float64",
        )
    return Scenario(cfg, plant, design, initial, integrator, save_times(s.t1, s.save_dt), nominal, warnings)


def _same(plant, model) -> bool:
    """Whether `model` is `plant` (then its truth is already computed)."""
    return model is not None and all(
        np.array_equal(np.asarray(getattr(plant, f.name)), np.asarray(getattr(model, f.name))) for f in plant.parameters
    )


def check_save_grid(t1, save_dt, n, m, p, realisation, where) -> int:
    """Refuse a save grid that overflows or whose saved states and signals would
    not fit the memory limit (`jaxadapt.limits`); returns its length."""
    from . import limits

    count = limits.save_count(t1, save_dt, where)
    per_time = limits.state_size(n, m, p, realisation) + limits.trace_size(n, m)
    limits.check_memory(
        limits.COPIES * count * per_time * limits.ITEM, f"the save grid ({count:,} times x {per_time} values)", where
    )
    return count


#: the tightest adaptive tolerance to use in float32 (its epsilon is 1.2e-7; the benchmark's float32 rows use it)
FLOAT32_RTOL = 1e-5


def k0_warnings(A, C, plant, A_m, K0, truth=None) -> tuple[str, ...]:
    """Theorem 3 assumes K0 > ||k*||, k* = vec(K*) of the plant's matching gain (an
    arm: linearised at the upright; `truth`: its (G, B) if already known). Smaller
    K0 is allowed (docs/design.md) but warned of."""
    if truth is None:
        try:
            truth = plant_truth(plant, A, C)
        except ValueError:  # LinAlgError: a singular mass matrix
            truth = (np.full((1, 1), np.nan),) * 2
    G, B = np.asarray(truth[0]), np.asarray(truth[1])
    if not (np.all(np.isfinite(G)) and np.all(np.isfinite(B))):
        names = ", ".join(f.name for f in plant.parameters if f.uncertain)
        raise ScenarioError(
            f"[plant] {names}: the plant's linearisation is not finite "
            "(an arm's mass matrix is singular at the upright)"
        )
    target = np.asarray(A_m) - np.asarray(A) - G @ np.asarray(C)
    K = np.linalg.pinv(B) @ target  # design.matching_gain, in numpy
    if np.linalg.norm(B @ K - target) > 1e-8 * max(1.0, float(np.linalg.norm(A_m))):
        return ()  # no matching gain exists: nothing to compare K0 with
    norm = float(np.linalg.norm(K))
    if K0 > norm:
        return ()
    return (
        f"[controller] K0: {K0:g} is not above ||k*|| = {norm:.4g} (the plant's matching gain); "
        "Theorem 3 assumes K0 > ||k*||, and the sigma-modification acts whenever ||k|| > K0, "
        "so K(t) is pulled away from K*",
    )


def _toml_value(v) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, np.ndarray | list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in (v.tolist() if isinstance(v, np.ndarray) else v)) + "]"
    raise TypeError(f"cannot write {type(v)} to TOML")


def to_toml(config: dict) -> str:
    """A scenario file holding `config` (None values are left out: they are derived)."""
    lines = []
    for section, values in config.items():
        items = [(k, v) for k, v in values.items() if v is not None]
        if not items:
            continue
        lines.append(f"[{section}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in items]
        lines.append("")
    return "\n".join(lines)
