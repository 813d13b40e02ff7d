"""What every plant declares: its dynamics, its [plant] keys, and what a designer
knows of it. Scenario files, sweeps (samplers, table columns, plots) and tuning
read this declaration; none of them names a plant's parameters.

A plant class with a `kind` registers itself: `[plant] kind = "..."` finds it.
"""

import abc
from typing import Any, ClassVar, NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._types import Array, Float
from ..checks import check

#: a [plant] key without a default
REQUIRED = object()
#: kind -> plant class (filled by `AbstractPlant.__init_subclass__`)
PLANTS: dict[str, type["AbstractPlant"]] = {}


class Field(NamedTuple):
    """One key of a scenario's [plant] table.

    `shape` is resolved against the observer's sizes: "" (a number), "m", "n" or
    "n m". `uncertain` fields are what a sweep's [sample] percent scales
    (each entry by its own U(1 - p, 1 + p)); the designer's nominal model takes
    their `default`."""

    name: str
    default: Any = REQUIRED  # a value, REQUIRED, or None for zeros of the shape
    shape: str = ""
    unit: str = ""
    positive: bool = False
    uncertain: bool = False

    def resolved(self, n: int, m: int) -> tuple[int, ...]:
        return tuple({"n": n, "m": m}[s] for s in self.shape.split())


class AbstractPlant(eqx.Module):
    """A plant driven by `u` (m,) whose measured output is `y` (m,), and its declaration.

    Class-level declaration (a subclass with a `kind` sets these):

    - `kind`: the name a scenario's `[plant] kind` gives;
    - `parameters`: the constructor's fields, as [plant] keys;
    - `initial`: the [plant] keys of the initial state (`initial_state` builds it);
    - `start`: the key of `initial` that a sweep samples (its `[sample] q0` settings),
      and `coordinate`, the stem of its table columns (`q` gives `q1_0, q2_0, ...`);
    - `output_unit`, `input_unit` (reports, plots) and `y_max` (the default divergence
      bound on |y|);
    - `size`: (n, m) when fixed by the plant, or None when set by the file.
    """

    kind: ClassVar[str]
    parameters: ClassVar[tuple[Field, ...]]
    initial: ClassVar[tuple[Field, ...]]
    start: ClassVar[str]
    coordinate: ClassVar[str]
    output_unit: ClassVar[str] = ""
    input_unit: ClassVar[str] = ""
    y_max: ClassVar[float] = 1e3
    size: ClassVar[tuple[int, int] | None] = None

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "kind" in cls.__dict__:
            PLANTS[cls.kind] = cls

    def __check_init__(self):
        for f in self.parameters:
            check(f"{type(self).__name__}.{f.name}", getattr(self, f.name), 1 if f.positive else None)

    # ---- dynamics
    @abc.abstractmethod
    def vector_field(self, state: Float[Array, " p"], u: Float[Array, " m"]) -> Float[Array, " p"]:
        """Time derivative of the plant's own state."""

    @abc.abstractmethod
    def output(self, state: Float[Array, " p"]) -> Float[Array, " m"]:
        """The measured output y."""

    @abc.abstractmethod
    def linearisation(self) -> tuple[Float[Array, "p p"], Float[Array, "p m"], Float[Array, "m p"]]:
        """(A_p, B_p, C_p) at the operating point the scheme regulates to."""

    def truth(self, A: Float[Array, "n n"], C: Float[Array, "m n"]) -> tuple:
        """(G, B, T): the linearisation in the observer's form (2), and the coordinates
        x = T (y, y') of the outputs and their rates, in which a reference model is
        written per output (an arm's physical state (q, q'))."""
        from ..design import to_observer_form

        return to_observer_form(*self.linearisation(), A, C)

    # ---- what a scenario needs of it
    @classmethod
    def build(cls, values: dict, A: Float[Array, "n n"], C: Float[Array, "m n"]) -> "AbstractPlant":
        """The plant from its validated `parameters` (and the observer's A, C)."""
        return cls(**{f.name: values[f.name] for f in cls.parameters})

    @classmethod
    @abc.abstractmethod
    def initial_state(cls, values: dict) -> np.ndarray:
        """The plant state from the validated `initial` keys."""

    @classmethod
    def initial_values(cls, state: np.ndarray) -> dict:
        """The `initial` keys for a plant state (the inverse of `initial_state`)."""
        return {cls.start: state}

    @classmethod
    def with_start(cls, state: Float[Array, " p"], start: Float[Array, " d"]) -> Float[Array, " p"]:
        """`state` with the sampled coordinates (`start`) replaced."""
        return start

    @classmethod
    def start_of(cls, state: Float[Array, " p"]) -> Float[Array, " d"]:
        return state

    @classmethod
    def nominal(cls, values: dict, A: Float[Array, "n n"], C: Float[Array, "m n"]) -> "AbstractPlant | None":
        """The designer's model: the uncertain parameters at their defaults, the rest
        as given. None when the designer has no model (initial estimates are then zero)."""
        return None

    def at_rest(self, state: Float[Array, " p"]) -> Float[Array, " p"] | None:
        """`state` with its velocities zeroed (`x_hat_init = "at_rest"`), or None."""
        return None

    @classmethod
    def default_observer(cls) -> tuple[list | None, list | None]:
        """The default [observer] A, C (None: the file must give them)."""
        return None, None

    @classmethod
    def reference_model(cls, T: Float[Array, "n n"], poles) -> Float[Array, "n n"] | None:
        """The default A_m for `poles` in the observer's coordinates, or None (required)."""
        return None

    # ---- what a sweep needs of it
    def uncertain(self) -> dict[str, Float[Array, "..."]]:
        """The uncertain parameters' values."""
        return {f.name: getattr(self, f.name) for f in self.parameters if f.uncertain}

    @classmethod
    def start_size(cls, n: int, m: int) -> int:
        """How many numbers the sampled start has."""
        return next(f for f in cls.initial if f.name == cls.start).resolved(n, m)[0]

    @classmethod
    def columns(cls, n: int, m: int) -> dict[str, str]:
        """The results table's columns for the sampled start and the uncertain
        parameters (matrix entries one column each), with their plot labels."""
        start = next(f for f in cls.initial if f.name == cls.start)
        c = cls.coordinate
        out = {_start_column(c, i): f"${c}_{{{i + 1}}}(0)$" + _unit(start.unit) for i in range(cls.start_size(n, m))}
        for f in cls.parameters:
            if f.uncertain:
                for idx in np.ndindex(*f.resolved(n, m)):
                    out[_column(f.name, idx)] = _tex(f.name, idx) + _unit(f.unit)
        return out

    def column_values(self, start: Float[Array, " d"]) -> dict:
        """The row entries named by `columns`."""
        values = {_start_column(self.coordinate, i): start[i] for i in range(start.shape[0])}
        for f in self.parameters:
            if f.uncertain:
                value = jnp.asarray(getattr(self, f.name))
                for idx in np.ndindex(*value.shape):
                    values[_column(f.name, idx)] = value[idx]
        return values


def _start_column(coordinate: str, i: int) -> str:
    return f"{coordinate}{i + 1}_0"


def _column(name: str, idx: tuple) -> str:
    """ "L1" -> "L1", ("G", (0, 1)) -> "G_1_2"."""
    return name + "".join(f"_{i + 1}" for i in idx)


def _unit(unit: str) -> str:
    return f" ({unit})" if unit else ""


def _tex(name: str, idx: tuple) -> str:
    """ "L1" -> "$L_{1}$", ("G", (0, 1)) -> "$G_{12}$"."""
    stem = name.rstrip("0123456789")
    sub = name[len(stem) :] + "".join(str(i + 1) for i in idx)
    return f"${stem}_{{{sub}}}$" if sub else f"${stem}$"
