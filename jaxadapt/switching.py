"""The switching rules s(||k||) of the sigma-modification (32), sigma = sigma0 ||y|| s(||k||).

One Module per rule; a rule with a `name` registers itself, and `[controller] switch`
(scenario files) and `[validate] switches` (tune files) take any registered name.
"""

import abc
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp

from ._types import Scalar

#: name -> rule (filled by `AbstractSwitch.__init_subclass__`)
SWITCH_RULES: dict[str, type["AbstractSwitch"]] = {}


class AbstractSwitch(eqx.Module):
    """s(||k||) in [0, 1] for the threshold K0."""

    name: ClassVar[str]

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "name" in cls.__dict__:
            SWITCH_RULES[cls.name] = cls

    @abc.abstractmethod
    def __call__(self, k_norm: Scalar, K0: Scalar) -> Scalar: ...


class Hard(AbstractSwitch):
    """s = 1[||k|| >= K0], as printed in (32)."""

    name: ClassVar[str] = "hard"

    def __call__(self, k_norm, K0):
        return (k_norm >= K0).astype(k_norm.dtype)


class Continuous(AbstractSwitch):
    """s = clip(||k|| / K0 - 1, 0, 1): continuous, and differentiable in K0 (tuning)."""

    name: ClassVar[str] = "continuous"

    def __call__(self, k_norm, K0):
        return jnp.clip(k_norm / K0 - 1, 0.0, 1.0)


class Off(AbstractSwitch):
    """s = 0: no sigma-modification (the plain gradient law (31); gains may drift)."""

    name: ClassVar[str] = "off"

    def __call__(self, k_norm, K0):
        return jnp.zeros_like(k_norm)


SWITCHES = tuple(SWITCH_RULES)
