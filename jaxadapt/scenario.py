"""Scenario files (TOML): schema, documented defaults, validation, construction.

Every key is listed in `SCHEMA`; unknown sections or keys, wrong shapes,
non-finite numbers, non-positive physical constants and non-Hurwitz matrices
raise `ScenarioError` naming the offending field (`[section] key`).
"""

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .assemble import Design, Initial, perturb_estimates
from .design import matching_gain, place_observer_poles, plant_truth, spr_pair
from .errors import ScenarioError, raises
from .filters import REALISATIONS
from .plants import PLANTS, TwoLinkArm
from .plants.base import REQUIRED
from .regulator import SWITCHES
from .simulate import SOLVERS, Integrator, save_times

#: the paper's observer poles for n = 4; n states get -3, -4, ..., -(n + 2)
PAPER_OBSERVER_POLES = [-3.0, -4.0, -5.0, -6.0]
#: default reference model: each joint q'' = -9 q - 6 q' (double pole at -3)
DEFAULT_REFERENCE_POLE = -3.0
PAPER_A, PAPER_C = TwoLinkArm.default_observer()
#: integer fields are bounded where jax would overflow (PRNG seeds are 32-bit here)
SEED_LIMIT = 2**32
#: numbers larger in magnitude are refused as absurd (they overflow the design computations)
MAX_MAGNITUDE = 1e12
MAX_STEPS_LIMIT = 2**31


def _plant_keys() -> dict[str, Any]:
    """Every plant kind's [plant] keys with their defaults (each kind takes its own)."""
    keys: dict[str, Any] = {"kind": "two_link_arm"}
    for cls in PLANTS.values():
        keys.update({f.name: f.default for f in (*cls.parameters, *cls.initial) if f.name not in keys})
    return keys


#: section -> key -> default (REQUIRED, None = derived, or a value); [plant] is the
#: union over plant kinds (the kind's own declaration decides which apply)
SCHEMA: dict[str, dict[str, Any]] = {
    "plant": _plant_keys(),
    "observer": {
        "A": None,
        "C": None,
        "G0": None,
        "poles": None,
        "gamma": 1.0,
        "B_hat_init": None,
        "G_hat_init": None,
        "x_hat_init": None,
    },
    "controller": {
        "A_m": None,
        "gamma": 1.0,
        "sigma0": 0.1,
        "K0": 300.0,
        "switch": "continuous",
        "K_init": None,
        "Q": None,
        "mu": None,
    },
    "simulation": {
        "t1": 20.0,
        "save_dt": 0.01,
        "rtol": 1e-8,
        "atol": 1e-10,
        "solver": "tsit5",
        "dt": None,
        "max_steps": 200_000,
        "y_max": None,
        "state_max": 1e6,
        "realisation": "full",
    },
    "random_init": {"seed": 0, "spread_B_hat": 0.0, "spread_G_hat": 0.0, "spread_K": 0.0},
}


def _field(section, key):
    return f"[{section}] {key}"


def number(value, where, *, positive=False, nonnegative=False, integer=False, below=None):
    """A validated number from a config file (`where` names the field in errors)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ScenarioError(f"{where}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise ScenarioError(f"{where}: must be finite, got {value!r}")
    if abs(value) > MAX_MAGNITUDE:
        raise ScenarioError(f"{where}: {value!r} is absurdly large (the limit is {MAX_MAGNITUDE:g} in magnitude)")
    if integer and int(value) != value:
        raise ScenarioError(f"{where}: expected an integer, got {value!r}")
    if positive and value <= 0:
        raise ScenarioError(f"{where}: must be positive, got {value!r}")
    if nonnegative and value < 0:
        raise ScenarioError(f"{where}: must be non-negative, got {value!r}")
    if below is not None and value >= below:
        raise ScenarioError(f"{where}: must be below {below}, got {value!r}")
    return int(value) if integer else float(value)


def _numeric(value) -> bool:
    """Numbers, or nested lists of numbers (no strings or booleans)."""
    if isinstance(value, list | tuple):
        return all(_numeric(v) for v in value)
    if hasattr(value, "dtype"):
        return np.asarray(value).dtype.kind in "fiu"
    return isinstance(value, int | float) and not isinstance(value, bool)


def _array(value, where, shape):
    """A finite float array of `shape` (None: any non-empty shape)."""
    wanted = "" if shape is None else f" of shape {tuple(shape)}"
    if not _numeric(value):
        raise ScenarioError(f"{where}: expected a numeric array{wanted}, got {value!r}")
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):  # ragged nested lists
        raise ScenarioError(f"{where}: expected a numeric array{wanted}, got a ragged {value!r}") from None
    if shape is None:
        if arr.size == 0:
            raise ScenarioError(f"{where}: empty")
    elif arr.shape != tuple(shape):
        raise ScenarioError(f"{where}: expected shape {tuple(shape)}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ScenarioError(f"{where}: must be finite (found NaN or inf)")
    if np.any(np.abs(arr) > MAX_MAGNITUDE):
        raise ScenarioError(f"{where}: has absurdly large entries (the limit is {MAX_MAGNITUDE:g} in magnitude)")
    return arr


def _hurwitz(M, where):
    M = np.asarray(M)
    if not np.all(np.isfinite(M)):
        raise ScenarioError(f"{where}: not finite (the inputs it is computed from are too extreme)")
    worst = float(np.max(np.linalg.eigvals(M).real))
    if worst >= 0:
        raise ScenarioError(f"{where}: must be Hurwitz, but has an eigenvalue with real part {worst:.4g}")


def _choice(value, where, options):
    if value not in options:
        raise ScenarioError(f"{where}: must be one of {list(options)}, got {value!r}")
    return value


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
    try:
        text = path.read_bytes().decode()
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


@raises(ScenarioError)
def load(path) -> Scenario:
    """Read and validate a scenario file."""
    return from_dict(read_toml(path)[0])


def check_keys(raw: dict, schema: dict) -> None:
    """Refuse sections and keys that `schema` (section -> key -> default) does not know."""
    for section, values in raw.items():
        if section not in schema:
            raise ScenarioError(f"unknown section [{section}] (known: {', '.join(schema)})")
        if not isinstance(values, dict):
            raise ScenarioError(f"[{section}]: expected a table")
        for key in values:
            if key not in schema[section]:
                raise ScenarioError(f"{_field(section, key)}: unknown key (known: {', '.join(schema[section])})")


@raises(ScenarioError)
def from_dict(raw: dict) -> Scenario:
    """Validate a scenario given as nested dicts (the parsed TOML)."""
    check_keys(raw, SCHEMA)
    get = lambda s, k: raw.get(s, {}).get(k, SCHEMA[s][k])  # noqa: E731
    given = lambda s, k: k in raw.get(s, {})  # noqa: E731
    cfg = {s: {} for s in SCHEMA}

    # ---- the plant's kind first: it may fix n and m and the observer's default structure
    kind = _choice(get("plant", "kind"), _field("plant", "kind"), sorted(PLANTS))
    cls = PLANTS[kind]
    keys = {f.name: f for f in (*cls.parameters, *cls.initial)}
    for key in raw.get("plant", {}):
        if key != "kind" and key not in keys:
            raise ScenarioError(
                f"{_field('plant', key)}: not a key of plant kind {kind!r} (its keys: {', '.join(keys)})"
            )
    cfg["plant"]["kind"] = kind
    A_default, C_default = cls.default_observer()
    for key, default in (("A", A_default), ("C", C_default)):
        if not given("observer", key) and default is None:
            raise ScenarioError(f"{_field('observer', key)}: required for plant kind {kind!r}")

    # ---- observer's structure: it fixes n and m
    A = _array(raw.get("observer", {}).get("A", A_default), _field("observer", "A"), None)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ScenarioError(f"{_field('observer', 'A')}: must be square, got shape {A.shape}")
    n = A.shape[0]
    C = _array(raw.get("observer", {}).get("C", C_default), _field("observer", "C"), None)
    if C.ndim != 2 or C.shape[1] != n:
        raise ScenarioError(f"{_field('observer', 'C')}: expected shape (m, {n}), got {C.shape}")
    m = C.shape[0]
    with np.errstate(all="ignore"):
        obs = np.vstack([C @ np.linalg.matrix_power(A, k) for k in range(n)])
    if not np.all(np.isfinite(obs)) or np.linalg.matrix_rank(obs) < n:
        raise ScenarioError("[observer] C: (C, A) must be observable")
    cfg["observer"].update(A=A, C=C)

    # ---- plant
    if cls.size is not None and (n, m) != cls.size:
        raise ScenarioError(
            f"[observer] A, C: plant kind {kind!r} needs n = {cls.size[0]}, m = {cls.size[1]}, got n = {n}, m = {m}"
        )
    values = {}
    for f in keys.values():
        where = _field("plant", f.name)
        value = raw.get("plant", {}).get(f.name, f.default)
        if value is REQUIRED:
            raise ScenarioError(f"{where}: required for plant kind {kind!r}")
        shape = f.resolved(n, m)
        if value is None:
            value = np.zeros(shape)
        values[f.name] = _array(value, where, shape) if shape else number(value, where, positive=f.positive)
        if shape and f.positive and np.any(values[f.name] <= 0):
            raise ScenarioError(f"{where}: must be positive, got {values[f.name].tolist()}")
    try:
        plant = cls.build({f.name: values[f.name] for f in cls.parameters}, A, C)
    except ValueError as e:
        raise ScenarioError(f"[plant] {e}") from None
    plant_state = np.asarray(cls.initial_state(values), dtype=float)
    model = cls.nominal(values)  # the designer's model (the arm: L = M = 1), or None
    nominal = None if model is None else plant_truth(model, A, C)
    if nominal is not None and not all(np.all(np.isfinite(np.asarray(x))) for x in nominal):
        known = ", ".join(f.name for f in cls.parameters if not f.uncertain)
        raise ScenarioError(f"[plant] {known}: the nominal model's linearisation is not finite for these values")
    cfg["plant"].update(values)

    # ---- observer gain and initial estimates
    if given("observer", "G0") and given("observer", "poles"):
        raise ScenarioError("[observer] G0, poles: give one, not both")
    if given("observer", "G0"):
        G0 = _array(get("observer", "G0"), _field("observer", "G0"), (n, m))
        where_G0 = _field("observer", "G0")
    else:
        poles = get("observer", "poles") if given("observer", "poles") else [-3.0 - i for i in range(n)]
        poles = _array(poles, _field("observer", "poles"), (n,))
        if np.any(poles >= 0):
            raise ScenarioError(f"{_field('observer', 'poles')}: must be negative, got {poles.tolist()}")
        try:
            G0 = np.asarray(place_observer_poles(A, C, poles))
        except ValueError as e:
            raise ScenarioError(f"[observer] {e}") from None
        where_G0 = _field("observer", "poles")
    _hurwitz(A + G0 @ C, f"{where_G0}: A0 = A + G0 C")
    cfg["observer"]["G0"] = G0
    cfg["observer"]["gamma"] = number(get("observer", "gamma"), _field("observer", "gamma"), nonnegative=True)
    for key, default in (("B_hat_init", 1), ("G_hat_init", 0)):
        if given("observer", key):
            val = _array(get("observer", key), _field("observer", key), (n, m))
        elif nominal is not None:
            val = np.asarray(nominal[default])
        else:
            val = np.zeros((n, m))
        cfg["observer"][key] = val
    x_hat_init = get("observer", "x_hat_init")
    if isinstance(x_hat_init, str):
        _choice(x_hat_init, _field("observer", "x_hat_init"), ("at_rest",))
        rest = None if nominal is None else plant.at_rest(plant_state)
        if rest is None:
            raise ScenarioError(
                f"[observer] x_hat_init: 'at_rest' needs a plant with a nominal model and velocities, not kind {kind!r}"
            )
        x_hat = np.asarray(nominal[2]) @ np.asarray(rest)
    elif x_hat_init is None:
        x_hat = np.zeros(n)
    else:
        x_hat = _array(x_hat_init, _field("observer", "x_hat_init"), (n,))
    cfg["observer"]["x_hat_init"] = x_hat_init if isinstance(x_hat_init, str) else x_hat

    # ---- controller
    if given("controller", "A_m"):
        A_m = _array(get("controller", "A_m"), _field("controller", "A_m"), (n, n))
    elif nominal is not None and (A_m := cls.reference_model(nominal[2], [DEFAULT_REFERENCE_POLE] * n)) is not None:
        A_m = np.array(A_m)
        A_m[np.abs(A_m) < 1e-12] = 0.0
    else:
        raise ScenarioError(f"[controller] A_m: required for plant kind {kind!r}")
    _hurwitz(A_m, _field("controller", "A_m"))
    cc = cfg["controller"]
    cc["A_m"] = A_m
    cc["gamma"] = number(get("controller", "gamma"), _field("controller", "gamma"), nonnegative=True)
    cc["sigma0"] = number(get("controller", "sigma0"), _field("controller", "sigma0"), nonnegative=True)
    cc["K0"] = number(get("controller", "K0"), _field("controller", "K0"), positive=True)
    cc["switch"] = _choice(get("controller", "switch"), _field("controller", "switch"), SWITCHES)
    if given("controller", "K_init"):
        K = _array(get("controller", "K_init"), _field("controller", "K_init"), (m, n))
    elif nominal is not None:  # = design.nominal_initialisation of the nominal arm
        K = np.asarray(matching_gain(A, C, nominal[0], nominal[1], A_m)[0])
    else:
        K = np.zeros((m, n))
    cc["K_init"] = K
    Q = _array(get("controller", "Q"), _field("controller", "Q"), (n, n)) if given("controller", "Q") else np.eye(n)
    if not np.allclose(Q, Q.T) or np.min(np.linalg.eigvalsh(0.5 * (Q + Q.T))) <= 0:
        raise ScenarioError(f"{_field('controller', 'Q')}: must be symmetric positive definite")
    cc["Q"] = Q
    _, _, mu_sup = spr_pair(A_m, C, Q)
    mu_sup = float(mu_sup)
    if not (math.isfinite(mu_sup) and mu_sup > 0):
        raise ScenarioError(f"[controller] A_m, Q: the SPR construction (16) fails for them (mu's bound is {mu_sup})")
    if given("controller", "mu"):
        mu = number(get("controller", "mu"), _field("controller", "mu"), positive=True)
        if mu >= mu_sup:
            raise ScenarioError(
                f"{_field('controller', 'mu')}: must be below lambda_min(P^-1/2 Q P^-1/2)/2 = {mu_sup:.6g}"
            )
    else:
        mu = 0.9 * mu_sup
    cc["mu"] = mu

    # ---- simulation
    sc = cfg["simulation"]
    sim = lambda k, **kw: number(get("simulation", k), _field("simulation", k), **kw)  # noqa: E731
    sc["t1"] = sim("t1", positive=True)
    sc["save_dt"] = sim("save_dt", positive=True)
    if sc["save_dt"] > sc["t1"]:
        raise ScenarioError(f"[simulation] save_dt: must not exceed t1 = {sc['t1']}")
    sc["rtol"], sc["atol"] = sim("rtol", positive=True), sim("atol", positive=True)
    sc["solver"] = _choice(get("simulation", "solver"), _field("simulation", "solver"), sorted(SOLVERS))
    sc["dt"] = None if get("simulation", "dt") is None else sim("dt", positive=True)
    if sc["solver"] == "rk4" and sc["dt"] is None:
        raise ScenarioError("[simulation] dt: solver 'rk4' is fixed-step and needs dt")
    sc["max_steps"] = sim("max_steps", positive=True, integer=True, below=MAX_STEPS_LIMIT)
    sc["y_max"] = sim("y_max", positive=True) if given("simulation", "y_max") else cls.y_max
    sc["state_max"] = sim("state_max", positive=True)
    sc["realisation"] = _choice(get("simulation", "realisation"), _field("simulation", "realisation"), REALISATIONS)
    check_save_grid(sc["t1"], sc["save_dt"], n, m, plant_state.shape[0], sc["realisation"], "[simulation] t1, save_dt")

    # ---- random initial estimates
    rc = cfg["random_init"]
    rc["seed"] = number(
        get("random_init", "seed"), _field("random_init", "seed"), nonnegative=True, integer=True, below=SEED_LIMIT
    )
    for key in ("spread_B_hat", "spread_G_hat", "spread_K"):
        rc[key] = number(get("random_init", key), _field("random_init", key), nonnegative=True)

    design = Design(
        A=jnp.asarray(A),
        C=jnp.asarray(C),
        G0=jnp.asarray(G0),
        gamma_theta=jnp.asarray(cfg["observer"]["gamma"]),
        A_m=jnp.asarray(A_m),
        gamma_k=jnp.asarray(cc["gamma"]),
        sigma0=jnp.asarray(cc["sigma0"]),
        K0=jnp.asarray(cc["K0"]),
        Q=jnp.asarray(Q),
        mu=jnp.asarray(mu),
        switch=cc["switch"],
        realisation=sc["realisation"],
    )
    initial = Initial(
        *map(jnp.asarray, (plant_state, x_hat, cfg["observer"]["B_hat_init"], cfg["observer"]["G_hat_init"], K))
    )
    if "random_init" in raw:
        initial = perturb_estimates(
            jax.random.PRNGKey(rc["seed"]), initial, rc["spread_B_hat"], rc["spread_G_hat"], rc["spread_K"]
        )
    integrator = Integrator(
        solver=sc["solver"],
        rtol=sc["rtol"],
        atol=sc["atol"],
        dt=sc["dt"],
        max_steps=sc["max_steps"],
        y_max=sc["y_max"],
        state_max=sc["state_max"],
    )
    warnings = k0_warnings(A, C, plant, A_m, cc["K0"], nominal if _same(plant, model) else None)
    return Scenario(cfg, plant, design, initial, integrator, save_times(sc["t1"], sc["save_dt"]), nominal, warnings)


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
