"""The closed loop: plant, adaptive observer and adaptive regulator as one vector field."""

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._types import Array, Float
from .checks import check
from .observer import AdaptiveObserver, ObserverState
from .plants import AbstractPlant
from .regulator import AdaptiveRegulator, RegulatorState


class ClosedLoopState(NamedTuple):
    """Everything that evolves, each part owned by its component. Its leaves, in
    order: plant, x_hat, B_hat, G_hat, X, K, Y."""

    plant: Float[Array, " p"]
    observer: ObserverState
    regulator: RegulatorState


class Multisine(eqx.Module):
    """An external excitation r(t) = sum_k a[:, k] sin(omega_k t + phi_k), added to u
    (persistent excitation for identification; the paper's loop has none)."""

    amplitudes: Float[Array, "m k"] = eqx.field(converter=jnp.asarray)
    frequencies: Float[Array, " k"] = eqx.field(converter=jnp.asarray)
    phases: Float[Array, " k"] = eqx.field(converter=jnp.asarray)

    def __check_init__(self):
        a, w, phi = (np.shape(x) for x in (self.amplitudes, self.frequencies, self.phases))
        if len(a) != 2 or w != a[1:] or phi != a[1:]:
            raise ValueError(
                f"Multisine: amplitudes (m, k), frequencies (k,) and phases (k,), got shapes {a}, {w} and {phi}"
            )
        for name in ("amplitudes", "frequencies", "phases"):
            check(f"Multisine.{name}", getattr(self, name))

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

    def __check_init__(self):
        m, n = np.shape(self.observer.C)[-2:]
        regulator = np.shape(self.regulator.C)[:-3:-1]  # its (n, m)
        for name, size in ((type(self.plant).__name__, self.plant.size), ("the regulator", regulator)):
            if size is not None and tuple(size) != (n, m):
                raise ValueError(f"ClosedLoop: {name} has (n, m) = {tuple(size)}, the observer {(n, m)}")
        if self.excitation is not None and np.shape(self.excitation.amplitudes)[0] != m:
            raise ValueError(
                f"excitation: amplitudes must have m = {m} rows, got {np.shape(self.excitation.amplitudes)}"
            )

    def init(self, plant_state, x_hat, B_hat, G_hat, K) -> ClosedLoopState:
        """The initial state, in x_hat's dtype; every filter starts at zero, as (8) and (15) require."""
        m, n = np.shape(self.observer.C)[-2:]
        # a concrete start is checked against the plant's state size (shapes only: nothing
        # runs); a traced one may come with a plant batched along a leading axis (tuning)
        if isinstance(plant_state, jax.core.Tracer):
            p = np.shape(plant_state)
        else:
            p = jax.eval_shape(self.plant.linearisation)[0].shape[-1:]
        for name, x, shape in (
            ("plant_state", plant_state, p),
            ("x_hat", x_hat, (n,)),
            ("B_hat", B_hat, (n, m)),
            ("G_hat", G_hat, (n, m)),
            ("K", K, (m, n)),
        ):
            if np.shape(x) != shape:
                raise ValueError(f"init: {name} must have shape {shape}, got {np.shape(x)}")
            check(f"init: {name}", x)
        observer = self.observer.init(x_hat, B_hat, G_hat)
        dtype = observer.x_hat.dtype
        return ClosedLoopState(jnp.asarray(plant_state, dtype), observer, self.regulator.init(K, dtype))

    def vector_field(self, t, state: ClosedLoopState, args=None) -> ClosedLoopState:
        """d/dt of the whole closed-loop state."""
        y = self.plant.output(state.plant)
        u = self.input(t, state)
        obs = state.observer
        observer = self.observer.derivatives(obs, u, y)
        regulator = self.regulator.derivatives(state.regulator, obs.x_hat, obs.B_hat, y)
        return ClosedLoopState(self.plant.vector_field(state.plant, u), observer, regulator)

    def input(self, t, state: ClosedLoopState) -> Float[Array, " m"]:
        u = self.regulator.control(state.regulator.K, state.observer.x_hat)
        return u if self.excitation is None else u + self.excitation(t)

    def outputs(self, state: ClosedLoopState, t=None) -> dict[str, Array]:
        """y, u and e1 = C x_hat - y at one state (vmap for a trajectory); `t` is
        needed only with an excitation."""
        y = self.plant.output(state.plant)
        return {"y": y, "u": self.input(t, state), "e1": self.observer.C @ state.observer.x_hat - y}
