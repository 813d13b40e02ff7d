"""Hurwitz-with-margin parametrisations of the full observer gain G0 and the full
reference model A_m (issue 11).

Both build a monic quadratic matrix polynomial that factors,

    s^2 I - (X1 + X2) s + X1 X2 = (s I - X1)(s I - X2),    det = det(sI - X1) det(sI - X2),

so its roots are eig(X1) U eig(X2). Each m x m factor is

    X = -(alpha + eps) I - L L^T + (W - W^T),   L lower triangular, W strictly lower,

whose symmetric part is at most -(alpha + eps) I. Every eigenvalue lies in the
numerical range of X, so Re eig(X) <= -(alpha + eps) for every real raw value: the
margin alpha holds by construction, never by clipping. m^2 raw numbers per factor
(m (m + 1) / 2 for L, m (m - 1) / 2 for W), so 2 m^2 = n m for the pair: as many as G0
has entries. The family is a sufficient one: not every Hurwitz A0 factors this way.

**G0.** With the state in per-output blocks (a_i, b_i), C selecting a_i (method.md,
the robot's C) and A's (a, b) block equal to I, A0 = A + G0 C (4) is, in the (a, b)
ordering, [[H1, I], [H2, S]] with H1 = A_aa + G1, H2 = A_ba + G2, S = A_bb and G1, G2
the rows of G0 at the a- and b-states. The similarity b' = b - S a turns it into
[[H1 + S, I], [H2 - S H1, 0]], whose characteristic polynomial is
det(s^2 I - (H1 + S) s - (H2 - S H1)). Choosing H1 + S = X1 + X2 and
H2 - S H1 = -X1 X2 makes it the product above. (With the paper's A, S = -4 I and
A_ba = -I, so G1 = X1 + X2 and G2 = -X1 X2, the naive reading, would be wrong.)

**A_m.** In the arm's physical coordinates the reference closed loop is
q'' = -Kp q - Kd q' with Kd = -(X1 + X2), Kp = X1 X2 (full matrices); its
characteristic polynomial is det(s^2 I + Kd s + Kp), the product above. It is
written in the observer's coordinates as `design.arm_reference_model` does,
A_m = T [[0, I], [-Kp, -Kd]] T^-1, which keeps the rows of A + G C that B cannot
reach (x1' = q1', x3' = q2' do not involve Kp, Kd), so K* of (11) exists.

Diagonal factors X1 = diag(p_1, p_3), X2 = diag(p_2, p_4) give the decoupled
designs of `place_observer_poles` and `arm_reference_model` for the poles
p = (joint 1: p_1, p_2; joint 2: p_3, p_4).
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._types import Array, Float

#: default Hurwitz margin alpha: every eigenvalue of A0 and A_m has Re <= -alpha
MARGIN = 0.5
#: the margin's own floor, so that Re <= -alpha holds strictly in float64
EPS = 1e-6


def _size(k: int) -> int:
    m = int(round(np.sqrt(k)))
    if m * m != k:
        raise ValueError(f"a Hurwitz factor needs m^2 raw numbers, got {k}")
    return m


def margin_matrix(raw: Float[Array, " k"], margin: float) -> Float[Array, "m m"]:
    """X = -(margin + eps) I - L L^T + (W - W^T) from k = m^2 raw numbers: the first
    m (m + 1) / 2 fill L's lower triangle (row by row), the rest W's strict one."""
    m = _size(raw.shape[-1])
    low, strict = np.tril_indices(m), np.tril_indices(m, -1)
    L = jnp.zeros((m, m), raw.dtype).at[low].set(raw[: len(low[0])])
    W = jnp.zeros((m, m), raw.dtype).at[strict].set(raw[len(low[0]) :])
    return -(margin + EPS) * jnp.eye(m, dtype=raw.dtype) - L @ L.T + (W - W.T)


def inverse_margin_diagonal(values, margin: float) -> np.ndarray:
    """The raw numbers of X = diag(values) (each value below -(margin + eps)):
    L = diag(sqrt(-value - margin - eps)), W = 0."""
    values = np.asarray(values, dtype=float)
    gap = -values - margin - EPS
    if np.any(gap <= 0):
        raise ValueError(f"poles {values.tolist()} are not below the Hurwitz margin -{margin:g}")
    m = len(values)
    low = np.tril_indices(m)
    L = np.diag(np.sqrt(gap))
    return np.concatenate([L[low], np.zeros(m * (m - 1) // 2)])


class HurwitzFactors(eqx.Module):
    """Raw leaves of the two factors X1, X2 (module docstring): row j holds X_{j+1}."""

    raw: Float[Array, "2 k"]

    def matrices(self, margin: float) -> tuple[Float[Array, "m m"], Float[Array, "m m"]]:
        return margin_matrix(self.raw[0], margin), margin_matrix(self.raw[1], margin)


def diagonal_factors(poles, margin: float) -> HurwitzFactors:
    """The factors of the decoupled design with per-joint poles (joint i: poles[2i], poles[2i+1])."""
    poles = np.asarray(poles, dtype=float)
    return HurwitzFactors(
        jnp.asarray(
            np.stack([inverse_margin_diagonal(poles[0::2], margin), inverse_margin_diagonal(poles[1::2], margin)])
        )
    )


def observer_blocks(A, C) -> tuple[np.ndarray, np.ndarray]:
    """Indices (a, b) of the per-output blocks (a_i, b_i) of size 2 that the full G0 map
    needs: C = [e_{a_1}, ..., e_{a_m}]^T with b_i = a_i + 1, and A[a, b] = I. Raises
    ValueError otherwise (other block sizes are not handled)."""
    A, C = np.asarray(A, dtype=float), np.asarray(C, dtype=float)
    m, n = C.shape
    if n != 2 * m:
        raise ValueError(f"G0_full: needs blocks of size 2 per output (n = 2 m), got n = {n}, m = {m}")
    a = np.array([np.flatnonzero(row)[0] if np.count_nonzero(row) == 1 else -1 for row in C])
    if not np.array_equal(a, 2 * np.arange(m)) or not np.all(C[np.arange(m), a] == 1.0):
        raise ValueError("G0_full: C must select the first state of each block of 2 (C = [e_1, e_3, ...]^T)")
    b = a + 1
    if not np.array_equal(A[np.ix_(a, b)], np.eye(m)):
        raise ValueError("G0_full: each a-state's derivative must be its own b-state (A[a, b] = I)")
    return a, b


def full_observer_gain(A, C, X1: Float[Array, "m m"], X2: Float[Array, "m m"]) -> Float[Array, "n m"]:
    """G0 with det(sI - A - G0 C) = det(sI - X1) det(sI - X2) (module docstring)."""
    a, b = observer_blocks(A, C)
    A = jnp.asarray(A, X1.dtype)
    S = A[np.ix_(b, b)]
    H1 = X1 + X2 - S
    H2 = -X1 @ X2 + S @ H1
    G0 = jnp.zeros((A.shape[0], len(a)), X1.dtype)
    return G0.at[a].set(H1 - A[np.ix_(a, a)]).at[b].set(H2 - A[np.ix_(b, a)])


def full_reference_model(
    T: Float[Array, "n n"], X1: Float[Array, "m m"], X2: Float[Array, "m m"]
) -> Float[Array, "n n"]:
    """A_m = T [[0, I], [-Kp, -Kd]] T^-1 with Kp = X1 X2, Kd = -(X1 + X2) (module docstring)."""
    m = X1.shape[0]
    zero, eye = jnp.zeros((m, m), X1.dtype), jnp.eye(m, dtype=X1.dtype)
    A_cl = jnp.block([[zero, eye], [-X1 @ X2, X1 + X2]])
    return T @ A_cl @ jnp.linalg.inv(T)
