#!/usr/bin/env python
"""Gradient tuning against random search and CMA-ES at equal budget (issue 11).

    nice -n 10 python benchmarks/tune_compare.py --out /work/runs/tune_compare
    nice -n 10 python benchmarks/tune_compare.py --out DIR --seeds 1 2 3 --methods adam cmaes

For every (method, seed) a copy of `sweeps/tune.toml` (or `--file`) is run with
`jaxadapt tune`, in its own folder, resumed where a folder exists (so the study
survives a kill). The seed sets the training batches (`[batch] seed`) and the
search's draws (`[search] seed`); the held-out set (`[validate]`) is the same for all.

Budget (`--budget`):
- `rollouts`: every method gets the gradient run's iterations x batch size rollout
  evaluations (each gradient rollout, forward and reverse, counted as one);
- `seconds` (default): each search gets the wall time of the gradient run with the
  same seed, its compile excluded (iteration 0's time replaced by the median of the
  others); the searches' compile is not charged either. So the gradient runs first.
  `--seconds S` gives every search S seconds instead (for a gradient run that shared
  the machine, whose iterations were slowed).

Then each tuned scenario is simulated on the paper's fig5 scenario (settling time,
peak torque). Two optional `jaxadapt sweep` studies run on every tuned file, on the
defaults, and on each `--design NAME=scenario.toml` (any point of the searched space):
- `--generalise N`: a perturb30 copy (N rollouts), a distribution tuning never saw;
- `--failure-map N`: the tune file's own distribution ([batch]: q(0) box, arm +-p %,
  initial-estimate spreads) over the validation horizon, N rollouts; its rows say where
  the failures sit: success by thirds of every sampled column.
Writes DIR/compare.json and DIR/compare.md (the table of docs/tuning.md).
"""

import argparse
import copy
import json
import math
import statistics
import subprocess
import sys
import tomllib
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))
from bench_commands import write_toml  # noqa: E402


def run(args: list[str], log: Path) -> None:
    with open(log, "a") as f:
        code = subprocess.call(
            [sys.executable, "-m", "jaxadapt.cli", *args], cwd=REPO, stdout=f, stderr=subprocess.STDOUT
        )
    if code != 0:
        sys.exit(f"tune_compare: `jaxadapt {' '.join(args)}` exited {code}; see {log}")


def variant(
    raw: dict, base_dir: Path, method: str, seed: int, budget: str, seconds: float | None, search_batch: int | None
) -> dict:
    cfg = copy.deepcopy(raw)
    cfg["problem"]["base"] = str((base_dir / cfg["problem"]["base"]).resolve())
    cfg["batch"]["seed"] = seed
    cfg["optimizer"]["method"] = method
    search = cfg.setdefault("search", {})
    search["seed"] = seed
    if search_batch:
        search["batch_size"] = search_batch
    if method != "adam" and budget == "seconds":
        search["budget"] = "seconds"
        search["seconds"] = float(seconds)
    return cfg


def gradient_seconds(history: Path) -> float:
    """The gradient run's training time without its compile (in iteration 0)."""
    import csv

    s = [float(r["seconds"]) for r in csv.DictReader(history.open())]
    return statistics.median(s[1:]) * len(s) if len(s) > 1 else s[0]


FIG5 = """
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
from jaxadapt.cache import enable_cache
enable_cache()
from jaxadapt.run import run
from jaxadapt.scenario import load
print(json.dumps(run(load(sys.argv[1])).summary.as_row()))
"""


def fig5_price(tuned: Path, folder: Path, log: Path) -> dict:
    """The tuned file's own scenario (the paper's fig5 with the tuned constants):
    settling time, peak torque and the rest of its summary."""
    done = folder / ("fig5_tuned.json" if tuned.name == "tuned.toml" else "fig5_default.json")
    if not done.exists():
        text = subprocess.check_output([sys.executable, "-c", FIG5, str(tuned)], cwd=REPO, text=True)
        done.write_text(text.strip().splitlines()[-1])
    return json.loads(done.read_text())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--file", default=str(REPO / "sweeps" / "tune.toml"))
    p.add_argument("--out", required=True)
    p.add_argument("--methods", nargs="+", default=["adam", "random", "cmaes"])
    p.add_argument("--seeds", nargs="+", type=int, default=[1, 2])
    p.add_argument("--budget", choices=("seconds", "rollouts"), default="seconds")
    p.add_argument(
        "--seconds",
        type=float,
        default=None,
        help="the searches' budget in seconds, instead of this seed's gradient run's (e.g. when that run shared the machine)",
    )
    p.add_argument("--search-batch", type=int, default=64, help="[search] batch_size of the baselines")
    p.add_argument("--generalise", type=int, default=0, help="n per controller of a perturb30 sweep on each tuned file")
    p.add_argument(
        "--failure-map", type=int, default=0, help="n of a sweep of the tune distribution on each tuned file"
    )
    p.add_argument(
        "--design",
        action="append",
        default=[],
        metavar="NAME=SCENARIO.toml",
        help="a hand-picked design evaluated in the sweeps beside the defaults",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a value of the tune file (TOML syntax), e.g. --set batch.size=128",
    )
    a = p.parse_args(argv)
    if bad := [d for d in a.design if "=" not in d or not d.split("=", 1)[1]]:
        p.error(f"--design {bad[0]}: write NAME=SCENARIO.toml")
    src = Path(a.file).resolve()
    raw = tomllib.loads(src.read_text())
    for item in a.set:
        key, _, value = item.partition("=")
        section, _, name = key.partition(".")
        try:
            raw.setdefault(section, {})[name] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError as e:
            p.error(f"--set {item}: write SECTION.KEY=VALUE with a TOML value (strings quoted: '\"vmap\"'); {e}")
    out = Path(a.out).resolve()  # the jaxadapt commands run in the repository
    if out.exists() and not out.is_dir():
        p.error(f"--out: {a.out} is a file, not a folder")
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in a.seeds:
        grad_s = None
        for method in sorted(a.methods, key=lambda m: m != "adam"):
            folder = out / f"{method}-{seed}"
            log = out / f"{method}-{seed}.log"
            if method != "adam" and a.budget == "seconds":
                if a.seconds:
                    grad_s = a.seconds
                elif "adam" not in a.methods:
                    sys.exit("tune_compare: --budget seconds needs the adam run (its wall time is the budget)")
                else:
                    grad_s = gradient_seconds(out / f"adam-{seed}" / "history.csv")
            cfg = variant(raw, src.parent, method, seed, a.budget, grad_s, a.search_batch)
            path = write_toml(cfg, out / f"{method}-{seed}.toml")
            if not (folder / "validation.json").exists():
                resume = ["--resume"] if folder.exists() and any(folder.glob("*")) else []
                print(f"tune_compare: {method} seed {seed} ...", flush=True)
                run(["tune", str(path), "--out", str(folder), *resume], log)
            report = json.loads((folder / "validation.json").read_text())
            row = {
                "method": method,
                "seed": seed,
                "budget": report["budget"],
                "rows": report["rows"],
                "fig5": fig5_price(folder / "tuned.toml", folder, log),
            }
            sweeps(row, folder / "tuned.toml", folder, raw, a, log)
            rows.append(row)
    base = (src.parent / raw["problem"]["base"]).resolve()
    result = {
        "file": str(src),
        "overrides": a.set,
        "budget": a.budget,
        "search_batch": a.search_batch,
        "runs": rows,
        "default_fig5": fig5_price(base, out, out / "defaults.log"),
        "designs": [],
    }
    for name, scenario in [("defaults", base)] + [tuple(d.split("=", 1)) for d in a.design]:
        folder = out / f"design-{name}"
        folder.mkdir(exist_ok=True)
        design = {"method": name, "seed": "-"}
        sweeps(design, Path(scenario).resolve(), folder, raw, a, out / f"design-{name}.log")
        result["designs"].append(design)
    (out / "compare.json").write_text(json.dumps(result, indent=2, default=float))
    (out / "compare.md").write_text(markdown(result))
    print(markdown(result))
    return 0


def sweeps(row: dict, scenario: Path, folder: Path, tune_raw: dict, a, log: Path) -> None:
    if a.generalise:
        row["generalise"] = generalise(scenario, folder, a.generalise, log)
    if a.failure_map:
        row["failure_map"] = failure_map(scenario, folder, tune_raw, a.failure_map, log)


def _sweep(raw: dict, scenario: Path, folder: Path, name: str, n: int, log: Path) -> tuple[dict, Path]:
    raw["sweep"].update(base=str(scenario), n=n, controllers=["adaptive"], chunk=min(n, 500))
    path = write_toml(raw, folder / f"{name}.toml")
    sweep_out = folder / name
    if not (sweep_out / "summary.json").exists():
        resume = ["--resume"] if sweep_out.exists() else []
        run(["sweep", str(path), "--out", str(sweep_out), *resume], log)
    g = json.loads((sweep_out / "summary.json").read_text())["groups"][0]
    summary = {
        "n": g["n"],
        "success_rate": g["success_rate"],
        "success_wilson95": g["success_wilson95"],
        "fallen": g["status"].get("diverged", 0) / g["n"],
    }
    return summary, sweep_out


def generalise(scenario: Path, folder: Path, n: int, log: Path) -> dict:
    """`jaxadapt sweep` of perturb30 (q(0) in [-pi/3, pi/3]^2, arm +-30 %, nominal
    initial estimates; n rollouts) on the scenario's constants."""
    raw = tomllib.loads((REPO / "sweeps" / "perturb30.toml").read_text())
    return _sweep(raw, scenario, folder, "perturb30", n, log)[0]


#: the sampled columns of a sweep's table that the failure map bins
MAP_COLUMNS = ("q1_0", "q2_0", "L1", "L2", "M1", "M2", "dB_hat0", "dG_hat0")


def failure_map(scenario: Path, folder: Path, tune_raw: dict, n: int, log: Path) -> dict:
    """`jaxadapt sweep` of the tune file's training distribution over its validation
    horizon, and the success rate in each third (by quantile) of every sampled column."""
    import numpy as np

    from jaxadapt.sweep.store import read_table

    b, v = tune_raw["batch"], tune_raw.get("validate", {})
    raw = {
        "sweep": {"seed": 4242, "title": "tune distribution"},
        "sample": {
            "q0": "uniform",
            "q0_low": b["q0_low"],
            "q0_high": b["q0_high"],
            "percent": 100 * b["perturb"],
            "spread_B_hat": b["spread_B_hat"],
            "spread_G_hat": b["spread_G_hat"],
            "spread_K": b["spread_K"],
        },
        "scenario": {"simulation": {"t1": v.get("t1", 20.0)}},
    }
    summary, sweep_out = _sweep(raw, scenario, folder, "tune_distribution", n, log)
    rows = read_table(sweep_out / "rollouts.csv")
    ok = rows["settled"]  # settled implies status ok (jaxadapt.metrics)
    bins = {}
    for key in MAP_COLUMNS:
        x = rows[key]
        if np.ptp(x) == 0:
            continue
        edges = np.quantile(x, [0, 1 / 3, 2 / 3, 1])
        third = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, 2)
        bins[key] = {
            "edges": edges.tolist(),
            "settled": [float(ok[third == k].mean()) for k in range(3)],
            "fallen": [float((rows["status"][third == k] == "diverged").mean()) for k in range(3)],
        }
    summary["thirds"] = bins
    return summary


def _pct(x):
    return f"{100 * x:.1f}"


def markdown(result: dict) -> str:
    lines = [
        f"Budget: equal {result['budget']} (searches on batches of {result['search_batch']}); held-out: each run's "
        "validation.json (the same seed and size for every run). fig5: the tuned constants on the paper's scenario.",
        "",
        "| method | seed | rollout evaluations | wall s (compile) | held-out settled [95 %] | fallen | CVaR0.8 J "
        "| fig5 settling s | fig5 peak torque |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    defaults = {}
    for r in result["runs"]:
        b = r["budget"]
        for name, v in r["rows"].items():
            kind, switch = name.split("/")
            if kind == "default":
                defaults.setdefault(switch, v)
        tuned = {k.split("/")[1]: v for k, v in r["rows"].items() if k.startswith("tuned/")}
        v = tuned.get("continuous") or next(iter(tuned.values()))
        lo, hi = v["success_95"]
        comp = b.get("compile_seconds")
        wall = f"{b['seconds']:.0f}" + (f" ({comp:.0f})" if comp is not None else "")
        f5 = r["fig5"]
        lines.append(
            f"| {r['method']} | {r['seed']} | {b['rollouts']:,} | {wall} | {_pct(v['success_rate'])} "
            f"[{_pct(lo)}, {_pct(hi)}] | {_pct(v['fallen_rate'])} | {v['J_cvar_0.8']:.3g} "
            f"| {_fmt(f5.get('settling_time'))} | {_fmt(f5.get('peak_abs_u'))} |"
        )
    for switch, v in defaults.items():
        lo, hi = v["success_95"]
        f5 = result.get("default_fig5", {})
        lines.append(
            f"| defaults ({switch}) | - | - | - | {_pct(v['success_rate'])} [{_pct(lo)}, {_pct(hi)}] "
            f"| {_pct(v['fallen_rate'])} | {v['J_cvar_0.8']:.3g} | {_fmt(f5.get('settling_time'))} "
            f"| {_fmt(f5.get('peak_abs_u'))} |"
        )
    every = result["runs"] + result.get("designs", [])
    if any("generalise" in r or "failure_map" in r for r in every):
        lines += [
            "",
            "`jaxadapt sweep` on each design: the tune distribution over the validation horizon (a fresh "
            "seed), and perturb30 (q(0) in [-pi/3, pi/3]^2, nominal initial estimates), never trained on:",
            "",
            "| design | seed | tune distribution: n | settled [95 %] | fallen | perturb30: n | settled [95 %] "
            "| fallen |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in every:
            cells = []
            for key in ("failure_map", "generalise"):
                g = r.get(key)
                if g:
                    lo, hi = g["success_wilson95"]
                    cells += [str(g["n"]), f"{_pct(g['success_rate'])} [{_pct(lo)}, {_pct(hi)}]", _pct(g["fallen"])]
                else:
                    cells += ["-", "-", "-"]
            lines.append(f"| {r['method']} | {r['seed']} | " + " | ".join(cells) + " |")
    maps = [r for r in every if "failure_map" in r]
    if maps:
        lines += [
            "",
            "Where the failures sit (tune distribution): settled % in the low / middle / high third of "
            "each sampled column (dB_hat0, dG_hat0: the initial estimates' relative error):",
            "",
            "| design | seed | " + " | ".join(MAP_COLUMNS) + " |",
            "|---|---|" + "---|" * len(MAP_COLUMNS),
        ]
        for r in maps:
            t = r["failure_map"]["thirds"]
            cells = [" / ".join(f"{100 * x:.0f}" for x in t[k]["settled"]) if k in t else "-" for k in MAP_COLUMNS]
            lines.append(f"| {r['method']} | {r['seed']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _fmt(x):
    if x is None:
        return "-"
    return "inf" if isinstance(x, float) and math.isinf(x) else f"{x:.3g}"


if __name__ == "__main__":
    raise SystemExit(main())
