"""A three-link planar arm with point masses held upright (n = 6, m = 3): the scheme
beyond the paper's plant.

Link l has length L_l and a point mass M_l at its tip; q are relative angles from the
upright, so the links' absolute angles are phi = S q with S lower-triangular ones.
With w_l = M_l + ... + M_3 (the mass at or beyond link l's tip), the kinetic energy is
(1/2) phi'^T D_phi phi' with D_phi[a, b] = L_a L_b w_max(a, b) cos(phi_a - phi_b), and
the potential V = g sum_l w_l L_l cos(phi_l). Lagrange: D(q) q'' + h(q, q') + dV/dq = tau
with D = S^T D_phi S and h = D' q' - d/dq (q'^T D q' / 2), the latter by automatic
differentiation (plain arithmetic: the batch engine's layout applies to it).
"""

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._types import Array, Float, Scalar
from .arm import AbstractArm
from .base import Field

#: phi = S q: absolute link angles from relative joint angles
S = np.tril(np.ones((3, 3)))


class ThreeLinkArm(AbstractArm):
    """Three-link planar arm with point masses, angles from the upright.

    State `(q1, q2, q3, q1', q2', q3')`; output `y = q`; input `u = tau`.
    """

    L1: Scalar = eqx.field(converter=jnp.asarray, default=1.0)
    L2: Scalar = eqx.field(converter=jnp.asarray, default=1.0)
    L3: Scalar = eqx.field(converter=jnp.asarray, default=1.0)
    M1: Scalar = eqx.field(converter=jnp.asarray, default=1.0)
    M2: Scalar = eqx.field(converter=jnp.asarray, default=1.0)
    M3: Scalar = eqx.field(converter=jnp.asarray, default=1.0)
    g: Scalar = eqx.field(converter=jnp.asarray, default=9.81)

    kind: ClassVar[str] = "three_link_arm"
    size: ClassVar[tuple[int, int]] = (6, 3)
    parameters: ClassVar[tuple[Field, ...]] = (
        *(Field(f"L{i}", 1.0, unit="m", positive=True, uncertain=True) for i in (1, 2, 3)),
        *(Field(f"M{i}", 1.0, unit="kg", positive=True, uncertain=True) for i in (1, 2, 3)),
        Field("g", 9.81, unit="m/s^2", positive=True),
    )
    initial: ClassVar[tuple[Field, ...]] = (
        Field("q0", [np.pi / 12, -np.pi / 12, np.pi / 12], "m", "rad"),
        Field("qdot0", [0.0, 0.0, 0.0], "m", "rad/s"),
    )

    def _weights(self):
        return self.M1 + self.M2 + self.M3, self.M2 + self.M3, self.M3

    def mass_matrix(self, q: Float[Array, " 3"]) -> Float[Array, "3 3"]:
        """D(q) = S^T D_phi S (module docstring)."""
        L, w = (self.L1, self.L2, self.L3), self._weights()
        phi = (q[0], q[0] + q[1], q[0] + q[1] + q[2])
        rows = [
            [L[a] * L[b] * w[max(a, b)] * (1.0 if a == b else jnp.cos(phi[a] - phi[b])) for b in range(3)]
            for a in range(3)
        ]
        return S.T @ jnp.stack([jnp.stack(r) for r in rows]) @ S

    def potential(self, q: Float[Array, " 3"]) -> Scalar:
        L, w = (self.L1, self.L2, self.L3), self._weights()
        phi = S @ q
        return self.g * sum(w[i] * L[i] * jnp.cos(phi[i]) for i in range(3))

    def _gravity(self, q):
        """dV/dq = S^T dV/dphi, in closed form."""
        L, w = (self.L1, self.L2, self.L3), self._weights()
        phi = S @ q
        return S.T @ jnp.stack([-self.g * w[i] * L[i] * jnp.sin(phi[i]) for i in range(3)])

    def vector_field(self, state, u):
        q, p = state[:3], state[3:]
        Dp = jax.jvp(lambda q_: self.mass_matrix(q_) @ p, (q,), (p,))[1]  # D' q'
        dT = jax.grad(lambda q_: 0.5 * p @ self.mass_matrix(q_) @ p)(q)  # d/dq (q'^T D q' / 2)
        r = u - (Dp - dT) - self._gravity(q)
        D = self.mass_matrix(q)
        # closed-form 3 x 3 solve of D q'' = r (D symmetric), by its adjugate
        (a, b, c), (_, d, e), (_, _, f) = D[0], D[1], D[2]
        A11, A12, A13 = d * f - e * e, c * e - b * f, b * e - c * d
        A22, A23, A33 = a * f - c * c, b * c - a * e, a * d - b * b
        det = a * A11 + b * A12 + c * A13
        acc = (
            jnp.stack(
                [
                    A11 * r[0] + A12 * r[1] + A13 * r[2],
                    A12 * r[0] + A22 * r[1] + A23 * r[2],
                    A13 * r[0] + A23 * r[1] + A33 * r[2],
                ]
            )
            / det
        )
        return jnp.concatenate([p, acc])

    def energy(self, state: Float[Array, " 6"]) -> Scalar:
        """Kinetic plus potential energy; conserved when tau = 0."""
        q, p = state[:3], state[3:]
        return 0.5 * p @ self.mass_matrix(q) @ p + self.potential(q)

    def linearisation(self) -> tuple[Float[Array, "6 6"], Float[Array, "6 3"], Float[Array, "3 6"]]:
        """(A_p, B_p, C_p) at the upright: D(0) q'' = S^T diag(g w_l L_l) S q + tau."""
        L, w = (self.L1, self.L2, self.L3), self._weights()
        stiffness = S.T @ jnp.diag(jnp.stack([self.g * w[i] * L[i] for i in range(3)])) @ S
        return self.upright_linearisation(self.mass_matrix(jnp.zeros(3)), stiffness)
