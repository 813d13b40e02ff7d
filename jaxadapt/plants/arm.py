"""What every planar arm held upright shares: state (q, q'), output y = q, torques in."""

from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from .._types import Array, Float
from .base import AbstractPlant


class AbstractArm(AbstractPlant):
    """An arm of m joints, angles from the upright: state `(q, q')` (n = 2m), `y = q`, `u = tau`.

    The designer's model is the arm with its uncertain parameters (lengths, masses)
    at their defaults; the observer's default structure is, per joint, the paper's
    block [[0, 1], [-1, -4]] with the angle measured (method.md, the robot's A, C)."""

    start: ClassVar[str] = "q0"
    coordinate: ClassVar[str] = "q"
    output_unit: ClassVar[str] = "rad"
    input_unit: ClassVar[str] = "N m"
    y_max: ClassVar[float] = float(np.pi)

    @property
    def joints(self) -> int:
        return self.size[1]

    def output(self, state):
        return state[: self.joints]

    @classmethod
    def initial_state(cls, values):
        return np.concatenate([values["q0"], values["qdot0"]])

    @classmethod
    def initial_values(cls, state):
        m = cls.size[1]
        return {"q0": state[:m], "qdot0": state[m:]}

    @classmethod
    def with_start(cls, state, start):
        return state.at[: start.shape[0]].set(start)

    @classmethod
    def start_of(cls, state):
        return state[: cls.size[1]]

    @classmethod
    def nominal(cls, values, A, C):
        return cls(**{f.name: f.default if f.uncertain else values[f.name] for f in cls.parameters})

    def at_rest(self, state):
        # a product with a constant mask: numpy in, numpy out (no eager jax op at load)
        return state * np.repeat([1.0, 0.0], self.joints)

    @classmethod
    def default_observer(cls):
        n, m = cls.size
        A, C = np.zeros((n, n)), np.zeros((m, n))
        for i in range(m):
            A[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = [[0.0, 1.0], [-1.0, -4.0]]
            C[i, 2 * i] = 1.0
        return A.tolist(), C.tolist()

    @classmethod
    def reference_model(cls, T, poles):
        from ..design import arm_reference_model

        return arm_reference_model(T, poles)

    @staticmethod
    def upright_linearisation(D: Float[Array, "m m"], stiffness: Float[Array, "m m"]) -> tuple:
        """(A_p, B_p, C_p) of D q'' = stiffness q + tau, in (q, q') coordinates."""
        m = D.shape[0]
        Dinv = jnp.linalg.inv(D)
        zero, eye = jnp.zeros((m, m)), jnp.eye(m)
        A_p = jnp.block([[zero, eye], [Dinv @ stiffness, zero]])
        return A_p, jnp.concatenate([zero, Dinv]), jnp.concatenate([eye, zero], axis=1)
