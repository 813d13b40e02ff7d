"""Figures in the style of the paper's Figures 3-9.

Every figure shows the whole run; when the run is much longer than its
transient, a second panel zooms on the transient (`transient_window`).
"""

import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .files import atomic_write  # noqa: E402


def _valid(result):
    keep = np.asarray(result.rollout.valid)
    return np.asarray(result.rollout.ts)[keep], keep


def _save(fig, path):
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
    plt.close(fig)


def transient_window(result, t_end: float) -> float | None:
    """The span worth a zoomed panel: twice the settling time (at least 2 s), rounded
    up to a whole second; None when that is more than a third of the run."""
    st = float(result.summary.settling_time)
    if not math.isfinite(st):
        return None
    window = float(math.ceil(max(2.0, 2.0 * st)))
    return window if window <= t_end / 3 else None


def _panels(result, t, rows, height, width=6.0):
    """(fig, axes[rows, columns]): a transient column first when it is worth one."""
    window = transient_window(result, float(t[-1]))
    cols = 1 if window is None else 2
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols + 1.5, height * rows), squeeze=False)
    for ax in axes[:, -1]:
        if t[-1] > t[0]:  # a run stopped at its first saved time has one point
            ax.set_xlim(t[0], t[-1])
        ax.set_title("whole run", fontsize=9, loc="left")
    if window is not None:
        for ax in axes[:, 0]:
            ax.set_xlim(t[0], window)
            ax.set_title(f"transient: first {window:g} s", fontsize=9, loc="left")
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    return fig, axes


def _signals(result, key, label, unit, what, title, path):
    t, keep = _valid(result)
    x = result.signals[key][keep]
    fig, axes = _panels(result, t, 1, 3.6)
    for ax in axes[0]:
        for i in range(x.shape[1]):
            ax.plot(t, x[:, i], label=f"${label}_{i + 1}$")
        ax.axhline(0, color="k", lw=0.5)
        ax.set(ylabel=f"{what} ({unit})")
    axes[0, -1].legend()
    fig.suptitle(f"{what.capitalize()}s: {title}")
    _save(fig, path)


def angles(result, scenario, title, path):
    _signals(result, "y", "q", "rad", "joint angle", title, path)


def torques(result, scenario, title, path):
    _signals(result, "u", r"\tau", "N m", "joint torque", title, path)


def _num(v: float) -> str:
    return "0" if abs(v) < 1e-9 else f"{v:.3g}"  # round-off zeros of the Kronecker structure


def parameters_gains(result, scenario, title, path):
    """Each nonzero entry of B_hat, G_hat and K as its change from the initial value,
    one row per matrix; the legend names each entry [i, j] (1-based) with its
    initial and final values."""
    t, keep = _valid(result)
    obs, reg = result.rollout.states.observer, result.rollout.states.regulator
    fig, axes = _panels(result, t, 3, 2.8)
    names = {"B_hat": r"$\hat B$", "G_hat": r"$\hat G$", "K": "$K$"}
    for row, (name, x) in zip(axes, (("B_hat", obs.B_hat), ("G_hat", obs.G_hat), ("K", reg.K))):
        x = np.asarray(x)[keep]
        shape = x.shape[1:]
        x = x.reshape(len(t), -1)
        nz = np.flatnonzero(np.any(np.abs(x) > 1e-12, axis=0))
        for c, j in enumerate(nz):
            i, k = np.unravel_index(j, shape)
            label = f"[{i + 1},{k + 1}]  {_num(x[0, j])} → {_num(x[-1, j])}"
            for ax in row:
                ax.plot(
                    t,
                    x[:, j] - x[0, j],
                    lw=1,
                    color=f"C{c % 10}",
                    ls="-" if c < 10 else "--",
                    label=label if ax is row[-1] else None,
                )
        for ax in row:
            ax.axhline(0, color="k", lw=0.5)
        row[0].set_ylabel(f"{names[name]}(t) - {names[name]}(0)")
        row[-1].legend(
            title=f"{names[name]} entry  (0) → (end)",
            fontsize=7,
            title_fontsize=7,
            loc="center left",
            bbox_to_anchor=(1.01, 0.5),
            ncol=1 if len(nz) <= 8 else 2,
        )
    fig.suptitle(f"Estimates and gains, change from the initial value: {title}")
    _save(fig, path)


FIGURES = {"angles": angles, "torques": torques, "parameters_gains": parameters_gains}
