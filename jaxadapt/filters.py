"""Banks of Kronecker-structured filters F_j' = A F_j + s_j I_n, F_j(0) = 0.

These are the observer's X_j of (8) (A = A0, s = w) and the regulator's Y_i of
(15) (A = A_m, s = x_hat). Two realisations, the same signals:

- `"full"`: each F_j is an n x n state, integrated as written;
- `"reduced"`: F_j(t) = sum_k N_k z_jk(t), where adj(sI - A) = sum_k N_k s^(n-1-k)
  (Faddeev-LeVerrier) and z_j is the n-state companion filter of s_j with
  z_jk = s^(n-1-k) / det(sI - A) s_j. Exact, and n times fewer states.
"""

import equinox as eqx
import jax.numpy as jnp

from ._types import Array, Float
from .checks import arguments, hurwitz

REALISATIONS = ("full", "reduced")


def faddeev_leverrier(A: Float[Array, "n n"]) -> tuple[Float[Array, " n"], Float[Array, "n n n"]]:
    """Coefficients a_1..a_n of det(sI - A) = s^n + a_1 s^(n-1) + ... + a_n, and
    the matrices N_0..N_{n-1} with adj(sI - A) = sum_k N_k s^(n-1-k)."""
    arguments("faddeev_leverrier", A=(A, "n n"))
    n = A.shape[0]
    eye = jnp.eye(n, dtype=A.dtype)
    N, coeffs, Nk = [], [], eye
    for k in range(1, n + 1):
        N.append(Nk)
        AN = A @ Nk
        ak = -jnp.trace(AN) / k
        coeffs.append(ak)
        Nk = AN + ak * eye
    return jnp.stack(coeffs), jnp.stack(N)


class FilterBank(eqx.Module):
    """p filters F_j' = A F_j + s_j I sharing one Hurwitz matrix A."""

    A: Float[Array, "n n"]
    coeffs: Float[Array, " n"]
    adjugate: Float[Array, "n n n"]
    realisation: str = eqx.field(static=True)

    def __init__(self, A, realisation: str = "full"):
        if realisation not in REALISATIONS:
            raise ValueError(f"realisation must be one of {REALISATIONS}, got {realisation!r}")
        arguments("FilterBank.", batch=True, A=(A, "n n"))
        hurwitz("FilterBank: the filters' matrix (A + G0 C, or A_m)", A)  # where concrete: traced A is the caller's
        self.A = jnp.asarray(A)
        self.realisation = realisation
        if realisation == "reduced":
            self.coeffs, self.adjugate = faddeev_leverrier(self.A)
        else:
            n = self.A.shape[0]
            self.coeffs, self.adjugate = jnp.zeros((0,)), jnp.zeros((0, n, n))

    def init(self, p: int, dtype=float) -> Float[Array, "p n ..."]:
        n = self.A.shape[0]
        shape = (p, n, n) if self.realisation == "full" else (p, n)
        return jnp.zeros(shape, dtype)

    def derivative(self, F: Float[Array, "p n ..."], s: Float[Array, " p"]) -> Float[Array, "p n ..."]:
        """d/dt of the bank's state driven by the p signals s."""
        if self.realisation == "full":
            n = self.A.shape[0]
            return jnp.einsum("ik,pkj->pij", self.A, F) + s[:, None, None] * jnp.eye(n)
        # companion form: z_k' = z_{k+1}; z_n' = -a_n z_1 - ... - a_1 z_n + s, so that
        # the state z_j reversed is (z_j,n-1, ..., z_j,0) with z_jk = s^(n-1-k)/det s_j.
        last = s - F @ self.coeffs[::-1]
        return jnp.concatenate([F[:, 1:], last[:, None]], axis=1)

    def matrices(self, F: Float[Array, "p n ..."]) -> Float[Array, "p n n"]:
        """The filters' n x n matrices F_j."""
        if self.realisation == "full":
            return F
        # F[:, i] holds s^i / det s_j, the coefficient of N_{n-1-i}
        return jnp.einsum("pi,inm->pnm", F, self.adjugate[::-1])
