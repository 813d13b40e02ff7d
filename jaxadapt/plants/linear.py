"""An LTI plant already in the observer's form (2)."""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._types import Array, Float
from .base import AbstractPlant, Field


class LinearPlant(AbstractPlant):
    """x' = (A + G C) x + B u, y = C x: form (2) with the observer's (A, C).

    The file's G and B are also the designer's model (`nominal`): a sweep scales every
    entry of them by its own U(1 - p, 1 + p) and samples x(0), and tuning trains
    around them."""

    A: Float[Array, "n n"] = eqx.field(converter=jnp.asarray)
    C: Float[Array, "m n"] = eqx.field(converter=jnp.asarray)
    G: Float[Array, "n m"] = eqx.field(converter=jnp.asarray)
    B: Float[Array, "n m"] = eqx.field(converter=jnp.asarray)

    kind: ClassVar[str] = "linear"
    parameters: ClassVar[tuple[Field, ...]] = (
        Field("G", shape="n m", uncertain=True),
        Field("B", shape="n m", uncertain=True),
    )
    initial: ClassVar[tuple[Field, ...]] = (Field("x0", None, "n"),)
    start: ClassVar[str] = "x0"
    coordinate: ClassVar[str] = "x"

    def __check_init__(self):
        if np.ndim(self.A) != 2 or np.ndim(self.C) != 2:
            raise ValueError(
                f"LinearPlant: A and C must be matrices, got shapes {np.shape(self.A)}, {np.shape(self.C)}"
            )
        n, m = self.A.shape[0], self.C.shape[0]
        for name, shape in (("A", (n, n)), ("C", (m, n)), ("G", (n, m)), ("B", (n, m))):
            if getattr(self, name).shape != shape:
                raise ValueError(f"LinearPlant.{name} must have shape {shape}, got {getattr(self, name).shape}")
        super().__check_init__()

    @classmethod
    def default_observer(cls):
        """The paper's A, C (n = 4, m = 2), as for its arm."""
        from .two_link_arm import TwoLinkArm

        return TwoLinkArm.default_observer()

    @classmethod
    def build(cls, values, A, C):
        return cls(A, C, values["G"], values["B"])

    @classmethod
    def nominal(cls, values, A, C):
        return cls.build(values, A, C)

    def vector_field(self, state, u):
        return (self.A + self.G @ self.C) @ state + self.B @ u

    def output(self, state):
        return self.C @ state

    def linearisation(self):
        return self.A + self.G @ self.C, self.B, self.C

    def truth(self, A, C):
        """T = [C; C (A + G C)]^-1 when n = 2 m (then x = T (y, y') wherever C B = 0, as
        for an arm's linearisation), else the identity. pinv: finite also where that
        matrix is singular (then no reference poles reproduce a base's A_m, and tuning
        says so)."""
        n, m = self.A.shape[0], self.C.shape[0]
        if n != 2 * m:
            return self.G, self.B, jnp.eye(n, dtype=self.A.dtype)
        A_p = self.A + self.G @ self.C
        return self.G, self.B, jnp.linalg.pinv(jnp.concatenate([self.C, self.C @ A_p]))

    @classmethod
    def initial_state(cls, values):
        return values["x0"]
