"""A sweep's PNG plots, from its table (DIR/plots/).

- `basin.png` (q0 = "grid" cases): q1(0) x q2(0), colour = settling time,
  failures marked (x: diverged, +: did not settle within the horizon);
- `histograms.png`: settling time and peak |u| of the successful rollouts;
- `success_vs_parameters.png`: success rate (95 % Wilson bars) against each
  sampled value that varies (q(0), L1..M2, the initial estimates' deviations);
- `success_by_case.png` (several cases): success rate per case and controller.
"""

from pathlib import Path

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..files import atomic_write  # noqa: E402
from .report import wilson  # noqa: E402
from .spec import SweepSpec  # noqa: E402
from .store import plant_columns  # noqa: E402


def labels(spec: SweepSpec) -> dict[str, str]:
    """Sampled column -> axis label."""
    return {**plant_columns(spec), **DEVIATION_LABELS}


#: labels of the estimates' deviations; the plant's own columns bring theirs (store.plant_columns)
DEVIATION_LABELS = {
    "dB_hat0": r"$\|\hat B(0) - \hat B_{nom}\| / \|\hat B_{nom}\|$",
    "dG_hat0": r"$\|\hat G(0) - \hat G_{nom}\| / \|\hat G_{nom}\|$",
    "dK0": r"$\|K(0) - K^*_{nom}\| / \|K^*_{nom}\|$",
}
STYLE = {"adaptive": {"color": "C0", "marker": "o"}, "frozen": {"color": "C3", "marker": "s"}}


def _save(fig, path):
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=100))
    plt.close(fig)


def _units(spec, rows):
    for case in spec.cases:
        for controller in spec.controllers:
            yield case, controller, (rows["case"] == case.name) & (rows["controller"] == controller)


def basin(spec: SweepSpec, rows: dict, path) -> bool:
    cases = [c for c in spec.cases if c.sample["q0"] == "grid" and len(c.sample["q0_num"]) == 2]
    if not cases:
        return False
    nc, nk = len(cases), len(spec.controllers)
    fig, axes = plt.subplots(nc, nk, figsize=(4.6 * nk, 4.0 * nc), squeeze=False)
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="0.85")  # not settled: grey
    finite = rows["settling_time"][rows["settled"]]
    vmax = float(np.max(finite)) if finite.size else 1.0
    for i, case in enumerate(cases):
        n1, n2 = case.sample["q0_num"]
        (lo1, lo2), (hi1, hi2) = case.sample["q0_low"], case.sample["q0_high"]
        for j, controller in enumerate(spec.controllers):
            ax = axes[i, j]
            m = (rows["case"] == case.name) & (rows["controller"] == controller)
            order = np.argsort(rows["index"][m])
            t = np.where(rows["settled"][m], rows["settling_time"][m], np.nan)[order].reshape(n1, n2)
            d1, d2 = (hi1 - lo1) / max(n1 - 1, 1), (hi2 - lo2) / max(n2 - 1, 1)
            im = ax.imshow(
                t.T,
                origin="lower",
                extent=(lo1 - d1 / 2, hi1 + d1 / 2, lo2 - d2 / 2, hi2 + d2 / 2),
                vmin=0,
                vmax=vmax,
                cmap=cmap,
                aspect="auto",
            )
            (c1, l1), (c2, l2) = list(plant_columns(spec).items())[:2]
            q1, q2 = rows[c1][m], rows[c2][m]
            div = rows["status"][m] == "diverged"
            other = ~rows["settled"][m] & ~div
            ax.plot(q1[div], q2[div], "x", color="red", ms=3.5, mew=0.9, label="diverged")
            ax.plot(q1[other], q2[other], "+", color="black", ms=4, mew=0.9, label="not settled (status ok)")
            k, n = int(rows["settled"][m].sum()), int(m.sum())
            ax.set(xlabel=l1, ylabel=l2, title=f"{case.title}, {controller}: {k}/{n} settled")
            ax.title.set_fontsize(9)
            if div.any() or other.any():
                ax.legend(loc="upper right", fontsize=7, framealpha=0.8)
            fig.colorbar(im, ax=ax, label="settling time (s)")
    _save(fig, path)
    return True


def histograms(spec: SweepSpec, rows: dict, path) -> bool:
    unit = spec.cases[0].scenario.plant.input_unit
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for key, ax, label in (
        ("settling_time", axes[0], "settling time (s)"),
        ("peak_abs_u", axes[1], f"peak |u| ({unit})" if unit else "peak |u|"),
    ):
        ok = rows["settled"]
        x_all = rows[key][ok]
        if x_all.size == 0:
            ax.text(0.5, 0.5, "no rollout settled", ha="center", transform=ax.transAxes)
            continue
        bins = np.linspace(x_all.min(), x_all.max(), 40) if x_all.max() > x_all.min() else 10
        if len(spec.cases) * len(spec.controllers) <= 4:
            groups = [
                (f"{c.title}, {k}" if len(spec.cases) > 1 else k, m, STYLE[k]["color"], ["-", "--"][i % 2])
                for i, c in enumerate(spec.cases)
                for k, m in ((k, m) for cc, k, m in _units(spec, rows) if cc is c)
            ]
        else:  # many cases: pooled per controller (summary.json has each case's quantiles)
            groups = [(f"{k}, all cases", rows["controller"] == k, STYLE[k]["color"], "-") for k in spec.controllers]
        for label_, m, color, ls in groups:
            x = rows[key][m & ok]
            if x.size:
                ax.hist(x, bins=bins, histtype="step", lw=1.3, color=color, ls=ls, label=f"{label_} ({x.size})")
        ax.set(xlabel=label, ylabel="rollouts")
        ax.legend(fontsize=7)
    fig.suptitle(f"{spec.title}: successful rollouts", fontsize=10)
    _save(fig, path)
    return True


def _binned(x, ok, bins=12):
    """Success rate in bins of x holding about equal numbers of rollouts."""
    edges = np.unique(np.quantile(x, np.linspace(0, 1, bins + 1)))
    if edges.size < 2:
        edges = np.array([x.min(), x.max() + 1e-12])
    which = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, edges.size - 2)
    centres, rate, err = [], [], []
    for b in range(edges.size - 1):
        sel = which == b
        n = int(sel.sum())
        if n == 0:
            continue
        k = int(ok[sel].sum())
        lo, hi = wilson(k, n)
        centres.append(np.median(x[sel]))
        rate.append(k / n)
        err.append((k / n - lo, hi - k / n))
    return np.array(centres), np.array(rate), np.clip(np.array(err).T.reshape(2, -1), 0, None)


def _varies(x) -> bool:
    return x.size > 1 and np.ptp(x) > 1e-9 * max(1.0, float(np.max(np.abs(x))))


def varied(spec: SweepSpec, rows: dict) -> dict[str, list]:
    """Sampled value -> the cases in which it varies (grid q(0) is left to the basin plot)."""
    out = {}
    start = [k for k in plant_columns(spec) if k.endswith("_0")]
    for key in labels(spec):
        cases = [
            c
            for c in spec.cases
            if _varies(rows[key][rows["case"] == c.name]) and not (key in start and c.sample["q0"] == "grid")
        ]
        if cases:
            out[key] = cases
    return out


def success_vs_parameters(spec: SweepSpec, rows: dict, path) -> bool:
    """Pooled over the cases in which each value varies; one line per controller."""
    keys = varied(spec, rows)
    if not keys:
        return False
    ncol = min(3, len(keys))
    nrow = -(-len(keys) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.2 * nrow), squeeze=False)
    for ax, (key, cases) in zip(axes.flat, keys.items()):
        in_cases = np.isin(rows["case"], [c.name for c in cases])
        for controller in spec.controllers:
            m = in_cases & (rows["controller"] == controller)
            c, r, e = _binned(rows[key][m], rows["settled"][m])
            st = STYLE[controller]
            ax.errorbar(c, r, yerr=e, color=st["color"], marker=st["marker"], ms=3, lw=1, capsize=2, label=controller)
        x = rows[key][in_cases]
        if np.min(x) > 0 and np.max(x) / np.min(x) > 30:
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set(xlabel=labels(spec)[key], ylabel="success rate", ylim=(-0.03, 1.03))
        if len(cases) < len(spec.cases) or len(spec.cases) > 1:
            ax.set_title(", ".join(c.name for c in cases), fontsize=7)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(keys) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(
        f"{spec.title}: success rate against each sampled value (equal-count bins, 95 % Wilson bars)", fontsize=9
    )
    _save(fig, path)
    return True


def success_by_case(spec: SweepSpec, rows: dict, path) -> bool:
    if len(spec.cases) < 2:
        return False
    fig, ax = plt.subplots(figsize=(min(11.0, max(5.0, 1.1 * len(spec.cases) * len(spec.controllers))), 3.8))
    width = 0.8 / len(spec.controllers)
    for j, controller in enumerate(spec.controllers):
        xs, rs, es = [], [], []
        for i, case in enumerate(spec.cases):
            m = (rows["case"] == case.name) & (rows["controller"] == controller)
            n, k = int(m.sum()), int(rows["settled"][m].sum())
            lo, hi = wilson(k, n)
            xs.append(i + (j - (len(spec.controllers) - 1) / 2) * width)
            rs.append(k / n)
            es.append((k / n - lo, hi - k / n))
        ax.bar(
            xs,
            rs,
            width,
            yerr=np.clip(np.array(es).T, 0, None),
            capsize=3,
            color=STYLE[controller]["color"],
            alpha=0.8,
            label=controller,
        )
    ax.set_xticks(range(len(spec.cases)), [c.title for c in spec.cases], rotation=20, ha="right", fontsize=8)
    ax.set(ylabel="success rate", ylim=(0, 1.05), title=f"{spec.title}: success rate (95 % Wilson interval)")
    ax.legend(fontsize=8)
    _save(fig, path)
    return True


FIGURES = {
    "basin": basin,
    "histograms": histograms,
    "success_vs_parameters": success_vs_parameters,
    "success_by_case": success_by_case,
}


def write_plots(out, spec: SweepSpec, rows: dict) -> list[Path]:
    """Every plot that applies to this sweep, as DIR/plots/NAME.png."""
    folder = Path(out) / "plots"
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, fn in FIGURES.items():
        path = folder / f"{name}.png"
        if fn(spec, rows, path):
            written.append(path)
    return written
