"""The adaptive regulator of method.md (12), (15), (31), (32)."""

from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp

from ._types import Array, Float, Scalar
from .checks import arguments, check
from .design import safe_sqrt
from .filters import FilterBank
from .switching import SWITCH_RULES, SWITCHES, AbstractSwitch


class RegulatorState(NamedTuple):
    """The regulator's state: the gain K of (12), (31) and the filters Y of (15),
    (n, n, n) full or (n, n) reduced."""

    K: Float[Array, "m n"]
    Y: Float[Array, "n n ..."]


class AdaptiveRegulator(eqx.Module):
    """u = K x_hat with K adapted on the plant output y.

    Y_i'      = A_m Y_i + x_hat_i I                                  (15)
    K[:, i]'  = -gamma B_hat^T Y_i^T C^T y - sigma K[:, i]          (31)
    sigma     = sigma0 ||y|| s(||k||)                                (32)

    with the switching rule s of `jaxadapt.switching` ("hard" as printed, "continuous",
    differentiable in K0, or "off"). I_n (x) B_hat of (30) is never formed.
    """

    A_m: Float[Array, "n n"]
    C: Float[Array, "m n"]
    gamma: Scalar
    sigma0: Scalar
    K0: Scalar
    filters: FilterBank
    switch: AbstractSwitch

    def __init__(self, A_m, C, gamma=1.0, sigma0=0.1, K0=300.0, switch="continuous", realisation="full"):
        if switch not in SWITCHES:
            raise ValueError(f"switch must be one of {SWITCHES}, got {switch!r}")
        arguments("AdaptiveRegulator.", batch=True, A_m=(A_m, "n n"), C=(C, "m n"))
        self.A_m, self.C = jnp.asarray(A_m), jnp.asarray(C)
        for name, value, sign in (("gamma", gamma, 0), ("sigma0", sigma0, 0), ("K0", K0, 1)):
            check(f"AdaptiveRegulator.{name}", value, sign)
        self.gamma, self.sigma0, self.K0 = map(jnp.asarray, (gamma, sigma0, K0))
        self.switch = SWITCH_RULES[switch]()
        self.filters = FilterBank(self.A_m, realisation)

    def control(self, K: Float[Array, "m n"], x_hat: Float[Array, " n"]) -> Float[Array, " m"]:
        return K @ x_hat  # (12)

    def sigma(self, K: Float[Array, "m n"], y: Float[Array, " m"]) -> Scalar:
        """The switched sigma of (32)."""
        # safe_sqrt: the same values, and a zero (not NaN) derivative at y = 0 or K = 0
        k_norm = safe_sqrt(jnp.sum(K**2))
        return self.sigma0 * safe_sqrt(jnp.sum(y**2)) * self.switch(k_norm, self.K0)

    def init(self, K, dtype=None) -> RegulatorState:
        """The initial state (in K's dtype unless `dtype` is given); Y(0) = 0, as (15) requires."""
        K = jnp.asarray(K, dtype)
        if not jnp.issubdtype(K.dtype, jnp.inexact):
            K = K.astype(float)
        return RegulatorState(K, self.filters.init(K.shape[1], K.dtype))

    def derivatives(
        self, state: RegulatorState, x_hat: Float[Array, " n"], B_hat: Float[Array, "n m"], y: Float[Array, " m"]
    ) -> RegulatorState:
        """d/dt of the regulator's state, (15), (31), (32)."""
        K, Y = state
        Yi = self.filters.matrices(Y)  # (n, n, n)
        grad = B_hat.T @ jnp.einsum("ikn,k->ni", Yi, self.C.T @ y)  # column i: B_hat^T Y_i^T C^T y
        K_dot = -self.gamma * grad - self.sigma(K, y) * K
        return RegulatorState(K_dot, self.filters.derivative(Y, x_hat))
