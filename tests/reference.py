"""A literal, dense numpy transcription of method.md, independent of jaxadapt's code.

Explicit X = [X_1 ... X_2m] (n x 2mn), theta = vec([B_hat, G_hat]), k = vec(K),
Y = [Y_1 ... Y_n] (n x n^2), B_d = I_n (x) B_hat (n^2 x nm), exactly as printed.
Used to check the structured vector field and to drive scipy's solve_ivp.
"""

import numpy as np


def vec(M):
    return M.reshape(-1, order="F")


def unvec(v, rows, cols):
    return v.reshape(rows, cols, order="F")


def arm_rhs(p, x, tau):
    L1, L2, M1, M2, g = p
    q1, q2, dq1, dq2 = x
    D = np.array(
        [
            [(M1 + M2) * L1**2 + M2 * L2**2 + 2 * M2 * L1 * L2 * np.cos(q2), M2 * L2**2 + M2 * L1 * L2 * np.cos(q2)],
            [M2 * L2**2 + M2 * L1 * L2 * np.cos(q2), M2 * L2**2],
        ]
    )
    c = np.array([-M2 * L1 * L2 * (2 * dq1 * dq2 + dq2**2) * np.sin(q2), M2 * L1 * L2 * dq1**2 * np.sin(q2)])
    gr = np.array([-(M1 + M2) * L1 * g * np.sin(q1) - M2 * L2 * g * np.sin(q1 + q2), -M2 * L2 * g * np.sin(q1 + q2)])
    ddq = np.linalg.solve(D, tau - c - gr)
    return np.concatenate([[dq1, dq2], ddq])


def three_link_rhs(p, x, tau):
    """The three-link arm in absolute link angles phi = S q (a formulation other than
    the package's): sum_b M_ab [cos(phi_a - phi_b) phi_b'' + sin(phi_a - phi_b) phi_b'^2]
    - g w_a L_a sin(phi_a) = (S^-T tau)_a, with M_ab = L_a L_b w_max(a, b)."""
    L, Ms, g = np.array(p[:3]), np.array(p[3:6]), p[6]
    w = np.cumsum(Ms[::-1])[::-1]  # w_a = M_a + ... + M_3
    S = np.tril(np.ones((3, 3)))
    phi, dphi = S @ x[:3], S @ x[3:]
    M = np.array([[L[a] * L[b] * w[max(a, b)] for b in range(3)] for a in range(3)])
    diff = phi[:, None] - phi[None, :]
    lhs = M * np.cos(diff)
    rhs = np.linalg.solve(S.T, tau) - (M * np.sin(diff)) @ dphi**2 + g * w * L * np.sin(phi)
    ddphi = np.linalg.solve(lhs, rhs)
    return np.concatenate([x[3:], np.linalg.solve(S, ddphi)])


ARM_RHS = {"arm": (2, arm_rhs), "arm3": (3, three_link_rhs)}


class DenseLoop:
    """plant: ("arm", (L1, L2, M1, M2, g)), ("arm3", (L1, L2, L3, M1, M2, M3, g)) or
    ("linear", (G, B)) in the observer's form."""

    def __init__(self, plant, A, C, G0, gamma_theta, A_m, gamma_k, sigma0, K0, switch):
        self.plant = plant
        self.A, self.C, self.G0, self.A_m = map(np.asarray, (A, C, G0, A_m))
        self.gt, self.gk, self.s0, self.K0, self.switch = gamma_theta, gamma_k, sigma0, K0, switch
        self.n, self.m = self.A.shape[0], self.C.shape[0]
        self.p = 2 * ARM_RHS[plant[0]][0] if plant[0] in ARM_RHS else self.n

    # layout of the flat state: plant, x_hat, theta (2mn), X (n x 2mn, vec), k (mn), Y (n x n^2, vec)
    def sizes(self):
        n, m = self.n, self.m
        return [self.p, n, 2 * m * n, n * 2 * m * n, m * n, n * n * n]

    def split(self, z):
        parts, i = [], 0
        for s in self.sizes():
            parts.append(z[i : i + s])
            i += s
        return parts

    def rhs(self, t, z):
        n, m = self.n, self.m
        xp, x_hat, theta, Xv, k, Yv = self.split(z)
        X = unvec(Xv, n, 2 * m * n)
        Y = unvec(Yv, n, n * n)
        Th = unvec(theta, n, 2 * m)
        B_hat, G_hat = Th[:, :m], Th[:, m:]
        K = unvec(k, m, n)
        if self.plant[0] in ARM_RHS:
            y = xp[: self.m]
        else:
            y = self.C @ xp
        u = K @ x_hat
        A0 = self.A + self.G0 @ self.C
        e1 = self.C @ x_hat - y
        w = np.concatenate([u, y])
        theta_dot = -self.gt * X.T @ self.C.T @ e1  # (7)
        v = X @ theta_dot
        x_hat_dot = A0 @ x_hat + (G_hat - self.G0) @ y + B_hat @ u + v  # (4)
        X_dot = A0 @ X + np.kron(w[None, :], np.eye(n))  # (8): [w_1 I, ..., w_2m I]
        Y_dot = self.A_m @ Y + np.kron(x_hat[None, :], np.eye(n))  # (15)
        B_d = np.kron(np.eye(n), B_hat)  # (30)
        k_norm = np.linalg.norm(k)
        if self.switch == "hard":
            on = 1.0 if k_norm >= self.K0 else 0.0
        elif self.switch == "off":
            on = 0.0
        else:
            on = min(max(k_norm / self.K0 - 1, 0.0), 1.0)
        sigma = self.s0 * np.linalg.norm(y) * on  # (32)
        k_dot = -self.gk * B_d.T @ Y.T @ self.C.T @ y - sigma * k  # (31) on y
        if self.plant[0] in ARM_RHS:
            xp_dot = ARM_RHS[self.plant[0]][1](self.plant[1], xp, u)
        else:
            G, B = self.plant[1]
            xp_dot = (self.A + G @ self.C) @ xp + B @ u
        return np.concatenate([xp_dot, x_hat_dot, theta_dot, vec(X_dot), k_dot, vec(Y_dot)])

    def certificate_margin(self, z, P, mu):
        n, m = self.n, self.m
        _, _, theta, _, k, Yv = self.split(z)
        Y = unvec(Yv, n, n * n)
        B_hat = unvec(theta, n, 2 * m)[:, :m]
        B_d = np.kron(np.eye(n), B_hat)
        M = P @ Y @ B_d @ B_d.T @ Y.T @ self.C.T @ self.C
        return (
            mu * np.linalg.eigvalsh(P)[0]
            - np.linalg.norm(M, 2)
            - self.s0 * np.linalg.norm(P @ Y @ B_d @ k) * np.linalg.norm(self.C, 2)
        )


def flatten(state):
    """jaxadapt's ClosedLoopState (full realisation) -> DenseLoop's flat layout."""
    plant, (x_hat, B_hat, G_hat, X), (K, Y) = state
    X = np.asarray(X)  # (2m, n, n), X[j] = X_j
    Y = np.asarray(Y)  # (n, n, n), Y[i] = Y_i
    theta = vec(np.concatenate([np.asarray(B_hat), np.asarray(G_hat)], axis=1))
    return np.concatenate(
        [
            np.asarray(plant),
            np.asarray(x_hat),
            theta,
            vec(np.concatenate(list(X), axis=1)),
            vec(np.asarray(K)),
            vec(np.concatenate(list(Y), axis=1)),
        ]
    )
