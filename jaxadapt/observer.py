"""The adaptive observer of method.md (4), (7), (8)."""

from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp

from ._types import Array, Float, Scalar
from .checks import arguments, check
from .filters import FilterBank


class ObserverState(NamedTuple):
    """The observer's state: the estimates x_hat (4), B_hat, G_hat (7) and the
    filters X of (8), (2m, n, n) full or (2m, n) reduced."""

    x_hat: Float[Array, " n"]
    B_hat: Float[Array, "n m"]
    G_hat: Float[Array, "n m"]
    X: Float[Array, "2m n ..."]


class AdaptiveObserver(eqx.Module):
    """Estimates x, B and G of form (2) from u and y.

    x_hat' = A0 x_hat + (G_hat - G0) y + B_hat u + v,   A0 = A + G0 C     (4)
    X_j'   = A0 X_j + w_j I,   w = [u; y]                                  (8)
    theta' = -gamma X^T C^T e1,   theta = vec([B_hat, G_hat])              (7)
    v      = X theta'

    X theta is evaluated as sum_j X_j theta_j (theta_j a column of [B_hat, G_hat]);
    the dense n x 2mn product is never formed.
    """

    A: Float[Array, "n n"]
    C: Float[Array, "m n"]
    G0: Float[Array, "n m"]
    gamma: Scalar
    filters: FilterBank

    def __init__(self, A, C, G0, gamma=1.0, realisation: str = "full"):
        arguments("AdaptiveObserver.", batch=True, A=(A, "n n"), C=(C, "m n"), G0=(G0, "n m"))
        self.A, self.C, self.G0 = jnp.asarray(A), jnp.asarray(C), jnp.asarray(G0)
        check("AdaptiveObserver.gamma", gamma, 0)
        self.gamma = jnp.asarray(gamma)
        self.filters = FilterBank(self.A + self.G0 @ self.C, realisation)

    @property
    def A0(self) -> Float[Array, "n n"]:
        return self.filters.A

    def init(self, x_hat, B_hat, G_hat, dtype=None) -> ObserverState:
        """The initial state (in x_hat's dtype unless `dtype` is given); X(0) = 0, as (8) requires."""
        x_hat = jnp.asarray(x_hat, dtype)
        if not jnp.issubdtype(x_hat.dtype, jnp.inexact):  # integers would truncate every state
            x_hat = x_hat.astype(float)
        dtype = x_hat.dtype
        m = jnp.shape(B_hat)[1]
        return ObserverState(
            x_hat, jnp.asarray(B_hat, dtype), jnp.asarray(G_hat, dtype), self.filters.init(2 * m, dtype)
        )

    def derivatives(self, state: ObserverState, u: Float[Array, " m"], y: Float[Array, " m"]) -> ObserverState:
        """d/dt of the observer's state, (4), (7), (8)."""
        x_hat, B_hat, G_hat, X = state
        m = y.shape[0]
        Xj = self.filters.matrices(X)  # (2m, n, n)
        e1 = self.C @ x_hat - y
        grad = jnp.einsum("jkn,k->nj", Xj, self.C.T @ e1)  # column j is X_j^T C^T e1
        theta_dot = -self.gamma * grad  # (n, 2m) = [B_hat', G_hat']
        v = jnp.einsum("jnk,kj->n", Xj, theta_dot)  # sum_j X_j theta_j'
        x_hat_dot = self.A0 @ x_hat + (G_hat - self.G0) @ y + B_hat @ u + v
        X_dot = self.filters.derivative(X, jnp.concatenate([u, y]))
        return ObserverState(x_hat_dot, theta_dot[:, :m], theta_dot[:, m:], X_dot)
