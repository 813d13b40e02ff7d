"""Shared test helpers: small closed loops and random states."""

import jax
import jax.numpy as jnp
import numpy as np
from reference import DenseLoop

from jaxadapt import (
    ClosedLoop,
    ClosedLoopState,
    Design,
    LinearPlant,
    ObserverState,
    RegulatorState,
    TwoLinkArm,
    make_loop,
    place_observer_poles,
)
from jaxadapt.cache import cacheable_checks
from jaxadapt.plants import AbstractArm, ThreeLinkArm
from jaxadapt.reproduce import scenario_path
from jaxadapt.scenario import load


def paper_scenario(name="fig6_7"):
    return load(scenario_path(name))


def cached_jit(fn):
    """`jax.jit(fn)`, traced with equinox's checks as NaNs (`jaxadapt.cache.cacheable_checks`):
    diffrax's save-time check is otherwise a host callback, and a program with one is
    compiled afresh in every test run instead of loaded from the persistent cache. For
    programs whose save times are valid by construction and that test no error."""
    jitted = jax.jit(fn)

    def call(*args):
        with cacheable_checks():
            return jitted(*args)

    return call


def random_linear_design(n, m, seed, switch="continuous", realisation="full", sigma0=0.3, K0=0.5):
    """A random design for an n-state, m-output linear plant in block observable form."""
    rng = np.random.default_rng(seed)
    sizes = [n // m + (1 if i < n % m else 0) for i in range(m)]
    A = np.zeros((n, n))
    C = np.zeros((m, n))
    start = 0
    for i, k in enumerate(sizes):
        A[start : start + k - 1, start + 1 : start + k] = np.eye(k - 1)  # chain of integrators
        A[start + k - 1, start : start + k] = -rng.uniform(0.5, 2.0, k)
        C[i, start] = 1.0
        start += k
    G0 = np.asarray(place_observer_poles(A, C, -np.linspace(1.0, 3.0, n)))
    A_m = -np.eye(n) * 2.0 + 0.3 * rng.standard_normal((n, n))
    design = Design(
        A=jnp.asarray(A),
        C=jnp.asarray(C),
        G0=jnp.asarray(G0),
        gamma_theta=jnp.asarray(0.7),
        A_m=jnp.asarray(A_m),
        gamma_k=jnp.asarray(1.3),
        sigma0=jnp.asarray(sigma0),
        K0=jnp.asarray(K0),
        Q=jnp.eye(n),
        mu=jnp.asarray(0.1),
        switch=switch,
        realisation=realisation,
    )
    G = 0.5 * rng.standard_normal((n, m))
    B = rng.standard_normal((n, m))
    return design, LinearPlant(A, C, G, B)


def dense_of(loop: ClosedLoop, design: Design) -> DenseLoop:
    if isinstance(loop.plant, AbstractArm):
        p = loop.plant
        name = {TwoLinkArm: "arm", ThreeLinkArm: "arm3"}[type(p)]
        plant = (name, tuple(float(getattr(p, f.name)) for f in p.parameters))
    else:
        plant = ("linear", (np.asarray(loop.plant.G), np.asarray(loop.plant.B)))
    d = design
    return DenseLoop(
        plant, d.A, d.C, d.G0, float(d.gamma_theta), d.A_m, float(d.gamma_k), float(d.sigma0), float(d.K0), d.switch
    )


def random_state(loop: ClosedLoop, key, scale=0.5) -> ClosedLoopState:
    """A random full-realisation state of the right shapes."""
    n, m = loop.observer.A.shape[0], loop.observer.C.shape[0]
    p = 2 * m if isinstance(loop.plant, AbstractArm) else n
    shapes = [(p,), (n,), (n, m), (n, m), (2 * m, n, n), (m, n), (n, n, n)]  # plant, x_hat, B_hat, G_hat, X, K, Y
    plant, x_hat, B_hat, G_hat, X, K, Y = [
        scale * jax.random.normal(k, s) for k, s in zip(jax.random.split(key, 7), shapes)
    ]
    return ClosedLoopState(plant, ObserverState(x_hat, B_hat, G_hat, X), RegulatorState(K, Y))


__all__ = ["paper_scenario", "random_linear_design", "dense_of", "random_state", "make_loop"]


def tight_solve(f, y0, t1: float, saves: int, max_steps: int = 400_000):
    """y(t) of y' = f(t, y) at `saves` even times in [0, t1], Dopri8 at rtol 1e-13 (the
    physics and filter tests' reference accuracy)."""
    import diffrax

    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, y, args: f(t, y)),
        diffrax.Dopri8(),
        0.0,
        t1,
        1e-3,
        y0,
        saveat=diffrax.SaveAt(ts=jnp.linspace(0, t1, saves)),
        stepsize_controller=diffrax.PIDController(rtol=1e-13, atol=1e-13),
        max_steps=max_steps,
    )
    return sol.ys


def energy_drift(arm, x0, t1: float):
    """max |E(t) - E(0)| / |E(0)| of an arm with no torque, and its states."""
    ys = tight_solve(lambda t, x: arm.vector_field(x, jnp.zeros(arm.size[1])), x0, t1, 51)
    E = jax.vmap(arm.energy)(ys)
    return jnp.max(jnp.abs(E - E[0])) / jnp.abs(E[0]), ys


def reduced_against_full(A_m, t1: float):
    """X_j(t) of the reduced and the full filter banks of `A_m` driven by one signal."""
    from jaxadapt import FilterBank

    s = lambda t: jnp.stack([jnp.sin(1.3 * t), jnp.cos(0.4 * t) + t / 5, jnp.exp(-t)])  # noqa: E731
    out = []
    for realisation in ("reduced", "full"):
        bank = FilterBank(jnp.asarray(A_m), realisation)
        ys = tight_solve(lambda t, F: bank.derivative(F, s(t)), bank.init(3), t1, 9, max_steps=100_000)
        out.append(jax.vmap(bank.matrices)(ys))
    return out


class SolvedArm(TwoLinkArm):
    """The paper's arm with its mass matrix D(q) inverted by `jnp.linalg.solve` (an LU
    with pivoting, which has no unrolled rule); no `kind`, so it is not registered."""

    def vector_field(self, state, u):
        d11, d12, d22 = self.mass_matrix(state[1])
        D = jnp.array([[d11, d12], [d12, d22]])
        r = D @ super().vector_field(state, u)[2:]  # D(q) q'' = r
        return jnp.concatenate([state[2:], jnp.linalg.solve(D, r)])
