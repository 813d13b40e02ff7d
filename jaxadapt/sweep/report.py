"""A sweep's table reduced to headline numbers: DIR/summary.json.

Per (case, controller): counts by status, the success rate (success = the
rollout finished with status "ok" and max|y| stayed below 0.01 from some
saved time to the horizon) with its 95 % Wilson score interval, quantiles of
the settling time and of the peak torque over the successful rollouts, and how
often Theorem 3's certificate held along a whole rollout that ran to the
horizon (status ok: a stopped one's margin covers only its saved times). With both
controllers, a paired comparison per case (the same samples).
"""

import json
import math
from pathlib import Path

import numpy as np

from ..files import atomic_write
from .spec import SweepSpec

#: the standard normal's 97.5 % quantile
Z95 = 1.959963984540054
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion k / n (E. B. Wilson, 1927)."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    denom = 1 + z**2 / n
    centre = (p + z**2 / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2))
    return (max(0.0, centre - half), min(1.0, centre + half))


def quantiles(x) -> dict | None:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return None
    out = {f"q{int(round(100 * q)):02d}": float(np.quantile(x, q)) for q in QUANTILES}
    out.update(min=float(x.min()), max=float(x.max()), mean=float(x.mean()))
    return out


def unit_summary(rows: dict, mask) -> dict:
    """Headline numbers of the rows selected by `mask`."""
    mask = np.asarray(mask)
    n = int(mask.sum())
    status = rows["status"][mask]
    settled = rows["settled"][mask]
    k = int(settled.sum())
    lo, hi = wilson(k, n)
    s = settled
    return {
        "n": n,
        "status": {name: int((status == name).sum()) for name in ("ok", "diverged", "max_steps")},
        "settled": k,
        "success_rate": k / n if n else None,
        "success_wilson95": [lo, hi],
        "settling_time_s": quantiles(rows["settling_time"][mask][s]),
        "peak_abs_u": quantiles(rows["peak_abs_u"][mask][s]),
        "int_u2": quantiles(rows["int_u2"][mask][s]),
        "max_norm_K": quantiles(rows["max_norm_K"][mask][s]),
        "certificate_held": int(((rows["min_certificate_margin"][mask] > 0) & (status == "ok")).sum()),
        "final_B_error": quantiles(rows["final_B_error"][mask][s]),
        "final_G_error": quantiles(rows["final_G_error"][mask][s]),
        "num_steps": {"mean": float(rows["num_steps"][mask].mean()), "max": int(rows["num_steps"][mask].max())}
        if n
        else None,
    }


def summarise(spec: SweepSpec, rows: dict) -> dict:
    """summary.json's content."""
    plant = spec.cases[0].scenario.plant
    y_unit, u_unit = plant.output_unit, plant.input_unit
    groups, paired = [], []
    for case in spec.cases:
        in_case = rows["case"] == case.name
        for controller in spec.controllers:
            mask = in_case & (rows["controller"] == controller)
            groups.append(
                {"case": case.name, "title": case.title, "controller": controller, **unit_summary(rows, mask)}
            )
        if {"adaptive", "frozen"} <= set(spec.controllers):
            a = rows["settled"][in_case & (rows["controller"] == "adaptive")]
            f = rows["settled"][in_case & (rows["controller"] == "frozen")]
            paired.append(
                {
                    "case": case.name,
                    "both": int((a & f).sum()),
                    "adaptive_only": int((a & ~f).sum()),
                    "frozen_only": int((~a & f).sum()),
                    "neither": int((~a & ~f).sum()),
                }
            )
    return {
        "sweep": spec.name,
        "title": spec.title,
        "seed": spec.seed,
        "rollouts": int(len(rows["index"])),
        "success": f"status ok and max|y| < 0.01{_unit(y_unit)} from the settling time to the horizon",
        "units": {"y": y_unit, "u": u_unit},
        "groups": groups,
        "paired": paired,
        # valid but questionable settings of each case's scenario (e.g. K0 <= ||k*||), also printed on stderr
        "warnings": {case.name: list(case.scenario.warnings) for case in spec.cases if case.scenario.warnings},
    }


def write_summary(out, spec: SweepSpec, rows: dict) -> dict:
    summary = summarise(spec, rows)
    text = json.dumps(summary, indent=2, allow_nan=False, default=float) + "\n"
    atomic_write(Path(out) / "summary.json", lambda tmp: Path(tmp).write_text(text))
    return summary


def _unit(unit: str) -> str:
    return f" {unit}" if unit else ""


def headline(group: dict, unit: str = "") -> str:
    """One line for the terminal / docs: success rate (Wilson CI), median settling time, peak torque."""
    lo, hi = group["success_wilson95"]
    st, pu = group["settling_time_s"], group["peak_abs_u"]
    parts = [
        f"{group['case']}/{group['controller']}: {group['settled']}/{group['n']} settled "
        f"({100 * group['success_rate']:.1f} %, 95 % CI {100 * lo:.1f}-{100 * hi:.1f} %)",
        f"diverged {group['status']['diverged']}, max_steps {group['status']['max_steps']}",
    ]
    if st:
        parts.append(f"settling time median {st['q50']:.2f} s (q95 {st['q95']:.2f} s)")
    if pu:
        parts.append(f"peak |u| median {pu['q50']:.1f}{_unit(unit)} (q95 {pu['q95']:.1f})")
    return "; ".join(parts)


def markdown_table(summary: dict) -> str:
    """summary.json as a Markdown table (the form docs/results.md quotes)."""

    def q(d, key, fmt):
        return "-" if not d else f"{d['q50']:{fmt}} [{d['q05']:{fmt}}, {d['q95']:{fmt}}]"

    lines = [
        "| case | controller | settled / n | success (95 % Wilson) | diverged | ok, not settled "
        "| settling time s, median [q05, q95] | peak \\|u\\|"
        + _unit(summary.get("units", {}).get("u", ""))
        + ", median [q05, q95] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for g in summary["groups"]:
        lo, hi = g["success_wilson95"]
        not_settled = g["status"]["ok"] - g["settled"]
        lines.append(
            f"| {g['title']} | {g['controller']} | {g['settled']} / {g['n']} | {100 * g['success_rate']:.1f} % "
            f"[{100 * lo:.1f}, {100 * hi:.1f}] | {g['status']['diverged']} | {not_settled} "
            f"| {q(g['settling_time_s'], 'q50', '.2f')} | {q(g['peak_abs_u'], 'q50', '.1f')} |"
        )
    return "\n".join(lines)
