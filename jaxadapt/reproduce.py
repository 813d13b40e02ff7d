"""The paper's Section 4 (Figures 3-9) on the project's default design constants."""

import json
import math
import sys
from importlib import resources
from pathlib import Path

from . import plots
from .files import atomic_write
from .run import run, save_npz
from .scenario import load

#: scenario file -> (title, figures it reproduces)
SCENARIOS = {
    "fig3_4_random_init": ("random initial estimates (Figures 3, 4)", ("fig3_parameters_gains", "fig4_angles")),
    "fig5": ("q(0) = (pi/4, -pi/4) (Figure 5)", ("fig5_angles",)),
    "fig6_7": ("q(0) = (-pi/3, pi/6) (Figures 6, 7)", ("fig6_angles", "fig7_torques")),
    "fig8_9": ("30 % perturbed arm, q(0) = (-pi/3, pi/6) (Figures 8, 9)", ("fig8_angles", "fig9_torques")),
}


def scenario_path(name: str) -> Path:
    return Path(str(resources.files("jaxadapt") / "scenarios" / f"{name}.toml"))


def output_files() -> list[str]:
    """Every file `reproduce` writes into its folder."""
    names = [f"{name}.npz" for name in SCENARIOS] + [f"{fig}.png" for _, figs in SCENARIOS.values() for fig in figs]
    return names + ["summary.json"]


def reproduce(out, progress=print) -> dict:
    """Run every Section 4 scenario; write RUN npz files, PNG figures and summary.json."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {}
    for i, (name, (title, figures)) in enumerate(SCENARIOS.items(), 1):
        progress(f"[{i}/{len(SCENARIOS)}] {name}: {title} ...")
        scenario = load(scenario_path(name))
        result = run(scenario)
        save_npz(out / f"{name}.npz", result, {"A_m": scenario.design.A_m, "G0": scenario.design.G0})
        for fig in figures:
            plots.FIGURES[fig.split("_", 1)[1]](result, scenario, title, out / f"{fig}.png")
        s = result.summary.as_row()
        summary[name] = {
            "title": title,
            "status": s["status"],
            "final_abs_q": s["final_max_abs_y"],
            "settling_time": s["settling_time"] if math.isfinite(s["settling_time"]) else None,
            "peak_abs_u": s["peak_abs_u"],
            **{k: s[k] for k in ("B_hat_settled", "G_hat_settled", "K_settled", "settled", "min_certificate_margin")},
            "horizon": float(scenario.ts[-1]),
            "random_init": scenario.config["random_init"] if "random" in name else None,
            "warnings": list(scenario.warnings),  # e.g. K0 <= ||k*|| (docs/design.md); also printed on stderr
        }
        for w in scenario.warnings:
            print(f"jaxadapt: warning: {name}: {w}", file=sys.stderr)
        st = summary[name]["settling_time"]
        progress(
            f"      status {s['status']}, settling time {'never' if st is None else f'{st:.2f} s'}, "
            f"peak |u| {s['peak_abs_u']:.1f} N m"
        )
    atomic_write(out / "summary.json", lambda tmp: Path(tmp).write_text(json.dumps(summary, indent=2)))
    return summary
