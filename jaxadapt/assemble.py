"""From design constants and a plant to a closed loop and its initial state."""

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._types import Array, Float, Scalar
from .checks import arguments, check, hurwitz, positive_definite
from .closed_loop import ClosedLoop, ClosedLoopState
from .design import spr_pair
from .observer import AdaptiveObserver
from .plants import AbstractPlant
from .regulator import AdaptiveRegulator
from .switching import SWITCHES
from .unroll import batched_lapack_calls


class Design(eqx.Module):
    """The designer's constants (all arrays, so they can be vmapped or differentiated).

    `Q` and `mu` do not enter the simulated loop: they define the SPR pair (16)
    and the certificate margin of Theorem 3 (method.md)."""

    A: Float[Array, "n n"]
    C: Float[Array, "m n"]
    G0: Float[Array, "n m"]
    gamma_theta: Scalar
    A_m: Float[Array, "n n"]
    gamma_k: Scalar
    sigma0: Scalar
    K0: Scalar
    Q: Float[Array, "n n"]
    mu: Scalar
    switch: str = eqx.field(static=True, default="continuous")
    realisation: str = eqx.field(static=True, default="full")

    def __check_init__(self):
        if self.switch not in SWITCHES:
            raise ValueError(f"Design.switch must be one of {SWITCHES}, got {self.switch!r}")
        shapes = {"A": "n n", "C": "m n", "G0": "n m", "A_m": "n n", "Q": "n n"}
        arguments("Design.", finite=False, batch=True, **{k: (getattr(self, k), v) for k, v in shapes.items()})
        signs = {**dict.fromkeys(shapes), "gamma_theta": 0, "gamma_k": 0, "sigma0": 0, "K0": 1, "mu": 1}
        for name, sign in signs.items():
            value = getattr(self, name)
            undefined = name == "mu" and not isinstance(value, jax.core.Tracer) and np.all(np.isnan(value))
            if not undefined:  # mu is NaN where the SPR construction (16) fails
                check(f"Design.{name}", value, sign)
        if np.ndim(self.Q) == 2:
            positive_definite("Design.Q", self.Q)
        if np.ndim(self.A_m) == 2:
            hurwitz("Design.A_m", self.A_m)
        parts = (self.A, self.G0, self.C)
        if np.ndim(self.A) == 2 and not any(isinstance(x, jax.core.Tracer) for x in parts):
            A, G0, C = (np.asarray(x) for x in parts)  # numpy: nothing to compile
            hurwitz("Design: A + G0 C", A + G0 @ C)


class Initial(NamedTuple):
    """Initial plant state and the controller's initial estimates."""

    plant: Float[Array, " p"]
    x_hat: Float[Array, " n"]
    B_hat: Float[Array, "n m"]
    G_hat: Float[Array, "n m"]
    K: Float[Array, "m n"]


def make_loop(plant: AbstractPlant, design: Design) -> ClosedLoop:
    """The closed loop of `plant` under `design`; their sizes (n, m) must agree."""
    d = design
    return ClosedLoop(
        plant,
        AdaptiveObserver(d.A, d.C, d.G0, d.gamma_theta, realisation=d.realisation),
        AdaptiveRegulator(d.A_m, d.C, d.gamma_k, d.sigma0, d.K0, d.switch, realisation=d.realisation),
    )


def vmap_calls_lapack(plant: AbstractPlant, state_shape: tuple, m: int) -> bool:
    """Does the vector field of `plant` (a rollout's: its leaves' shapes are read, not
    their values), vmapped over rollouts of state shape `state_shape` and `m` inputs,
    call jaxlib's CPU LAPACK kernels (a `jnp.linalg` call)? Then the paths that vmap
    the plant (`--engine diffrax`, tuning's forward and reverse passes) run one
    program at a time: a batched LAPACK call in programs run side by side can hang
    XLA's CPU client (`jaxadapt.unroll.batched_lapack_calls`). Checked once per plant
    structure and shapes."""
    leaves, treedef = jax.tree_util.tree_flatten(plant)
    shapes = tuple((tuple(np.shape(x)), jnp.result_type(x)) for x in leaves)
    key = (treedef, shapes, tuple(state_shape), int(m))
    if key not in _VMAP_LAPACK:
        two = lambda shape, dtype=jnp.result_type(float): jax.ShapeDtypeStruct((2, *shape), dtype)  # noqa: E731
        batch = jax.tree_util.tree_unflatten(treedef, [two(*sd) for sd in shapes])
        field = jax.vmap(lambda p, x, u: p.vector_field(x, u))
        _VMAP_LAPACK[key] = bool(batched_lapack_calls(jax.jit(field).lower(batch, two(state_shape), two((m,)))))
    return _VMAP_LAPACK[key]


#: `vmap_calls_lapack`'s answers, per plant structure and shapes
_VMAP_LAPACK: dict = {}


def initial_state(loop: ClosedLoop, init: Initial) -> ClosedLoopState:
    return loop.init(init.plant, init.x_hat, init.B_hat, init.G_hat, init.K)


def perturb_estimates(key, init: Initial, spread_B_hat=0.0, spread_G_hat=0.0, spread_K=0.0) -> Initial:
    """Random initial estimates around `init`: each entry x -> x (1 + r N(0, 1)),
    independently, with spread r per matrix. Structural zeros stay zero."""
    for name, r in (("spread_B_hat", spread_B_hat), ("spread_G_hat", spread_G_hat), ("spread_K", spread_K)):
        check(f"perturb_estimates: {name}", r, 0)
    kB, kG, kK = jax.random.split(key, 3)

    def scale(k, x, r):
        if isinstance(r, int | float) and r == 0:  # x (1 + 0 N) is x: no draw to compile
            return x
        return x * (1 + r * jax.random.normal(k, jnp.shape(x), jnp.result_type(x)))

    return init._replace(
        B_hat=scale(kB, init.B_hat, spread_B_hat),
        G_hat=scale(kG, init.G_hat, spread_G_hat),
        K=scale(kK, init.K, spread_K),
    )


def spr_certificate(design: Design) -> tuple[Float[Array, "n n"], Float[Array, "n m"], Scalar]:
    """(P, D, mu_sup) of the SPR construction (16) for this design."""
    return spr_pair(design.A_m, design.C, design.Q)
