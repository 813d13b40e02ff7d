"""The paper's plant: a two-link planar arm with point masses, method.md (38)."""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._types import Array, Float, Scalar
from .arm import AbstractArm
from .base import Field


class TwoLinkArm(AbstractArm):
    """Two-link planar arm with point masses, angles from the upright, method.md (38).

    State `(q1, q2, q1', q2')`; output `y = q`; input `u = tau`.
    """

    L1: Scalar = eqx.field(converter=jnp.asarray, default=1.0)
    L2: Scalar = eqx.field(converter=jnp.asarray, default=1.0)
    M1: Scalar = eqx.field(converter=jnp.asarray, default=1.0)
    M2: Scalar = eqx.field(converter=jnp.asarray, default=1.0)
    g: Scalar = eqx.field(converter=jnp.asarray, default=9.81)

    kind: ClassVar[str] = "two_link_arm"
    size: ClassVar[tuple[int, int]] = (4, 2)
    parameters: ClassVar[tuple[Field, ...]] = (
        Field("L1", 1.0, unit="m", positive=True, uncertain=True),
        Field("L2", 1.0, unit="m", positive=True, uncertain=True),
        Field("M1", 1.0, unit="kg", positive=True, uncertain=True),
        Field("M2", 1.0, unit="kg", positive=True, uncertain=True),
        Field("g", 9.81, unit="m/s^2", positive=True),
    )
    initial: ClassVar[tuple[Field, ...]] = (
        Field("q0", [np.pi / 4, -np.pi / 4], "m", "rad"),
        Field("qdot0", [0.0, 0.0], "m", "rad/s"),
    )

    def mass_matrix(self, q2) -> tuple:
        """Entries (D11, D12, D22) of D(q), which depends on q2 only."""
        c = self.M2 * self.L1 * self.L2 * jnp.cos(q2)
        d22 = self.M2 * self.L2**2
        d12 = d22 + c
        d11 = (self.M1 + self.M2) * self.L1**2 + d22 + 2 * c
        return d11, d12, d22

    def vector_field(self, state, u):
        q1, q2, p1, p2 = state[0], state[1], state[2], state[3]
        d11, d12, d22 = self.mass_matrix(q2)
        h = self.M2 * self.L1 * self.L2 * jnp.sin(q2)
        s12 = self.M2 * self.L2 * self.g * jnp.sin(q1 + q2)
        coriolis1 = -h * (2 * p1 * p2 + p2**2)
        coriolis2 = h * p1**2
        gravity1 = -(self.M1 + self.M2) * self.L1 * self.g * jnp.sin(q1) - s12
        gravity2 = -s12
        r1 = u[0] - coriolis1 - gravity1
        r2 = u[1] - coriolis2 - gravity2
        det = d11 * d22 - d12**2  # closed-form 2 x 2 solve of D(q) q'' = r
        a1 = (d22 * r1 - d12 * r2) / det
        a2 = (d11 * r2 - d12 * r1) / det
        return jnp.stack([p1, p2, a1, a2])

    def energy(self, state: Float[Array, " 4"]) -> Scalar:
        """Kinetic plus potential energy; conserved when tau = 0."""
        q1, q2, p1, p2 = state[0], state[1], state[2], state[3]
        d11, d12, d22 = self.mass_matrix(q2)
        kinetic = 0.5 * (d11 * p1**2 + 2 * d12 * p1 * p2 + d22 * p2**2)
        potential = self.g * ((self.M1 + self.M2) * self.L1 * jnp.cos(q1) + self.M2 * self.L2 * jnp.cos(q1 + q2))
        return kinetic + potential

    def linearisation(self) -> tuple[Float[Array, "4 4"], Float[Array, "4 2"], Float[Array, "2 4"]]:
        """(A_p, B_p, C_p) of the arm linearised at the upright q = 0, in (q, q') coordinates."""
        d11, d12, d22 = self.mass_matrix(0.0)
        D = jnp.array([[d11, d12], [d12, d22]])
        a = self.M2 * self.L2 * self.g
        stiffness = jnp.array([[(self.M1 + self.M2) * self.L1 * self.g + a, a], [a, a]])
        return self.upright_linearisation(D, stiffness)
