#!/usr/bin/env python
"""Cost against the plant's size: the batch engine on the two-link arm (n = 4, m = 2)
and the three-link arm (n = 6, m = 3), each with the reduced and the full filter
realisation (issue 10).

Each configuration runs in a fresh process (a cold compile, no persistent cache)
through the sweep's own runner (`jaxadapt.sweep.runner.Runner`, the path of
`jaxadapt sweep`), on every core: N rollouts, each arm's lengths and masses +-30 %,
q(0) uniform in [-0.2, 0.2] per joint, T seconds, rtol 1e-8. The first chunk pays
for the compilation; a second chunk of N other samples runs on the compiled
program. compile = first - second x (steps of the first / steps of the second);
rollout-step = second's wall / its accepted steps (summed over rollouts).

    python benchmarks/bench_plants.py              # N = 128, T = 10 (about 20 minutes on 2 cores)
    python benchmarks/bench_plants.py --n 128 --t1 5

Writes benchmarks/results/plants.json and plants.md.
"""

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
CONFIGS = [
    ("two_link_arm", "fig5.toml", "reduced"),
    ("two_link_arm", "fig5.toml", "full"),
    ("three_link_arm", "three_link.toml", "reduced"),
    ("three_link_arm", "three_link.toml", "full"),
]


def one(scenario: str, realisation: str, n: int, t1: float, lanes: int | None = None) -> dict:
    """Runs in the child process."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from jaxadapt.sweep.runner import Runner
    from jaxadapt.sweep.spec import from_spec_dict

    base = ROOT / "jaxadapt" / "scenarios" / scenario
    spec = from_spec_dict(
        {
            "sweep": {"base": str(base), "n": 2 * n, "seed": 0, "chunk": n, **({"lanes": lanes} if lanes else {})},
            "sample": {"q0": "uniform", "q0_low": [-0.2] * 3, "q0_high": [0.2] * 3, "percent": 30}
            if "three" in scenario
            else {"q0": "uniform", "q0_low": [-0.2] * 2, "q0_high": [0.2] * 2, "percent": 30},
            "scenario": {"simulation": {"t1": t1, "realisation": realisation}},
        }
    )
    case = spec.cases[0]
    runner = Runner(spec)
    walls, steps, settled = [], [], []
    for k in range(2):
        t0 = time.perf_counter()
        rows = runner.chunk(case, "adaptive", np.arange(k * n, (k + 1) * n))
        walls.append(time.perf_counter() - t0)
        steps.append(int(np.sum(rows["num_steps"])))
        settled.append(int(np.sum(rows["settled"])))
    sc = case.scenario
    from jaxadapt.assemble import initial_state, make_loop

    state = initial_state(make_loop(sc.plant, sc.design), sc.initial)
    return {
        "plant": sc.plant.kind,
        "n": int(sc.design.A.shape[0]),
        "m": int(sc.design.C.shape[0]),
        "realisation": realisation,
        "states": int(sum(x.size for x in jax.tree_util.tree_leaves(state))),
        "rollouts": n,
        "t1": t1,
        "devices": len(jax.devices()),
        "lanes": spec.lanes,
        "first_s": walls[0],
        "second_s": walls[1],
        "steps": steps,
        "compile_s": walls[0] - walls[1] * steps[0] / steps[1],
        "rollout_step_us": 1e6 * walls[1] / steps[1] * len(jax.devices()),
        "settled": settled,
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=128)
    p.add_argument("--t1", type=float, default=10.0)
    p.add_argument("--lanes", type=int, default=None, help="rollouts at once per device (default: the sweep's)")
    p.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, default=HERE / "results" / "plants.json")
    a = p.parse_args(argv)
    if a.child:
        print(json.dumps(one(*a.child, a.n, a.t1, a.lanes)))
        return
    cores = os.cpu_count() or 1
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={cores}", "JAX_ENABLE_X64": "1"}
    rows = []
    for plant, scenario, realisation in CONFIGS:
        print(f"{plant} {realisation} ...", file=sys.stderr, flush=True)
        lanes = ["--lanes", str(a.lanes)] if a.lanes else []
        out = subprocess.run(
            [sys.executable, __file__, "--n", str(a.n), "--t1", str(a.t1), *lanes, "--child", scenario, realisation],
            env=env,
            capture_output=True,
            text=True,
        )
        if out.returncode:
            sys.exit(f"bench_plants.py: {plant} {realisation} failed (exit {out.returncode}):\n{out.stderr[-2000:]}")
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        r = rows[-1]
        print(f"  compile {r['compile_s']:.1f} s, {r['rollout_step_us']:.1f} us per rollout-step", file=sys.stderr)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps({"cores": cores, "rows": rows}, indent=2) + "\n")
    lines = [
        f"# Cost against the plant's size (batch engine, {cores} cores, {a.n} rollouts of {a.t1:g} s per chunk)",
        "",
        "Produced by `python benchmarks/bench_plants.py`; compile is cold (fresh process, no cache).",
        "",
        "| plant | n, m | realisation | states | compile s | us per rollout-step (one core) | settled (2 chunks) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['plant']} | {r['n']}, {r['m']} | {r['realisation']} | {r['states']} | {r['compile_s']:.1f} | "
            f"{r['rollout_step_us']:.1f} | {sum(r['settled'])}/{2 * r['rollouts']} |"
        )
    a.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
