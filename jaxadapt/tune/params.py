"""Tunable design constants: unconstrained leaves and the maps that make them valid.

Every leaf of `Tunable` is an unconstrained real array. `Tunable.design()` maps
them to a `Design` that is valid for *any* real values, by construction, never
by clipping:

    observer poles  p_i = -s (softplus(r_i) + eps)      -> G0 by Ackermann, A0 = A + G0 C Hurwitz
    reference poles p_i = -s (softplus(r_i) + eps)      -> A_m = arm_reference_model(T, p), Hurwitz
    Q               = n (L L^T + eps I) / tr(L L^T + eps I),  L = tril(r)    (Q > 0, tr Q = n)
    mu              = mu_sup(A_m, Q) (eps + (1 - 2 eps) sigmoid(r))          (0 < mu < mu_sup)
    gamma_theta, gamma_k, sigma0, K0 = s (softplus(r) + eps)                 (positive)
    K(0)            = (K*_nominal(A_m) + s_K r_K) (.) factor                  (additive offset)

Two optional leaves, absent (None) unless asked for, replace the per-joint poles
with full matrices, Hurwitz with the margin alpha = `Frame.margin` (`hurwitz`):

    G0_full   X1, X2 -> G0 with eig(A + G0 C) = eig(X1) U eig(X2), Re <= -alpha   (coupled G0)
    A_m_full  X1, X2 -> q'' = -X1 X2 q + (X1 + X2) q', A_m = T [[0, I], [-Kp, -Kd]] T^-1

Each positive map carries the scale `s` of its default value, so that a raw step
of 0.1 moves the constant by about 10 % whatever its size. Q's trace is fixed
because the certificate margin (35) is homogeneous of degree one in Q: without
the normalisation a certificate penalty would be "won" by shrinking Q.
"""

from collections.abc import Iterable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._types import Array, Float, Scalar
from ..assemble import Design
from ..design import arm_reference_model, matching_gain, place_observer_poles, spr_pair
from .hurwitz import EPS as HURWITZ_EPS
from .hurwitz import MARGIN, HurwitzFactors, diagonal_factors, full_observer_gain, full_reference_model, observer_blocks

#: relative floor of every positive map (keeps constants strictly valid in float64)
EPS = 1e-6
#: the leaves a user may train, all together
LEAVES = ("observer_poles", "reference_poles", "Q", "mu", "gamma_theta", "gamma_k", "sigma0", "K0", "K_offset")
#: the optional full-matrix leaves, each with the pole leaf it replaces
FULL_LEAVES = {"G0_full": "observer_poles", "A_m_full": "reference_poles"}
#: every trainable name
TRAINABLE = LEAVES + tuple(FULL_LEAVES)


def positive(raw, scale=1.0):
    """s (softplus(r) + eps) > 0 for every real r (s > 0)."""
    return scale * (jax.nn.softplus(raw) + EPS)


def inverse_positive(value, scale=1.0):
    """The r with positive(r, scale) = value (value > scale eps)."""
    z = np.asarray(value, dtype=float) / scale - EPS
    if np.any(z <= 0):
        raise ValueError(f"positive: value {value} is not above the floor {scale * EPS}")
    return np.where(z > 30, z, np.log(np.expm1(np.minimum(z, 30))))


def unit_interval(raw):
    """eps + (1 - 2 eps) sigmoid(r), strictly inside (0, 1)."""
    return EPS + (1 - 2 * EPS) * jax.nn.sigmoid(raw)


def inverse_unit_interval(value):
    z = (np.asarray(value, dtype=float) - EPS) / (1 - 2 * EPS)
    if np.any((z <= 0) | (z >= 1)):
        raise ValueError(f"unit_interval: value {value} is outside (eps, 1 - eps)")
    return np.log(z) - np.log1p(-z)


def spd_normalised(raw: Float[Array, "n n"]) -> Float[Array, "n n"]:
    """n (L L^T + eps I) / tr(L L^T + eps I) with L = tril(raw): symmetric positive
    definite with trace n for every real raw."""
    n = raw.shape[0]
    L = jnp.tril(raw)
    S = L @ L.T + EPS * jnp.eye(n, dtype=raw.dtype)
    S = 0.5 * (S + S.T)
    return n * S / jnp.trace(S)


def inverse_spd_normalised(Q) -> np.ndarray:
    """A raw L with spd_normalised(L) = Q / tr(Q) * n (Q symmetric positive definite)."""
    Q = np.asarray(Q, dtype=float)
    n = Q.shape[0]
    S = Q / np.trace(Q) * n  # any positive multiple of (L L^T + eps I) will do; take c = 1
    return np.linalg.cholesky(S - EPS * np.eye(n))


def _freeze(x) -> tuple:
    return tuple(map(tuple, np.asarray(x, dtype=float).tolist()))


class Frame(eqx.Module):
    """The fixed data the parametrisation needs: the observer's (A, C), the
    nominal arm's (G, B, T) and the scales of the defaults. Never trained.

    (A, C) are static (hashable tuples): pole placement needs C's structure at
    trace time, and A, C are the designer's fixed choices."""

    A_: tuple = eqx.field(static=True, converter=_freeze)
    C_: tuple = eqx.field(static=True, converter=_freeze)
    G_nominal: Float[Array, "n m"]
    B_nominal: Float[Array, "n m"]
    T: Float[Array, "n n"]
    observer_scale: Float[Array, " n"]
    reference_scale: Float[Array, " n"]
    scalar_scale: Float[Array, " 4"]  # gamma_theta, gamma_k, sigma0, K0
    K_scale: Scalar
    switch: str = eqx.field(static=True, default="continuous")
    realisation: str = eqx.field(static=True, default="reduced")
    margin: float = eqx.field(static=True, default=MARGIN)  # Hurwitz margin alpha of the full leaves

    @property
    def A(self) -> np.ndarray:
        return np.array(self.A_)

    @property
    def C(self) -> np.ndarray:
        return np.array(self.C_)


class Tunable(eqx.Module):
    """The design constants as unconstrained leaves (see the module docstring).

    Train a subset with `eqx.partition(tunable, filter_spec(tunable, names))`.
    `frame` holds fixed data and is never trained. `G0_full` and `A_m_full` are
    None unless built (`tunable_from_scenario(..., full=...)`); when present they
    define G0 and A_m, and the pole leaves they replace are unused."""

    observer_poles: Float[Array, " n"]
    reference_poles: Float[Array, " n"]
    Q: Float[Array, "n n"]
    mu: Scalar
    gamma_theta: Scalar
    gamma_k: Scalar
    sigma0: Scalar
    K0: Scalar
    K_offset: Float[Array, "m n"]
    frame: Frame
    G0_full: HurwitzFactors | None = None
    A_m_full: HurwitzFactors | None = None

    # ---- the valid constants
    def observer_pole_values(self) -> Float[Array, " n"]:
        return -positive(self.observer_poles, self.frame.observer_scale)

    def reference_pole_values(self) -> Float[Array, " n"]:
        return -positive(self.reference_poles, self.frame.reference_scale)

    def scalars(self) -> dict:
        s = self.frame.scalar_scale
        return {
            "gamma_theta": positive(self.gamma_theta, s[0]),
            "gamma_k": positive(self.gamma_k, s[1]),
            "sigma0": positive(self.sigma0, s[2]),
            "K0": positive(self.K0, s[3]),
        }

    def G0(self) -> Float[Array, "n m"]:
        f = self.frame
        if self.G0_full is not None:
            return full_observer_gain(f.A, f.C, *self.G0_full.matrices(f.margin))
        return place_observer_poles(f.A, f.C, self.observer_pole_values())

    def A_m(self) -> Float[Array, "n n"]:
        f = self.frame
        if self.A_m_full is not None:
            return full_reference_model(f.T, *self.A_m_full.matrices(f.margin))
        return arm_reference_model(f.T, self.reference_pole_values())

    def Q_value(self) -> Float[Array, "n n"]:
        return spd_normalised(self.Q)

    def mu_value(self, A_m=None, Q=None) -> Scalar:
        A_m = self.A_m() if A_m is None else A_m
        Q = self.Q_value() if Q is None else Q
        _, _, mu_sup = spr_pair(A_m, self.frame.C, Q)
        return mu_sup * unit_interval(self.mu)

    def design(self, switch: str | None = None) -> Design:
        """The `Design` these leaves stand for (valid for every real leaf value)."""
        f = self.frame
        A_m, Q = self.A_m(), self.Q_value()
        s = self.scalars()
        return Design(
            A=jnp.asarray(f.A),
            C=jnp.asarray(f.C),
            G0=self.G0(),
            gamma_theta=s["gamma_theta"],
            A_m=A_m,
            gamma_k=s["gamma_k"],
            sigma0=s["sigma0"],
            K0=s["K0"],
            Q=Q,
            mu=self.mu_value(A_m, Q),
            switch=f.switch if switch is None else switch,
            realisation=f.realisation,
        )

    def nominal_gain(self, A_m=None) -> Float[Array, "m n"]:
        """K* of the nominal arm for this A_m (the centre of the random K(0))."""
        f = self.frame
        A_m = self.A_m() if A_m is None else A_m
        return matching_gain(f.A, f.C, f.G_nominal, f.B_nominal, A_m)[0]

    def initial_gain(self, factor: Float[Array, "m n"] | None = None, A_m=None) -> Float[Array, "m n"]:
        """K(0) = (K*_nominal(A_m) + s_K K_offset) (.) factor; `factor` holds a sample's
        multiplicative perturbation (None: the nominal initialisation). This is what a
        scenario file with `K_init` = the bracket and `[random_init]` draws."""
        K = self.nominal_gain(A_m) + self.frame.K_scale * self.K_offset
        return K if factor is None else K * factor


def tunable_from_scenario(
    scenario,
    observer_poles,
    reference_poles,
    switch="continuous",
    realisation="reduced",
    full: Iterable[str] = (),
    margin: float = MARGIN,
):
    """A `Tunable` whose design equals the scenario's (given the poles it was built from).

    `observer_poles` must reproduce the scenario's G0 and `reference_poles` its A_m
    (checked); the scalars, Q and mu are read from the scenario's design. `full` names
    the optional leaves (`FULL_LEAVES`) to build, at the diagonal factors of those
    poles (`hurwitz.diagonal_factors`), with Hurwitz margin `margin`: every pole must
    lie below -margin."""
    d, (G_nom, B_nom, T) = scenario.design, scenario.nominal
    obs = np.asarray(observer_poles, dtype=float)
    ref = np.asarray(reference_poles, dtype=float)
    if np.any(obs >= 0) or np.any(ref >= 0):
        raise ValueError("observer and reference poles must be negative")
    place_observer_poles(d.A, d.C, obs)  # raises unless C has the block structure pole placement needs
    scalars = {name: float(getattr(d, name)) for name in ("gamma_theta", "gamma_k", "sigma0", "K0")}
    for name, value in scalars.items():
        if not value > 0:
            raise ValueError(f"{name}: the base scenario's value {value} is not positive (the tuned map is positive)")
    cfg_K = np.asarray(scenario.initial.K)
    frame = Frame(
        A_=d.A,
        C_=d.C,
        G_nominal=jnp.asarray(G_nom),
        B_nominal=jnp.asarray(B_nom),
        T=jnp.asarray(T),
        observer_scale=jnp.asarray(np.abs(obs)),
        reference_scale=jnp.asarray(np.abs(ref)),
        scalar_scale=jnp.asarray(list(scalars.values())),
        K_scale=jnp.asarray(0.1 * float(np.mean(np.abs(cfg_K))) if np.any(cfg_K) else 1.0),
        switch=switch,
        realisation=realisation,
        margin=float(margin),
    )
    P_sup = spr_pair(d.A_m, d.C, d.Q)[2]
    m, n = d.C.shape
    tunable = Tunable(
        observer_poles=jnp.asarray(inverse_positive(-obs, np.abs(obs))),
        reference_poles=jnp.asarray(inverse_positive(-ref, np.abs(ref))),
        Q=jnp.asarray(inverse_spd_normalised(d.Q)),
        mu=jnp.asarray(inverse_unit_interval(float(d.mu) / float(P_sup))),
        **{name: jnp.asarray(inverse_positive(value, value)) for name, value in scalars.items()},
        K_offset=jnp.zeros((m, n)),
        frame=frame,
        **_full_leaves(tuple(full), d, obs, ref, float(margin)),
    )
    new = tunable.design()
    checks = (("observer_poles", obs, "G0", new.G0, d.G0), ("reference_poles", ref, "A_m", new.A_m, d.A_m))
    for key, poles, name, a, b in checks:
        if not np.allclose(np.asarray(a), np.asarray(b), rtol=1e-8, atol=1e-8 * (1 + np.max(np.abs(np.asarray(b))))):
            why = ""
            if np.asarray(a).dtype == np.float32:  # the check is to 1e-8: never met in float32
                why = " to 1e-8 in float32: tuning runs in float64 (jax_enable_x64; leave out --float32)"
            raise ValueError(f"{key}: {poles.tolist()} do not reproduce the base scenario's {name}{why}")
    return tunable


def _full_leaves(full: tuple, design, obs, ref, margin: float) -> dict:
    """The requested full-matrix leaves at the diagonal factors of the given poles."""
    unknown = [x for x in full if x not in FULL_LEAVES]
    if unknown:
        raise ValueError(f"unknown full leaves {unknown} (known: {', '.join(FULL_LEAVES)})")
    if full and not margin > 0:
        raise ValueError(f"hurwitz_margin: must be positive, got {margin}")
    out = {}
    if "G0_full" in full:
        observer_blocks(design.A, design.C)  # raises unless the blocks have size 2
        out["G0_full"] = _factors("observer_poles", obs, margin)
    if "A_m_full" in full:
        m, n = np.shape(design.C)
        if n != 2 * m:
            raise ValueError(f"A_m_full: needs q'' = -Kp q - Kd q' with n = 2 m, got n = {n}, m = {m}")
        out["A_m_full"] = _factors("reference_poles", ref, margin)
    return out


def _factors(key: str, poles, margin: float) -> HurwitzFactors:
    if np.any(np.asarray(poles) >= -(margin + HURWITZ_EPS)):
        raise ValueError(f"{key}: {np.asarray(poles).tolist()} must all lie below -hurwitz_margin = -{margin:g}")
    return diagonal_factors(poles, margin)


def filter_spec(tunable: Tunable, names: Iterable[str]) -> Tunable:
    """A pytree of bools like `tunable`: True on the named leaves, False elsewhere.
    A full-matrix leaf must have been built (`tunable_from_scenario(..., full=...)`)."""
    names = tuple(names)
    unknown = [x for x in names if x not in TRAINABLE]
    if unknown:
        raise ValueError(f"unknown tunable leaves {unknown} (known: {', '.join(TRAINABLE)})")
    absent = [x for x in names if getattr(tunable, x) is None]
    if absent:
        raise ValueError(f"tunable leaves {absent} were not built (tunable_from_scenario(..., full=...))")
    unused = [poles for full, poles in FULL_LEAVES.items() if poles in names and getattr(tunable, full) is not None]
    if unused:
        raise ValueError(f"tunable leaves {unused} are replaced by the full-matrix leaves built here (unused)")
    spec = jax.tree_util.tree_map(lambda _: False, tunable)
    for name in names:
        spec = eqx.tree_at(lambda t, name=name: getattr(t, name), spec, True)
    return spec
