"""The arm's closed loop written again, independently, in plain numpy: the baselines.

Equations of method.md: the arm (38), the observer (4), (7), (8), the regulator
(12), (15), (31) with the continuous switch (32). Filters in either realisation:
"full" (X_j, Y_i as n x n states) or "reduced" (companion filters z and the
Faddeev-LeVerrier matrices of adj(sI - A)). The flat state is the concatenation
of (plant, x_hat, B_hat, G_hat, X, K, Y), each flattened row-major, which is the
leaf order and layout of `jaxadapt.ClosedLoopState`.

Two forms: `rhs(t, x)` for one rollout (what a scipy user writes, for
`solve_ivp`) and `rhs_batch(X)` on an (N, nstates) array (hand-vectorised with
einsum, for a batch RK4). Nothing here imports jaxadapt.
"""

import numpy as np
from scipy.integrate import solve_ivp


def faddeev_leverrier(A):
    """(a_1..a_n, [N_0..N_{n-1}]) with det(sI - A) = s^n + a_1 s^{n-1} + ... and
    adj(sI - A) = sum_k N_k s^{n-1-k}."""
    n = A.shape[0]
    N, a, Nk = [], [], np.eye(n)
    for k in range(1, n + 1):
        N.append(Nk)
        AN = A @ Nk
        a.append(-np.trace(AN) / k)
        Nk = AN + a[-1] * np.eye(n)
    return np.array(a), np.array(N)


class ArmLoop:
    """Constants of one closed loop; `arm` = (L1, L2, M1, M2, g) per rollout, shape (5,) or (N, 5)."""

    def __init__(self, A, C, G0, gamma_theta, A_m, gamma_k, sigma0, K0, realisation="reduced"):
        self.A, self.C, self.G0 = map(np.asarray, (A, C, G0))
        self.A0 = self.A + self.G0 @ self.C
        self.A_m = np.asarray(A_m)
        self.gamma_theta, self.gamma_k, self.sigma0, self.K0 = map(float, (gamma_theta, gamma_k, sigma0, K0))
        self.m, self.n = self.C.shape
        self.realisation = realisation
        n, m = self.n, self.m
        self.a0, self.N0 = faddeev_leverrier(self.A0)
        self.am, self.Nm = faddeev_leverrier(self.A_m)
        xs = (2 * m, n, n) if realisation == "full" else (2 * m, n)
        ys = (n, n, n) if realisation == "full" else (n, n)
        self.shapes = [(4,), (n,), (n, m), (n, m), xs, (m, n), ys]
        self.sizes = [int(np.prod(s)) for s in self.shapes]
        self.nstates = sum(self.sizes)

    # ---- layout
    def split(self, x):
        """Flat (..., nstates) -> the seven blocks with shapes (..., *shape)."""
        out, i = [], 0
        lead = x.shape[:-1]
        for s, k in zip(self.shapes, self.sizes):
            out.append(x[..., i : i + k].reshape(*lead, *s))
            i += k
        return out

    def join(self, blocks):
        lead = blocks[0].shape[:-1]
        return np.concatenate([b.reshape(*lead, -1) for b in blocks], axis=-1)

    # ---- the batched vector field, (N, nstates) -> (N, nstates)
    def rhs_batch(self, X, arm):
        plant, xh, Bh, Gh, Xf, K, Yf = self.split(X)
        L1, L2, M1, M2, g = (arm[..., i] for i in range(5))
        m = self.m
        q1, q2, p1, p2 = plant[..., 0], plant[..., 1], plant[..., 2], plant[..., 3]
        y = plant[..., :2]
        u = np.einsum("...ij,...j->...i", K, xh)
        # arm (38): D(q) q'' = tau - c - g
        c = M2 * L1 * L2 * np.cos(q2)
        d22 = M2 * L2**2
        d12 = d22 + c
        d11 = (M1 + M2) * L1**2 + d22 + 2 * c
        h = M2 * L1 * L2 * np.sin(q2)
        s12 = M2 * L2 * g * np.sin(q1 + q2)
        r1 = u[..., 0] + h * (2 * p1 * p2 + p2**2) + (M1 + M2) * L1 * g * np.sin(q1) + s12
        r2 = u[..., 1] - h * p1**2 + s12
        det = d11 * d22 - d12**2
        plant_dot = np.stack([p1, p2, (d22 * r1 - d12 * r2) / det, (d11 * r2 - d12 * r1) / det], axis=-1)
        # observer (4), (7), (8)
        if self.realisation == "full":
            Xm = Xf
        else:  # X_j = sum_i z_ji N_{n-1-i}
            Xm = np.einsum("...ji,ikl->...jkl", Xf, self.N0[::-1])
        e1 = np.einsum("ij,...j->...i", self.C, xh) - y
        Ce = np.einsum("ji,...j->...i", self.C, e1)  # C^T e1
        theta_dot = -self.gamma_theta * np.einsum("...jkl,...k->...lj", Xm, Ce)  # (n, 2m): column j = X_j^T C^T e1
        v = np.einsum("...jkl,...lj->...k", Xm, theta_dot)
        w = np.concatenate([u, y], axis=-1)
        xh_dot = (
            np.einsum("ij,...j->...i", self.A0, xh)
            + np.einsum("...ij,...j->...i", Gh - self.G0, y)
            + np.einsum("...ij,...j->...i", Bh, u)
            + v
        )
        Xf_dot = self._filter_dot(Xf, w, self.A0, self.a0)
        # regulator (15), (31), (32), continuous switch
        Ym = Yf if self.realisation == "full" else np.einsum("...ji,ikl->...jkl", Yf, self.Nm[::-1])
        Cy = np.einsum("ji,...j->...i", self.C, y)
        grad = np.einsum("...lj,...ikl,...k->...ji", Bh, Ym, Cy)  # (m, n): column i = B_hat^T Y_i^T C^T y
        k_norm = np.sqrt(np.sum(K**2, axis=(-2, -1)))
        sigma = self.sigma0 * np.sqrt(np.sum(y**2, axis=-1)) * np.clip(k_norm / self.K0 - 1, 0.0, 1.0)
        K_dot = -self.gamma_k * grad - sigma[..., None, None] * K
        Yf_dot = self._filter_dot(Yf, xh, self.A_m, self.am)
        return self.join([plant_dot, xh_dot, theta_dot[..., :m], theta_dot[..., m:], Xf_dot, K_dot, Yf_dot])

    def _filter_dot(self, F, s, A, a):
        """F_j' = A F_j + s_j I (full) or the companion form of it (reduced)."""
        if self.realisation == "full":
            return np.einsum("ik,...pkj->...pij", A, F) + s[..., :, None, None] * np.eye(A.shape[0])
        last = s - F @ a[::-1]
        return np.concatenate([F[..., 1:], last[..., None]], axis=-1)

    # ---- one rollout, for solve_ivp
    def rhs(self, t, x, arm):
        return self.rhs_batch(x[None], arm[None])[0]

    def fallen(self, x, y_max):
        """The divergence test of jaxadapt.simulate: non-finite, |y| > y_max, |x| > 1e6."""
        return (not np.all(np.isfinite(x))) or np.max(np.abs(x[:2])) > y_max or np.max(np.abs(x)) > 1e6


def solve_one(loop: ArmLoop, x0, arm, t1, rtol, atol, y_max=np.pi, method="DOP853"):
    """One rollout with scipy; stops (status 1) when |y| exceeds y_max. Returns
    (final state, status, number of right-hand-side evaluations)."""

    def event(t, x, arm):
        return y_max - np.max(np.abs(x[:2]))

    event.terminal = True
    sol = solve_ivp(loop.rhs, (0.0, t1), x0, method=method, rtol=rtol, atol=atol, args=(arm,), events=event)
    status = 0 if sol.status == 0 else 1
    return sol.y[:, -1], status, sol.nfev


def rk4_batch(loop: ArmLoop, X0, arm, t1, h):
    """Fixed-step RK4 on the (N, nstates) batch (no early stop: the caller compares
    members that stay finite)."""
    steps = int(np.ceil(t1 / h - 1e-9))
    h = t1 / steps
    X = X0.copy()
    with np.errstate(all="ignore"):
        for _ in range(steps):
            k1 = loop.rhs_batch(X, arm)
            k2 = loop.rhs_batch(X + 0.5 * h * k1, arm)
            k3 = loop.rhs_batch(X + 0.5 * h * k2, arm)
            k4 = loop.rhs_batch(X + h * k3, arm)
            X = X + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
    return X, steps
