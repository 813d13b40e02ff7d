"""The closed loop: plant, adaptive observer and adaptive regulator as one vector field."""

from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp

from ._types import Array, Float
from .observer import AdaptiveObserver
from .plants import AbstractPlant
from .regulator import AdaptiveRegulator


class ClosedLoopState(NamedTuple):
    """Everything that evolves. Filter shapes depend on the realisation:
    X is (2m, n, n) full or (2m, n) reduced; Y is (n, n, n) full or (n, n) reduced."""

    plant: Float[Array, " p"]
    x_hat: Float[Array, " n"]
    B_hat: Float[Array, "n m"]
    G_hat: Float[Array, "n m"]
    X: Float[Array, "2m n ..."]
    K: Float[Array, "m n"]
    Y: Float[Array, "n n ..."]


class Multisine(eqx.Module):
    """An external excitation r(t) = sum_k a[:, k] sin(omega_k t + phi_k), added to u
    (persistent excitation for identification; the paper's loop has none)."""

    amplitudes: Float[Array, "m k"] = eqx.field(converter=jnp.asarray)
    frequencies: Float[Array, " k"] = eqx.field(converter=jnp.asarray)
    phases: Float[Array, " k"] = eqx.field(converter=jnp.asarray)

    def __call__(self, t) -> Float[Array, " m"]:
        return self.amplitudes @ jnp.sin(self.frequencies * t + self.phases)


class ClosedLoop(eqx.Module):
    """Plant + observer (4), (7), (8) + regulator (12), (15), (31), (32).

    The plant receives u = K x_hat (+ r(t) when an `excitation` is given); the
    observer sees that u and y."""

    plant: AbstractPlant
    observer: AdaptiveObserver
    regulator: AdaptiveRegulator
    excitation: Multisine | None = None

    def init(self, plant_state, x_hat, B_hat, G_hat, K) -> ClosedLoopState:
        """The initial state; every filter starts at zero, as (8) and (15) require."""
        x_hat = jnp.asarray(x_hat)
        m, n = jnp.shape(K)
        dtype = x_hat.dtype
        return ClosedLoopState(
            plant=jnp.asarray(plant_state, dtype),
            x_hat=x_hat,
            B_hat=jnp.asarray(B_hat, dtype),
            G_hat=jnp.asarray(G_hat, dtype),
            X=self.observer.filters.init(2 * m, dtype),
            K=jnp.asarray(K, dtype),
            Y=self.regulator.filters.init(n, dtype),
        )

    def vector_field(self, t, state: ClosedLoopState, args=None) -> ClosedLoopState:
        """d/dt of the whole closed-loop state."""
        y = self.plant.output(state.plant)
        u = self.input(t, state)
        x_hat_dot, B_hat_dot, G_hat_dot, X_dot = self.observer.derivatives(
            state.x_hat, state.B_hat, state.G_hat, state.X, u, y
        )
        K_dot, Y_dot = self.regulator.derivatives(state.K, state.Y, state.x_hat, state.B_hat, y)
        return ClosedLoopState(
            plant=self.plant.vector_field(state.plant, u),
            x_hat=x_hat_dot,
            B_hat=B_hat_dot,
            G_hat=G_hat_dot,
            X=X_dot,
            K=K_dot,
            Y=Y_dot,
        )

    def input(self, t, state: ClosedLoopState) -> Float[Array, " m"]:
        u = self.regulator.control(state.K, state.x_hat)
        return u if self.excitation is None else u + self.excitation(t)

    def outputs(self, state: ClosedLoopState, t=None) -> dict[str, Array]:
        """y, u and e1 = C x_hat - y at one state (vmap for a trajectory); `t` is
        needed only with an excitation."""
        y = self.plant.output(state.plant)
        return {"y": y, "u": self.input(t, state), "e1": self.observer.C @ state.x_hat - y}
