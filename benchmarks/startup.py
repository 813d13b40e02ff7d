"""Start-up time of `jaxadapt simulate` (issue 8, item 5): first and second run.

    python benchmarks/startup.py [SCENARIO] [--repeats N] [--out PATH] [--no-plain]

Runs the command twice in fresh subprocesses that share a fresh, empty compilation
cache directory (`JAXADAPT_CACHE_DIR`): the first run compiles and fills the cache,
the second (same shapes) should only load from it. Two kinds of run:

* plain: `python -m jaxadapt.cli simulate SCENARIO --out X.npz`, timed from outside
  (the honest wall time a user sees, interpreter start included);
* instrumented: the same `jaxadapt.cli.main` in a child process that times its phases,
  with its own fresh cache directory:
  import (python + jax + jaxadapt), load (`jaxadapt.scenario.load`: parsing, validation,
  design computations), solve (`jaxadapt.run.run`: tracing, lowering, compiling or
  loading from the cache, running, copying back), write (`save_npz`), rest (argument
  parsing, output checks, printing). Inside load and solve, JAX's own monitoring events
  split off tracing (`jaxpr_trace`), lowering to MLIR (`lower`), XLA compilation
  (`compile`, which on a cache hit is the cache retrieval) and the number of programs
  compiled or loaded (`programs`).

Every time is given as wall seconds and, in parentheses, CPU seconds (user + system,
all threads): on a machine shared with other jobs the CPU time is the steadier number.
Prints the table and writes benchmarks/results/startup.json. With `--repeats N` each
pair (fresh cache, first, second) is repeated N times and the best of each is kept
(the machine may be shared). Set JAXADAPT_CACHE=0 in the environment to see the runs
without the cache.
"""

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import targets

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
DEFAULT_SCENARIO = ROOT / "jaxadapt" / "scenarios" / "fig5.toml"

PHASES = ("import", "load", "solve", "write", "rest")
EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "jaxpr_trace",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
    "/jax/core/compile/backend_compile_duration": "compile",
}


def child(scenario: str, out: str) -> None:
    """Run `jaxadapt simulate` in this process, timing its phases (the last stdout line is JSON)."""
    t_start, c_start = time.perf_counter(), time.process_time()
    import jax
    import jax.monitoring

    import jaxadapt.cli as cli
    import jaxadapt.run as run_mod
    import jaxadapt.scenario as scenario_mod

    t_imported, c_imported = time.perf_counter(), time.process_time()
    current = ["rest"]
    events = {phase: {name: 0.0 for name in EVENTS.values()} | {"programs": 0} for phase in PHASES}
    cache_hits = {"hits": 0, "misses": 0}

    def on_duration(event, duration, **kwargs):
        name = EVENTS.get(event)
        if name is not None:
            events[current[0]][name] += duration
            if name == "compile":
                events[current[0]]["programs"] += 1

    def on_event(event, **kwargs):
        if event == "/jax/compilation_cache/cache_hits":
            cache_hits["hits"] += 1
        elif event == "/jax/compilation_cache/cache_misses":
            cache_hits["misses"] += 1

    jax.monitoring.register_event_duration_secs_listener(on_duration)
    jax.monitoring.register_event_listener(on_event)
    wall = dict.fromkeys(PHASES, 0.0)
    cpu = dict.fromkeys(PHASES, 0.0)

    def timed(phase, fn):
        def wrapper(*args, **kwargs):
            previous, current[0] = current[0], phase
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                wall[phase] += time.perf_counter() - t0
                cpu[phase] += time.process_time() - c0
                current[0] = previous

        return wrapper

    scenario_mod.load = timed("load", scenario_mod.load)
    run_mod.run = timed("solve", run_mod.run)
    run_mod.save_npz = timed("write", run_mod.save_npz)
    t0, c0 = time.perf_counter(), time.process_time()
    code = cli.main(["simulate", scenario, "--out", out])
    t_end, c_end = time.perf_counter(), time.process_time()
    wall["import"], cpu["import"] = t_imported - t_start, c_imported - c_start
    wall["rest"] = (t_end - t0) - wall["load"] - wall["solve"] - wall["write"]
    cpu["rest"] = (c_end - c0) - cpu["load"] - cpu["solve"] - cpu["write"]
    print(
        json.dumps(
            {
                "code": code,
                "total": t_end - t_start,
                "total_cpu": c_end - c_start,
                "wall": wall,
                "cpu": cpu,
                "events": events,
                "cache": cache_hits,
                "jax": jax.__version__,
            }
        )
    )


def _run(cmd, env, root=ROOT):
    """(wall seconds, CPU seconds of the child: user + system, all threads, process)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, cwd=root, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode not in (0, 3):
        sys.exit(f"{' '.join(map(str, cmd))} failed ({p.returncode}):\n{p.stdout}\n{p.stderr}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), p


def _cache_size(path: Path) -> tuple[int, int]:
    files = [f for f in path.rglob("*") if f.is_file()]
    return len(files), sum(f.stat().st_size for f in files)


def measure(scenario: Path, plain: bool, root: Path = ROOT) -> dict:
    out = {}
    with tempfile.TemporaryDirectory(prefix="jaxadapt-startup-") as tmp:
        tmp = Path(tmp)
        env = dict(os.environ)
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        if root != ROOT:  # another checkout's jaxadapt (e.g. an older commit, for a before/after)
            env["PYTHONPATH"] = os.pathsep.join([str(root), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        if plain:
            env["JAXADAPT_CACHE_DIR"] = str(tmp / "cache-plain")
            cmd = [sys.executable, "-m", "jaxadapt.cli", "simulate", str(scenario), "--out", str(tmp / "x.npz")]
            out["plain"] = {}
            for k in ("first", "second"):
                out["plain"][k], out["plain"][k + "_cpu"], _ = _run(cmd, env, root)
            out["plain"]["cache_files"], out["plain"]["cache_bytes"] = _cache_size(tmp / "cache-plain")
        env["JAXADAPT_CACHE_DIR"] = str(tmp / "cache-instrumented")
        cmd = [sys.executable, __file__, "--child", str(scenario), str(tmp / "y.npz")]
        for k in ("first", "second"):
            wall, cpu, p = _run(cmd, env, root)
            out[k] = json.loads(p.stdout.strip().splitlines()[-1])
            if out[k]["code"] not in (0, 3):  # 3: ran, and the run diverged (timed all the same)
                sys.exit(f"jaxadapt simulate {scenario} failed (exit {out[k]['code']}):\n{p.stderr[-2000:]}")
            out[k]["outside_wall"], out[k]["outside_cpu"] = wall, cpu
        out["cache_files"], out["cache_bytes"] = _cache_size(tmp / "cache-instrumented")
    return out


def _best(runs: list[dict]) -> dict:
    """Per kind of run (first, second), the repeat with the smallest total."""
    best = {k: min((r[k] for r in runs), key=lambda x: x["total"]) for k in ("first", "second")}
    if "plain" in runs[0]:
        best["plain"] = {k: min(r["plain"][k] for r in runs) for k in ("first", "second", "first_cpu", "second_cpu")}
        best["plain"]["cache_bytes"] = runs[-1]["plain"]["cache_bytes"]
    best["cache_files"], best["cache_bytes"] = runs[-1]["cache_files"], runs[-1]["cache_bytes"]
    return best


def table(best: dict) -> str:
    f, s = best["first"], best["second"]
    lines = [
        "| phase | first run: wall (CPU) s | second run: wall (CPU) s | programs compiled or loaded (first, second) |",
        "|---|---|---|---|",
    ]
    for phase in PHASES:
        progs = f"{f['events'][phase]['programs']}, {s['events'][phase]['programs']}"
        lines.append(
            f"| {phase} | {f['wall'][phase]:.2f} ({f['cpu'][phase]:.2f}) | "
            f"{s['wall'][phase]:.2f} ({s['cpu'][phase]:.2f}) | {progs} |"
        )
        if phase in ("load", "solve"):
            for name in EVENTS.values():
                lines.append(
                    f"| &nbsp;&nbsp;{phase}: {name} | {f['events'][phase][name]:.2f} | "
                    f"{s['events'][phase][name]:.2f} | |"
                )
    lines.append(
        f"| **in-process total (after interpreter start)** | **{f['total']:.2f}** ({f['total_cpu']:.2f}) | "
        f"**{s['total']:.2f}** ({s['total_cpu']:.2f}) | |"
    )
    lines.append(
        f"| the same process, timed from outside | {f['outside_wall']:.2f} ({f['outside_cpu']:.2f}) | "
        f"{s['outside_wall']:.2f} ({s['outside_cpu']:.2f}) | |"
    )
    if "plain" in best:
        p = best["plain"]
        lines.append(
            f"| **`python -m jaxadapt.cli simulate`, from outside** | **{p['first']:.2f}** "
            f"({p['first_cpu']:.2f}) | **{p['second']:.2f}** ({p['second_cpu']:.2f}) | |"
        )
    lines.append(
        f"\ncache: {best['cache_files']} files, {best['cache_bytes'] / 1e6:.2f} MB; "
        f"second run cache hits {best['second']['cache']['hits']}, misses {best['second']['cache']['misses']}"
    )
    return "\n".join(lines)


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        child(sys.argv[2], sys.argv[3])
        return 0
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scenario", nargs="?", type=Path, default=DEFAULT_SCENARIO)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--out", type=Path, default=HERE / "results" / "startup.json")
    p.add_argument("--no-plain", action="store_true", help="skip the plain (uninstrumented) pair of runs")
    p.add_argument(
        "--root", type=Path, default=ROOT, help="the checkout whose jaxadapt is measured (default: this one)"
    )
    args = p.parse_args()
    if args.repeats <= 0:
        p.error(f"--repeats: must be positive, got {args.repeats}")
    runs = [measure(args.scenario.resolve(), not args.no_plain, args.root.resolve()) for _ in range(args.repeats)]
    best = _best(runs)
    text = table(best)
    print(text)
    result = {
        "scenario": str(args.scenario),
        "root": str(args.root),
        "best": best,
        "runs": runs,
        "table_md": text,
        "env": {
            "python": platform.python_version(),
            "machine": platform.machine(),
            "cpus": os.cpu_count(),
            "load_average": os.getloadavg(),
            "JAXADAPT_CACHE": os.environ.get("JAXADAPT_CACHE"),
            "time": time.strftime("%Y-%m-%d %H:%M:%S"),
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    md = args.out.with_suffix(".md")
    e = result["env"]
    md.write_text(
        f"# Start-up of `jaxadapt simulate {args.scenario.name}` ({e['time']})\n\n"
        f"{e['cpus']} CPUs, load average {tuple(round(x, 2) for x in e['load_average'])}; "
        f"the best of {args.repeats} pair(s) of runs, each pair on a fresh cache\n\n{text}\n"
    )
    if args.out == HERE / "results" / "startup.json":
        targets.update()  # issue 8's targets in results/latest.{json,md}
    print(f"wrote {args.out} and {md}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
