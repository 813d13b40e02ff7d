"""Is the last iterate of a gradient run representative? The held-out success of the
iterates along one `jaxadapt tune` run, beside their success on a separate selection
batch (docs/tuning.md, "Along one run").

    python benchmarks/tune_trajectory.py --out DIR [--tune sweeps/tune.toml] [--every 20]

Trains `--tune` once into DIR (the same run as `jaxadapt tune`: the same seed, the
same programs), keeping the checkpoint of every `--every`-th iteration. Each kept
iterate then runs the validation's held-out batch (`[validate]`, first switch) and a
selection batch from the training distribution with another seed (`--select-seed`,
`--select-size`), both with the validation's accurate solver. Writes
DIR/trajectory.{json,md} and, with `--results`, benchmarks/results/tune_trajectory.*.
"""

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tune", type=Path, default=REPO / "sweeps" / "tune.toml")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--every", type=int, default=20)
    p.add_argument("--select-seed", type=int, default=2000)
    p.add_argument("--select-size", type=int, default=512)
    p.add_argument("--results", action="store_true", help="also write benchmarks/results/tune_trajectory.*")
    a = p.parse_args()
    if a.every <= 0 or a.select_size <= 0:
        p.error("--every and --select-size must be positive")
    out = a.out.resolve()
    if (out / "checkpoint.npz").exists():
        p.error(f"{out} holds a checkpoint; choose another --out")

    os.environ["XLA_FLAGS"] = (
        f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={os.cpu_count() or 1}".strip()
    )
    import equinox as eqx
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxadapt.cache import enable_cache
    from jaxadapt.tune.cli import write_tuned
    from jaxadapt.tune.config import load_problem
    from jaxadapt.tune.train import _load_checkpoint, _read_checkpoint, optimizer_for, train
    from jaxadapt.tune.validate import held_out, summarise

    enable_cache()
    problem = load_problem(a.tune)
    iterations = problem.config["optimizer"]["iterations"]
    out.mkdir(parents=True, exist_ok=True)
    kept = out / "iterates"
    kept.mkdir(exist_ok=True)

    def keep(it, row):
        if (it + 1) % a.every == 0 or it + 1 == iterations:
            shutil.copy(out / "checkpoint.npz", kept / f"iteration_{it + 1:04d}.npz")

    t0 = time.perf_counter()
    train(problem, out, callback=keep)
    train_s = time.perf_counter() - t0
    params, static = eqx.partition(problem.tunable, problem.spec)
    optimizer, _ = optimizer_for(problem)
    opt_state = optimizer.init(params)
    vc = problem.config["validate"]
    switch = vc["switches"][0]
    rows = []
    designs = [(0, problem.base)] + [(int(f.stem.split("_")[1]), f) for f in sorted(kept.glob("iteration_*.npz"))]
    for iteration, source in designs:
        if iteration == 0:
            scenario = source
        else:
            _, trained, _, history = _load_checkpoint(source, _read_checkpoint(source), problem, params, opt_state)
            folder = out / f"design_{iteration:04d}"
            folder.mkdir(exist_ok=True)
            scenario = write_tuned(folder, problem, eqx.combine(trained, static))
        h = summarise(held_out(problem, scenario, switch), vc["cvar_alpha"])
        s = summarise(held_out(problem, scenario, switch, a.select_size, a.select_seed), vc["cvar_alpha"])
        loss = history[iteration - 1]["loss"] if iteration else None
        rows.append({"iteration": iteration, "training_loss": loss, "held_out": h, "selection": s})
        print(
            f"iteration {iteration:4d}: held-out {100 * h['success_rate']:.1f} % "
            f"(fallen {100 * h['fallen_rate']:.1f} %), selection {100 * s['success_rate']:.1f} %",
            flush=True,
        )
    best = max(rows, key=lambda r: r["selection"]["success_rate"])
    report = {
        "tune": str(a.tune),
        "switch": switch,
        "held_out": {k: vc[k] for k in ("size", "seed", "t1", "rtol", "atol")},
        "selection": {"size": a.select_size, "seed": a.select_seed},
        "train_seconds": train_s,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "rows": rows,
        "chosen_by_selection": best["iteration"],
    }
    lines = [
        f"# Held-out success along one gradient run ({report['date']})",
        "",
        f"`{a.tune.name}` trained once ({iterations} iterations, {train_s:.0f} s); the iterate of every {a.every} iterations "
        f"on the held-out batch ({vc['size']} rollouts, seed {vc['seed']}, {vc['t1']:g} s, {switch} switch) and on "
        f"a selection batch from the training distribution ({a.select_size} rollouts, seed {a.select_seed}), "
        f"both with the validation's solver (rtol {vc['rtol']:g}). Iteration 0 is the defaults.",
        "",
        "| iteration | training loss | held-out settled | 95 % interval | held-out fallen | selection settled |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        h, s = r["held_out"], r["selection"]
        loss = "-" if r["training_loss"] is None else f"{r['training_loss']:.3f}"
        lines.append(
            f"| {r['iteration']} | {loss} | {h['settled']}/{h['n']} ({100 * h['success_rate']:.1f} %) | "
            f"[{100 * h['success_95'][0]:.1f}, {100 * h['success_95'][1]:.1f}] % | {100 * h['fallen_rate']:.1f} % | "
            f"{100 * s['success_rate']:.1f} % |"
        )
    lines += [
        "",
        f"Chosen by the selection batch: iteration {best['iteration']}, held-out "
        f"{100 * best['held_out']['success_rate']:.1f} %; the last iterate: "
        f"{100 * rows[-1]['held_out']['success_rate']:.1f} %.",
        "",
    ]
    text = "\n".join(lines)
    targets = [out / "trajectory"] + ([REPO / "benchmarks" / "results" / "tune_trajectory"] if a.results else [])
    for t in targets:
        t.with_suffix(".json").write_text(json.dumps(report, indent=1, default=float) + "\n")
        t.with_suffix(".md").write_text(text)
    print(text)
    print("wrote " + ", ".join(str(t.with_suffix(".md")) for t in targets))
    return 0


if __name__ == "__main__":
    sys.exit(main())
