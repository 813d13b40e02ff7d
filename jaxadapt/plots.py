"""Figures in the style of the paper's Figures 3-9."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _valid(result):
    keep = np.asarray(result.rollout.valid)
    return np.asarray(result.rollout.ts)[keep], keep


def _save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _signals(result, key, label, unit, what, title, path):
    t, keep = _valid(result)
    x = result.signals[key][keep]
    fig, ax = plt.subplots(figsize=(7, 3.6))
    for i in range(x.shape[1]):
        ax.plot(t, x[:, i], label=f"${label}_{i + 1}$")
    ax.axhline(0, color="k", lw=0.5)
    ax.set(xlabel="time (s)", ylabel=f"{what} ({unit})", title=f"{what.capitalize()}s: {title}")
    ax.legend()
    _save(fig, path)


def angles(result, scenario, title, path):
    _signals(result, "y", "q", "rad", "joint angle", title, path)


def torques(result, scenario, title, path):
    _signals(result, "u", r"\tau", "N m", "joint torque", title, path)


def parameters_gains(result, scenario, title, path):
    """Each estimate and gain as its change from the initial value (left) and in
    absolute terms (right), over the first 20 s where the adaptation happens."""
    t, keep = _valid(result)
    st = result.rollout.states
    window = t <= min(t[-1], 20.0)
    fig, axes = plt.subplots(3, 2, figsize=(10, 8), sharex=True)
    names = {"B_hat": r"$\hat B$", "G_hat": r"$\hat G$", "K": "$K$"}
    for row, (name, x) in zip(axes, (("B_hat", st.B_hat), ("G_hat", st.G_hat), ("K", st.K))):
        x = np.asarray(x)[keep].reshape(len(t), -1)
        nz = np.any(np.abs(x) > 1e-12, axis=0)
        row[0].plot(t[window], (x - x[0])[window][:, nz], lw=1)
        row[0].set(ylabel=f"{names[name]}(t) - {names[name]}(0)")
        row[1].plot(t[window], x[window][:, nz], lw=1)
        row[1].set(ylabel=f"{names[name]} entries")
    fig.suptitle(f"Estimates and gains: {title}")
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    _save(fig, path)


FIGURES = {"angles": angles, "torques": torques, "parameters_gains": parameters_gains}
