#!/usr/bin/env python
"""What a user gets: the `jaxadapt` commands timed end to end, beside their reference
paths, in one run (issue 8).

    python benchmarks/bench_commands.py --quick   # a few minutes: n = 500 per controller
    python benchmarks/bench_commands.py           # the shipped perturb30 file

1. `jaxadapt sweep sweeps/perturb30.toml` on the engine and with `--engine diffrax`,
   each in a fresh process with a fresh compilation cache (compilation included),
   then the engine once more with the cache warm and, on a CPU with AVX-512, cold at
   XLA's own 256-bit vector width (the sweep asks for 512). `--diffrax-n N` runs the reference
   on the first N samples per controller only (a copy of the file with n = N) and
   scales its time to the full file (said so in the table; an estimate, which on
   2026-12-17 was 35 % off: the default runs the whole file).
2. The engine's cost per rollout-step with the sweep's metrics folded in against
   without (in-process, one device, the same rollouts, the sweep's lanes), and the
   steps and wall time each takes.
3. One tuning gradient of `sweeps/tune.toml`'s loss for 1024 rollouts of 10 s against
   the forward loss of the same rollouts, with compile times and peak memory.
4. `jaxadapt tune` wall time per iteration with batches of 512 (from history.csv), beside
   the command before issue 8 (commit `BEFORE`, from `git archive`) at its batches of 64.

Writes benchmarks/results/commands.{json,md}. Start-up is benchmarks/startup.py.
"""

import argparse
import csv
import io
import json
import os
import resource
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
import tomllib
from pathlib import Path

import targets
from bench_throughput import cpu_model

HERE = Path(__file__).resolve().parent
REPO = HERE.parent


def _toml_value(v):
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def write_toml(raw: dict, path: Path) -> Path:
    """A small TOML writer (tables of scalars and lists, nested tables as [a.b])."""
    lines = []

    def table(prefix, d):
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        if scalars or not prefix:
            if prefix:
                lines.append(f"[{prefix}]")
            lines.extend(f"{k} = {_toml_value(v)}" for k, v in scalars.items())
        for k, v in d.items():
            if isinstance(v, dict):
                table(f"{prefix}.{k}" if prefix else k, v)

    table("", raw)
    path.write_text("\n".join(lines) + "\n")
    return path


def sweep_copy(name: str, folder: Path, n: int | None = None) -> Path:
    """sweeps/NAME.toml with its paths made absolute (and n replaced)."""
    src = REPO / "sweeps" / f"{name}.toml"
    raw = tomllib.loads(src.read_text())
    raw["sweep"]["base"] = str((src.parent / raw["sweep"]["base"]).resolve())
    if n is not None:
        raw["sweep"]["n"] = n
    return write_toml(raw, folder / f"{name}.toml")


def run_command(args, env_extra=None, cwd=None) -> dict:
    env = {**os.environ, **(env_extra or {})}
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "jaxadapt.cli", *args], env=env, cwd=cwd, capture_output=True, text=True
    )
    wall = time.perf_counter() - t0
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise RuntimeError(f"jaxadapt {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return {"wall_s": wall, "stdout_tail": proc.stdout[-600:], "child_maxrss_mb": usage.ru_maxrss / 1024}


def bench_sweeps(quick: bool, diffrax_n: int | None, work: Path) -> dict:
    n = 500 if quick else None
    path = sweep_copy("perturb30", work, n)
    raw = tomllib.loads(path.read_text())
    total = raw["sweep"]["n"] * len(raw["sweep"]["controllers"])
    out = {"file": "sweeps/perturb30.toml" + (f" (n = {n})" if n else ""), "rollouts": total, "rows": []}
    cold = {"JAXADAPT_CACHE_DIR": str(work / "cache-engine")}
    for label, env, extra in (("engine, cold cache", cold, []), ("engine, warm cache", cold, [])):
        r = run_command(["sweep", str(path), "--out", str(work / f"out-{len(out['rows'])}")], env)
        out["rows"].append({"command": f"jaxadapt sweep ({label})", "rollouts": total, **r})
        print(out["rows"][-1]["command"], f"{r['wall_s']:.1f} s", flush=True)
    if not quick:  # the sweep's own result, to set beside docs/results.md's table
        shutil.copy(work / "out-0" / "summary.json", HERE / "results" / "commands_perturb30_summary.json")
    from jaxadapt.cli import _avx512

    if _avx512():  # the sweep asks for 512-bit vectors here (docs/sweeps.md, "Wide vectors"): XLA's own width beside it
        narrow = {"JAXADAPT_CACHE_DIR": str(work / "cache-256"), "XLA_FLAGS": "--xla_cpu_prefer_vector_width=256"}
        r = run_command(["sweep", str(path), "--out", str(work / "out-256")], narrow)
        same = (work / "out-256" / "rollouts.csv").read_bytes() == (work / "out-0" / "rollouts.csv").read_bytes()
        out["rows"].append({"command": "jaxadapt sweep (engine, cold cache, 256-bit vectors)", "rollouts": total, **r})
        out["narrow_same_rows"] = same
        print(out["rows"][-1]["command"], f"{r['wall_s']:.1f} s, the same rows: {same}", flush=True)
    ref_path, ref_total = path, total
    if diffrax_n is not None:
        (work / "sub").mkdir()
        ref_path = sweep_copy("perturb30", work / "sub", diffrax_n)
        ref_total = diffrax_n * len(raw["sweep"]["controllers"])
    r = run_command(
        ["sweep", str(ref_path), "--out", str(work / "out-diffrax"), "--engine", "diffrax"],
        {"JAXADAPT_CACHE_DIR": str(work / "cache-diffrax")},
    )
    row = {"command": "jaxadapt sweep --engine diffrax (cold cache)", "rollouts": ref_total, **r}
    if ref_total != total:
        row["extrapolated_wall_s"] = r["wall_s"] * total / ref_total
    out["rows"].append(row)
    print(row["command"], f"{r['wall_s']:.1f} s for {ref_total}", flush=True)
    ref_wall = row.get("extrapolated_wall_s", row["wall_s"])
    out["speedup_cold"] = ref_wall / out["rows"][0]["wall_s"]
    out["speedup_warm"] = ref_wall / out["rows"][1]["wall_s"]
    return out


#: alternating timed runs of each engine in the metrics section, of the forward loss
#: and the gradient in the gradient section
ROUNDS = 3


def bench_metrics(quick: bool) -> dict:
    """Engine with and without the SummaryReducer on the same rollouts (one device)."""
    import dataclasses

    import equinox as eqx
    import jax
    import numpy as np

    from jaxadapt.assemble import initial_state, make_loop
    from jaxadapt.engine import plant_axes, simulate_batch
    from jaxadapt.metrics import summary_reducer
    from jaxadapt.sweep.runner import Runner
    from jaxadapt.sweep.spec import load_spec

    spec = load_spec(REPO / "sweeps" / "perturb30.toml")
    case = spec.cases[0]
    sc = case.scenario
    N, L = (512 if quick else 2048), spec.lanes  # the sweep's own lanes
    runner = Runner(dataclasses.replace(spec, chunk=N), devices=jax.devices()[:1])
    drawn = runner.draw(case, np.arange(N))
    ts = np.asarray(sc.ts)
    template = make_loop(sc.plant, sc.design)
    axes = plant_axes(template)
    rows, programs = [], []
    for label, reducer in (("without metrics", None), ("with the sweep's metrics", summary_reducer(sc.design, ts))):

        def program(plants, initials, reducer=reducer):
            loop = eqx.tree_at(lambda lp: lp.plant, template, plants)
            s0 = jax.vmap(lambda i: initial_state(template, i))(initials)
            r = simulate_batch(loop, s0, float(ts[-1]), sc.integrator, loop_axes=axes, lanes=L, reducer=reducer, ts=ts)
            return r.num_steps, r.reduced

        t0 = time.perf_counter()
        compiled = jax.jit(program).lower(drawn.plant, drawn.initial).compile()
        compile_s = time.perf_counter() - t0
        rows.append(
            {"engine": label, "N": N, "lanes": L, "t1": float(ts[-1]), "compile_s": compile_s, "wall_s": np.inf}
        )
        programs.append(compiled)
    # the two alternate, best of ROUNDS each: the machine's speed drifts over minutes
    for _ in range(ROUNDS):
        for r, run in zip(rows, programs):
            t0 = time.perf_counter()
            steps, _ = jax.block_until_ready(run(drawn.plant, drawn.initial))
            r["wall_s"] = min(r["wall_s"], time.perf_counter() - t0)
            r["steps"] = int(np.sum(steps))
    for r in rows:
        r["us_per_rollout_step"] = r["wall_s"] / r["steps"] * 1e6
        print(
            r["engine"], f"{r['us_per_rollout_step']:.3f} us/rollout-step, compile {r['compile_s']:.1f} s", flush=True
        )
    without, with_ = rows
    return {
        "rows": rows,
        "ratio": with_["us_per_rollout_step"] / without["us_per_rollout_step"],
        "steps_ratio": with_["steps"] / without["steps"],
        "wall_ratio": with_["wall_s"] / without["wall_s"],
    }


def peak_rss_mb() -> float:
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM"):
            return int(line.split()[1]) / 1024
    return float("nan")


def bench_gradient(quick: bool) -> dict:
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxadapt.tune.config import load_problem
    from jaxadapt.tune.objective import batch_loss, make_batch
    from jaxadapt.tune.train import loss_and_grad

    problem = load_problem(REPO / "sweeps" / "tune.toml")
    N = 128 if quick else 1024
    batch = make_batch(problem.sampler, problem.base, 1, jnp.arange(N))
    params, static = eqx.partition(problem.tunable, problem.spec)
    ts = tuple(problem.ts.tolist())
    integ = problem.integrator

    @eqx.filter_jit
    def forward(p):
        return batch_loss(eqx.combine(p, static), batch, ts, integ, problem.objective)[0]

    out = {"N": N, "t1": float(ts[-1]), "integrator": f"{integ.solver} dt = {integ.dt}, {integ.batching}"}
    fns = {
        "forward": lambda: forward(params),
        "gradient": lambda: loss_and_grad(params, static, batch, ts, integ, problem.objective),
    }
    first = {}
    for name, fn in fns.items():  # the first call compiles
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        first[name] = time.perf_counter() - t0
        out[f"{name}_peak_rss_mb"] = peak_rss_mb()
    # then the two alternately, ROUNDS times each: the machine's speed drifts
    for name in fns:
        out[f"{name}_runs_s"] = []
    for _ in range(ROUNDS):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            out[f"{name}_runs_s"].append(time.perf_counter() - t0)
    for name in fns:
        out[f"{name}_s"] = float(np.median(out[f"{name}_runs_s"]))
        out[f"{name}_compile_s"] = first[name] - out[f"{name}_s"]
        runs = ", ".join(f"{t:.2f}" for t in out[f"{name}_runs_s"])
        print(name, f"median {out[f'{name}_s']:.2f} s of {runs} (compile {out[f'{name}_compile_s']:.1f} s)", flush=True)
    out["ratio"] = out["gradient_s"] / out["forward_s"]
    return out


def tune_copy(src: Path, path: Path, changes: dict) -> tuple[Path, dict]:
    """The tune file `src` with its base path made absolute and `changes`
    ({section: {key: value}}) applied, written to `path`; (path, its contents)."""
    raw = tomllib.loads(src.read_text())
    raw["problem"]["base"] = str((src.parent / raw["problem"]["base"]).resolve())
    for section, values in changes.items():
        raw[section].update(values)
    return write_toml(raw, path), raw


def tune_seconds(folder: Path) -> tuple[list[dict], list[float], float]:
    """A `jaxadapt tune` run's history.csv rows, its seconds per iteration, and the
    steady time per iteration (the fastest after the first, which compiles)."""
    hist = list(csv.DictReader(io.StringIO((folder / "history.csv").read_text())))
    secs = [float(h["seconds"]) for h in hist]
    return hist, secs, min(secs[1:]) if len(secs) > 1 else secs[0]


def bench_tune(quick: bool, work: Path) -> dict:
    path, raw = tune_copy(
        REPO / "sweeps" / "tune.toml",
        work / "tune.toml",
        {
            "optimizer": {"iterations": 3},
            "batch": {"size": 128 if quick else 512},
            "validate": {"size": 64, "chunk": 64, "switches": ["continuous"]},
        },
    )
    rows = []
    for devices in (1, os.cpu_count() or 1):  # the batch's blocks on one core, then on all
        folder = work / f"tune-out-{devices}"
        r = run_command(
            ["tune", str(path), "--out", str(folder), "--devices", str(devices)],
            {"JAXADAPT_CACHE_DIR": str(work / "cache-tune")},
        )
        hist, secs, steady = tune_seconds(folder)
        rows.append(
            {
                "devices": devices,
                "seconds_per_iteration": secs,
                "steady_s": steady,
                "command_wall_s": r["wall_s"],
                "loss": [float(h["loss"]) for h in hist],
            }
        )
        print(f"tune, {devices} device(s): steady {rows[-1]['steady_s']:.1f} s per iteration", flush=True)
    return {
        "batch": raw["batch"]["size"],
        "iterations": raw["optimizer"]["iterations"],
        "rows": rows,
        "same_losses": rows[0]["loss"] == rows[-1]["loss"],
        "speedup": rows[0]["steady_s"] / rows[-1]["steady_s"],
        "before": bench_tune_before(work),
    }


#: the last commit before issue 8's engine: `jaxadapt tune` as the issue found it
BEFORE = "06818c7"


def bench_tune_before(work: Path) -> dict | None:
    """`jaxadapt tune` of commit BEFORE on its own sweeps/tune.toml (batches of 64,
    tsit5 with diffrax's reverse mode, one device), 3 iterations: the issue's "what 64
    take today", measured in the same run. None outside a git checkout."""
    archive = subprocess.run(["git", "-C", str(REPO), "archive", BEFORE], capture_output=True)
    if archive.returncode != 0:
        print(f"tune before {BEFORE}: skipped (no git history: {archive.stderr.decode()[-200:]})", flush=True)
        return None
    root = work / f"before-{BEFORE}"
    with tarfile.open(fileobj=io.BytesIO(archive.stdout)) as tar:
        tar.extractall(root, filter="data")
    # the validation comes after the training: its iterations are what is timed
    changes = {"optimizer": {"iterations": 3}, "validate": {"size": 8}}
    path, raw = tune_copy(root / "sweeps" / "tune.toml", work / "tune-before.toml", changes)
    cache = str(work / "cache-before")
    env = {"PYTHONPATH": str(root), "JAXADAPT_CACHE_DIR": cache, "JAX_COMPILATION_CACHE_DIR": cache}
    probe = subprocess.run(
        [sys.executable, "-c", "import jaxadapt; print(jaxadapt.__file__)"],
        env={**os.environ, **env},
        capture_output=True,
        text=True,
    )
    if not probe.stdout.strip().startswith(str(root)):  # the old package, not the installed one
        raise RuntimeError(f"tune before {BEFORE}: imported {probe.stdout.strip()!r}, not the archived copy")
    folder = work / "tune-out-before"
    r = run_command(["tune", str(path), "--out", str(folder)], env)
    _, secs, steady = tune_seconds(folder)
    out = {
        "commit": BEFORE,
        "batch": raw["batch"]["size"],
        "integrator": f"{raw['integrator']['solver']} rtol {raw['integrator']['rtol']:g}",
        "seconds_per_iteration": secs,
        "steady_s": steady,
        "command_wall_s": r["wall_s"],
    }
    print(f"tune before {BEFORE} (batch {out['batch']}): steady {out['steady_s']:.1f} s per iteration", flush=True)
    return out


def _span(seconds) -> str:
    return f"{min(seconds):.2f}-{max(seconds):.2f} s"


def markdown(res: dict) -> str:
    s = res["sweep"]
    lines = [
        f"# The commands, end to end ({res['date']})",
        "",
        f"{res['machine']}",
        "",
        f"## `jaxadapt sweep` on {s['file']}, {s['rollouts']} rollouts",
        "",
        "| command | rollouts | wall s | rollouts/s |",
        "|---|---|---|---|",
    ]
    for r in s["rows"]:
        extra = (
            f" (extrapolated to {s['rollouts']}: {r['extrapolated_wall_s']:.0f} s)"
            if "extrapolated_wall_s" in r
            else ""
        )
        lines.append(
            f"| {r['command']} | {r['rollouts']} | {r['wall_s']:.1f}{extra} | {r['rollouts'] / r['wall_s']:.0f} |"
        )
    lines += [
        "",
        f"Speed-up of the engine over `--engine diffrax`: {s['speedup_cold']:.1f}x (cold cache), "
        f"{s['speedup_warm']:.1f}x (warm cache).",
    ]
    if "narrow_same_rows" in s:
        lines += [
            'On this AVX-512 CPU the sweep asks XLA for 512-bit vectors (docs/sweeps.md, "Wide vectors"); the '
            "256-bit row is XLA's own width, cold, in the same run. Its rollouts.csv is "
            + (
                "byte-identical to the 512-bit run's."
                if s["narrow_same_rows"]
                else "**not** identical to the 512-bit run's."
            )
        ]
    if any("extrapolated_wall_s" in r for r in s["rows"]):
        lines += [
            "The reference's time is its wall time on the slice scaled linearly, compilation included: "
            "an estimate only. Measured on 2026-12-17, the whole file took 450 s on `--engine diffrax`, "
            "where scaling 2,000 rollouts gave 605 s and a line through 1,000 and 2,000 gave 257 s: "
            "run the benchmark without --diffrax-n for numbers to quote."
        ]
    lines += [""]
    m = res["metrics"]
    lines += [
        "## Metrics inside the engine",
        "",
        "| engine | N | lanes | compile s | wall s | steps | us / rollout-step |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in m["rows"]:
        lines.append(
            f"| {r['engine']} | {r['N']} | {r['lanes']} | {r['compile_s']:.1f} | {r['wall_s']:.2f} "
            f"| {r['steps']} | {r['us_per_rollout_step']:.3f} |"
        )
    lines += [
        "",
        f"Ratio with / without metrics, per rollout-step: {m['ratio']:.2f} (target 1.3).",
        f"With the metrics a rollout also takes {m['steps_ratio']:.2f}x the steps (a step holds at most one "
        f"saved time, so it is capped at the save interval, docs/sweeps.md): wall time {m['wall_ratio']:.2f}x.",
        "",
    ]
    g = res["gradient"]
    lines += [
        "## One tuning gradient",
        "",
        f"{g['N']} rollouts of {g['t1']:g} s ({g['integrator']}), the medians of {len(g['gradient_runs_s'])} calls "
        f"each, alternately: forward {g['forward_s']:.2f} s ({_span(g['forward_runs_s'])}), gradient "
        f"{g['gradient_s']:.2f} s ({_span(g['gradient_runs_s'])}), ratio {g['ratio']:.2f} (target 5). Compile: forward {g['forward_compile_s']:.0f} s, "
        f"gradient {g['gradient_compile_s']:.0f} s. Peak RSS after the gradient: {g['gradient_peak_rss_mb']:.0f} MB.",
        "",
    ]
    t = res.get("tune")
    if t:
        lines += [
            "## `jaxadapt tune`",
            "",
            f"Batch {t['batch']}, {t['iterations']} iterations, the batch's blocks of "
            "`jaxadapt.tune.objective.BLOCK` rollouts shared by the devices:",
            "",
            "| devices | seconds per iteration (the first compiles) | steady s per iteration | command wall s |",
            "|---|---|---|---|",
        ]
        for r in t["rows"]:
            lines.append(
                f"| {r['devices']} | {', '.join(f'{x:.1f}' for x in r['seconds_per_iteration'])} "
                f"| {r['steady_s']:.1f} | {r['command_wall_s']:.0f} |"
            )
        lines += [
            "",
            f"Speed-up on all devices: {t['speedup']:.2f}x; the training losses are "
            f"{'bitwise the same' if t['same_losses'] else 'NOT the same'} on 1 and on all devices.",
            "",
        ]
        b = t.get("before")
        if b:
            now = t["rows"][-1]["steady_s"]
            lines += [
                f"The command before issue 8 (commit {b['commit']}, its own sweeps/tune.toml: batches of "
                f"{b['batch']}, {b['integrator']} with diffrax's reverse mode, one device), 3 iterations in "
                f"the same run: {', '.join(f'{x:.1f}' for x in b['seconds_per_iteration'])} s per iteration, "
                f"steady {b['steady_s']:.1f} s. Target: batches of {t['batch']} in no more time per iteration "
                f"than {b['batch']} took then: {now:.1f} s against {b['steady_s']:.1f} s, "
                f"{'met' if now <= b['steady_s'] else 'not met'} ({now / b['steady_s']:.2f}x).",
                "",
            ]
    return "\n".join(lines)


#: the sections, in the order they run
SECTIONS = ("sweep", "metrics", "gradient", "tune")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--diffrax-n", type=int, default=None, help="reference sweep on this many samples per controller")
    p.add_argument("--skip", default="", help="comma-separated sections to skip: sweep,metrics,gradient,tune")
    p.add_argument(
        "--out", type=Path, default=None, help="default results/commands.json; with --quick results/commands_quick.json"
    )
    a = p.parse_args(argv)
    skip = set(filter(None, a.skip.split(",")))
    if unknown := sorted(skip - set(SECTIONS)):
        p.error(f"--skip: unknown section(s) {', '.join(unknown)} (known: {', '.join(SECTIONS)})")
    if a.out is None:
        a.out = HERE / "results" / ("commands_quick.json" if a.quick else "commands.json")
    if a.out.is_dir() or any(q.exists() and not q.is_dir() for q in a.out.parents):  # checked before the work
        p.error(f"--out: {a.out} must be a file path whose folders are folders")
    import jax

    jax.config.update("jax_enable_x64", True)
    res = {
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "quick": a.quick,
        "machine": f"{cpu_model()}, {os.cpu_count()} cores; jax {jax.__version__}; "
        f"load average at start {os.getloadavg()}",
    }
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        if "sweep" not in skip:
            res["sweep"] = bench_sweeps(a.quick, a.diffrax_n, work)
        if "metrics" not in skip:
            res["metrics"] = bench_metrics(a.quick)
        if "gradient" not in skip:
            res["gradient"] = bench_gradient(a.quick)
        if "tune" not in skip:
            res["tune"] = bench_tune(a.quick, work)
    res["load_average_end"] = os.getloadavg()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=2, default=float))
    if {"sweep", "metrics", "gradient"} <= set(res):
        a.out.with_suffix(".md").write_text(markdown(res))
    if a.out == HERE / "results" / "commands.json":
        targets.update()  # issue 8's targets in results/latest.{json,md}
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
