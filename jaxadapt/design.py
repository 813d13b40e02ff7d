"""Design helpers: observer gain, observer-form truth, matching gain, SPR pair, certificate.

The design computations run as one compiled program each (`jax.jit`): called eagerly,
at scenario load, op by op they would compile about a hundred tiny programs (most of
a start-up's time); compiled whole they give the same bits and are cached on disk by
the command line (jaxadapt.cache). Under an outer trace (tuning) they are inlined.
Each public function checks its arguments first (jaxadapt.checks: shapes always,
values where concrete) and then calls its compiled core.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._types import Array, Float, Scalar
from .checks import arguments, hurwitz, positive_definite


def _blocks(C: Float[Array, "m n"]) -> list[int]:
    """Start indices of the per-output blocks when C = [e_{b_1}, ..., e_{b_m}]^T with
    b_1 = 0 < b_2 < ... (block observable form); raise otherwise."""
    import numpy as np

    if isinstance(C, jax.core.Tracer):
        raise ValueError("poles: C must be concrete (not traced) to place poles; pass it as a numpy array")
    C = np.asarray(C)
    m, n = C.shape
    starts = []
    for i in range(m):
        nz = np.flatnonzero(C[i])
        if len(nz) != 1 or C[i, nz[0]] != 1.0:
            raise ValueError("poles: C must select one state per output (give G0 explicitly otherwise)")
        starts.append(int(nz[0]))
    if starts[0] != 0 or any(b <= a for a, b in zip(starts, starts[1:])):
        raise ValueError("poles: C must select the first state of consecutive blocks (give G0 explicitly)")
    return starts


def place_observer_poles(A: Float[Array, "n n"], C: Float[Array, "m n"], poles) -> Float[Array, "n m"]:
    """G0 with eig(A + G0 C) = poles, by Ackermann's formula on each output's block.

    Output i observes the block of states from its selected index to the next
    one; the poles are handed out to the blocks in the order given (for the arm:
    {-3, -4} to joint 1, {-5, -6} to joint 2). G0 is block-diagonal, so each
    joint's observer error evolves on its own: one documented choice among the
    many G0 that give the same spectrum when m > 1. Differentiable in `poles`.
    """
    starts = _blocks(C)  # C's structure must be concrete (it is the designer's choice), A and poles may be traced
    n = np.shape(A)[0]
    if np.shape(A) != (n, n) or np.shape(C)[-1:] != (n,):
        raise ValueError(f"A must be square and C have as many columns: got {np.shape(A)} and {np.shape(C)}")
    if np.shape(poles) != (n,):
        raise ValueError(f"poles must have {n} entries, got shape {np.shape(poles)}")
    bounds = list(zip(starts, starts[1:] + [n]))
    if not isinstance(poles, jax.core.Tracer):
        p = np.asarray(poles)
        if not np.all(np.isfinite(p)):
            raise ValueError(f"poles must be finite, got {p}")
        for i, (a, b) in enumerate(bounds):
            if np.max(np.abs(np.poly(p[a:b]).imag)) > 1e-12 * np.max(np.abs(np.poly(p[a:b]))):
                raise ValueError(
                    f"poles {p[a:b]} of output {i + 1}'s block: complex poles must come in conjugate pairs "
                    "within one output's block"
                )
    if not isinstance(A, jax.core.Tracer):
        for i, (a, b) in enumerate(bounds):
            Ab = np.asarray(A)[a:b, a:b]
            obs = np.stack([np.linalg.matrix_power(Ab, j)[0] for j in range(b - a)])
            if np.linalg.matrix_rank(obs) < b - a:
                raise ValueError(
                    f"(A, C): output {i + 1}'s block of A is not observable from it; no G0 places its poles"
                )
    return _ackermann(A, poles, tuple(starts + [n]))


@functools.partial(jax.jit, static_argnums=2)
def _ackermann(A, poles, starts: tuple):
    A, poles = jnp.asarray(A), jnp.asarray(poles)
    n, m = A.shape[0], len(starts) - 1
    G0 = jnp.zeros((n, m), A.dtype)
    for i in range(m):
        a, b = starts[i], starts[i + 1]
        Ab = A[a:b, a:b]
        k = b - a
        # Ackermann for the dual pair (A_b^T, e_1): g = -phi(A_b) O^{-1} e_k
        obs = jnp.stack([jnp.linalg.matrix_power(Ab, j)[0] for j in range(k)])
        coeffs = jnp.poly(poles[a:b]).real
        phi = sum(c * jnp.linalg.matrix_power(Ab, k - j) for j, c in enumerate(coeffs))
        g = -phi @ jnp.linalg.solve(obs, jnp.eye(k)[:, -1])
        G0 = G0.at[a:b, i].set(g)
    return G0


def to_observer_form(A_p, B_p, C_p, A, C) -> tuple[Float[Array, "n m"], Float[Array, "n m"], Float[Array, "n n"]]:
    """(G, B, T) with x = T x_p turning the observable plant (A_p, B_p, C_p) into form (2):
    T A_p T^-1 = A + G C, C_p T^-1 = C, B = T B_p. Solved as the linear system
    T A_p - A T - G C_p = 0, C T = C_p. The solution is unique when all outputs'
    blocks have the same size (the arm: 2 and 2); otherwise the family of
    equivalent (G, B) is not a point and the minimum-norm member is returned
    (it has the same transfer matrix)."""
    arguments("to_observer_form", A_p=(A_p, "n n"), B_p=(B_p, "n m"), C_p=(C_p, "m n"), A=(A, "n n"), C=(C, "m n"))
    return _to_observer_form(A_p, B_p, C_p, A, C)


@jax.jit
def _to_observer_form(A_p, B_p, C_p, A, C):
    A_p, B_p, C_p, A, C = map(jnp.asarray, (A_p, B_p, C_p, A, C))
    n, m = A.shape[0], C.shape[0]
    eye = jnp.eye(n)
    # unknowns: vec(T) (column-stacked, n^2) then vec(G) (nm)
    rows_dyn = jnp.concatenate([jnp.kron(A_p.T, eye) - jnp.kron(eye, A), -jnp.kron(C_p.T, eye)], axis=1)
    rows_out = jnp.concatenate([jnp.kron(eye, C), jnp.zeros((m * n, n * m))], axis=1)
    lhs = jnp.concatenate([rows_dyn, rows_out])
    rhs = jnp.concatenate([jnp.zeros(n * n), C_p.T.reshape(-1)])
    sol = jnp.linalg.lstsq(lhs, rhs)[0]
    T = sol[: n * n].reshape(n, n).T
    G = sol[n * n :].reshape(m, n).T
    return G, T @ B_p, T


def plant_truth(plant, A, C) -> tuple[Float[Array, "n m"], Float[Array, "n m"], Float[Array, "n n"]]:
    """A plant's true (G, B, T) in the observer's coordinates (an arm: linearised at
    the upright), as one compiled program."""
    arguments("plant_truth", A=(A, "n n"), C=(C, "m n"))
    if plant.size is not None and tuple(plant.size) != (np.shape(A)[0], np.shape(C)[0]):
        raise ValueError(f"plant_truth: {type(plant).__name__} has (n, m) = {plant.size}, A and C {np.shape(C)[::-1]}")
    return _plant_truth(plant, A, C)


@jax.jit
def _plant_truth(plant, A, C):
    return plant.truth(A, C)


def arm_reference_model(T: Float[Array, "n n"], poles) -> Float[Array, "n n"]:
    """A_m that makes each joint obey q'' = -kp q - kd q' with the given poles
    (joint i: poles[2i : 2i + 2]), written in the observer's coordinates
    x = T (q, q'). Matchable for every arm: rows of A + G C that B cannot reach
    are kept automatically."""
    arguments("arm_reference_model", T=(T, "n n"), poles=(poles, "n"))
    if np.shape(T)[0] % 2:
        raise ValueError(f"arm_reference_model: an arm has an even number of states, T has shape {np.shape(T)}")
    if not isinstance(poles, jax.core.Tracer) and np.max(np.real(poles)) >= 0:
        raise ValueError(f"arm_reference_model: poles must have negative real parts, got {np.asarray(poles)}")
    return _arm_reference_model(T, poles)


@jax.jit
def _arm_reference_model(T, poles):
    poles = jnp.asarray(poles)
    m = poles.shape[0] // 2
    kp = jnp.stack([poles[2 * i] * poles[2 * i + 1] for i in range(m)]).real
    kd = -jnp.stack([poles[2 * i] + poles[2 * i + 1] for i in range(m)]).real
    zero, eye = jnp.zeros((m, m)), jnp.eye(m)
    A_cl = jnp.block([[zero, eye], [-jnp.diag(kp), -jnp.diag(kd)]])
    return T @ A_cl @ jnp.linalg.inv(T)


def matching_gain(A, C, G, B, A_m) -> tuple[Float[Array, "m n"], Scalar]:
    """K* = B^+ (A_m - A - G C) of (11) and the residual ||A + G C + B K* - A_m||_F."""
    arguments("matching_gain", A=(A, "n n"), C=(C, "m n"), G=(G, "n m"), B=(B, "n m"), A_m=(A_m, "n n"))
    return _matching_gain(A, C, G, B, A_m)


@jax.jit
def _matching_gain(A, C, G, B, A_m):
    target = jnp.asarray(A_m) - jnp.asarray(A) - jnp.asarray(G) @ jnp.asarray(C)
    K = jnp.linalg.pinv(B) @ target
    return K, jnp.linalg.norm(B @ K - target)


def solve_lyapunov(A: Float[Array, "n n"], Q: Float[Array, "n n"]) -> Float[Array, "n n"]:
    """P with A^T P + P A = -Q (Kronecker solve; fine for small n, differentiable)."""
    arguments("solve_lyapunov", finite=False, A=(A, "n n"), Q=(Q, "n n"))
    n = A.shape[0]
    eye = jnp.eye(n)
    lhs = jnp.kron(eye, A.T) + jnp.kron(A.T, eye)
    P = jnp.linalg.solve(lhs, -Q.T.reshape(-1)).reshape(n, n).T
    return 0.5 * (P + P.T)


def spr_pair(A_m, C, Q) -> tuple[Float[Array, "n n"], Float[Array, "n m"], Scalar]:
    """The SPR construction of (16): P from A_m^T P + P A_m = -Q, D = P^-1 C^T,
    and the supremum of admissible mu, lambda_min(P^-1/2 Q P^-1/2) / 2. It needs A_m
    Hurwitz and Q > 0 (checked where concrete; traced, a violation gives NaN)."""
    arguments("spr_pair", A_m=(A_m, "n n"), C=(C, "m n"), Q=(Q, "n n"))
    hurwitz("spr_pair: A_m", A_m)
    positive_definite("spr_pair: Q", Q)
    return _spr_pair(A_m, C, Q)


@jax.jit
def _spr_pair(A_m, C, Q):
    A_m, C, Q = map(jnp.asarray, (A_m, C, Q))
    P = solve_lyapunov(A_m, Q)
    D = jnp.linalg.solve(P, C.T)
    L = jnp.linalg.cholesky(P)  # P = L L^T; L^-1 Q L^-T has the spectrum of P^-1/2 Q P^-1/2
    Li = jnp.linalg.inv(L)
    mu_sup = 0.5 * jnp.linalg.eigvalsh(Li @ Q @ Li.T)[0]
    return P, D, mu_sup


def safe_sqrt(x):
    """sqrt with a zero (not infinite) derivative at 0, so reverse mode stays finite;
    NaN stays NaN (a margin of a state that overflowed is not a number)."""
    pos = x > 1e-300
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), jnp.where(jnp.isnan(x), x, 0.0))


def lambda_max_sym(S: Float[Array, "m m"]) -> Scalar:
    """The largest eigenvalue of a symmetric matrix: closed form for m <= 3 (plain
    arithmetic, which the unrolled batch layout and reverse mode both need),
    `eigvalsh` beyond."""
    m = S.shape[0]
    if m == 1:
        return S[0, 0]
    if m == 2:
        a, b, c = S[0, 0], 0.5 * (S[0, 1] + S[1, 0]), S[1, 1]
        return 0.5 * (a + c) + safe_sqrt(0.25 * (a - c) ** 2 + b**2)
    if m == 3:  # the trigonometric solution of the characteristic cubic
        S = 0.5 * (S + S.T)
        q = (S[0, 0] + S[1, 1] + S[2, 2]) / 3
        off = S[0, 1] ** 2 + S[0, 2] ** 2 + S[1, 2] ** 2
        p2 = ((S[0, 0] - q) ** 2 + (S[1, 1] - q) ** 2 + (S[2, 2] - q) ** 2 + 2 * off) / 6
        p = safe_sqrt(p2)
        scale = jnp.where(p > 0, p, 1.0)
        a, b, c = (S[0, 0] - q) / scale, S[0, 1] / scale, S[0, 2] / scale
        d, e, f = (S[1, 1] - q) / scale, S[1, 2] / scale, (S[2, 2] - q) / scale
        r = 0.5 * (a * (d * f - e * e) - b * (b * f - c * e) + c * (b * e - c * d))
        r = jnp.clip(r, -1 + 1e-15, 1 - 1e-15)  # a finite derivative at repeated eigenvalues
        return q + 2 * p * jnp.cos(jnp.arccos(r) / 3)
    return jnp.linalg.eigvalsh(S)[-1]


class Certificate(eqx.Module):
    """The left side of Theorem 3's condition (35) along a trajectory (B_d := B_hat_d):

        mu lambda_min(P) - ||P Y B_d B_d^T Y^T C^T C|| - sigma0 ||P Y B_d k|| ||C||,

    with Y B_d = [Y_1 B_hat, ..., Y_n B_hat] and Y B_d k = sum_i Y_i B_hat K[:, i].
    The constants of P and C are computed once; the spectral norm is the square root
    of the largest eigenvalue of an m x m Gram matrix (closed form for m <= 3), so the
    margin is plain arithmetic with finite gradients everywhere (Y = 0 at t = 0)."""

    P: Float[Array, "n n"]
    L: Float[Array, "m m"]  # C C^T = L L^T
    offset: Scalar  # mu lambda_min(P)
    second: Scalar  # sigma0 ||C||_2

    def __init__(self, P, mu, C, sigma0):
        self.P = jnp.asarray(P)
        CC = jnp.asarray(C) @ jnp.asarray(C).T
        self.L = jnp.linalg.cholesky(CC)
        self.offset = mu * jnp.linalg.eigvalsh(self.P)[0]
        self.second = sigma0 * jnp.sqrt(lambda_max_sym(CC))

    def __call__(self, C, Yi: Float[Array, "n n n"], B_hat, K) -> Scalar:
        YiB = jnp.einsum("ijk,kl->ijl", Yi, B_hat)  # Y_i B_hat
        S = jnp.einsum("ijl,ial->ja", YiB, jnp.einsum("aj,ijl->ial", C, YiB))  # Y B_d B_d^T Y^T C^T
        NL = self.P @ S @ self.L  # ||P S C||_2^2 = lambda_max((P S L)^T (P S L))
        first = safe_sqrt(lambda_max_sym(NL.T @ NL))
        v = self.P @ jnp.einsum("ijl,li->j", YiB, K)
        return self.offset - first - self.second * safe_sqrt(jnp.sum(v**2))


def certificate_margin(P, mu, C, sigma0, Yi: Float[Array, "n n n"], B_hat, K) -> Scalar:
    """The margin of Theorem 3's condition (35) at one instant (see `Certificate`).
    Positive means the certificate holds at that instant."""
    arguments(
        "certificate_margin",
        finite=False,
        P=(P, "n n"),
        C=(C, "m n"),
        Yi=(Yi, "n n n"),
        B_hat=(B_hat, "n m"),
        K=(K, "m n"),
    )
    return Certificate(P, mu, C, sigma0)(C, Yi, B_hat, K)


def nominal_initialisation(model, A, C, A_m) -> tuple[Float[Array, "n m"], Float[Array, "n m"], Float[Array, "m n"]]:
    """(B_hat(0), G_hat(0), K(0)) from a model of the plant: its linearisation in the
    observer's coordinates and the matching gain K* of it (method.md, last section).
    The scheme needs this start: from K(0) = 0 the upright arm falls."""
    G, B, _ = plant_truth(model, A, C)
    K, _ = matching_gain(A, C, G, B, A_m)
    return B, G, K
