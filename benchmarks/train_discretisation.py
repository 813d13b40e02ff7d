"""How faithful is the training solve? The tuning loss on fixed RK4 steps against the
same loss on a tight adaptive solve of the same rollouts (docs/tuning.md, "How
faithful the training solve is").

For each design (the tune file's defaults, and the trained constants of each
`jaxadapt tune` output folder given) and each training batch, the batch loss and
every rollout's parts (`jaxadapt.tune.objective.batch_loss`, forward only) are
computed with the file's training integrator, RK4 at a half and a quarter of its
step, Tsit5 at rtol 1e-6 (the training solve before issue 8) and a reference,
Tsit5 at rtol 1e-10, atol 1e-12. Per solve: the loss and its error, the rollouts
that fall where the reference does not (spurious) and the reverse (missed), the
cost error of the rollouts that neither stops, and the steps taken. With
`--gradients`, also the training gradient at the defaults (`loss_and_grad`) with RK4
at the step, a half and a quarter of it: their norms and cosines (adaptive steps
have no reverse mode here, so the finest RK4 is the reference).

    python benchmarks/train_discretisation.py [--tune sweeps/tune.toml] [--run DIR [--run DIR ...]] [--batches 0 1] [--gradients]

writes benchmarks/results/train_discretisation.{json,md} (`--out PATH`: PATH.json and PATH.md).
"""

import argparse
import dataclasses
import datetime
import json
import os
import time
from pathlib import Path

# one host device per core, as `jaxadapt tune` makes (before jax starts)
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={os.cpu_count() or 1}"
    )

import equinox as eqx  # noqa: E402
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from bench_throughput import cpu_model  # noqa: E402

from jaxadapt.errors import CheckpointError  # noqa: E402
from jaxadapt.integrate import Integrator  # noqa: E402
from jaxadapt.tune.config import load_problem  # noqa: E402
from jaxadapt.tune.objective import batch_loss, make_batch  # noqa: E402
from jaxadapt.tune.train import CHECKPOINT, _load_checkpoint, _read_checkpoint, loss_and_grad, optimizer_for  # noqa: E402

RESULTS = Path(__file__).parent / "results"


def solves(training: Integrator) -> dict[str, Integrator]:
    adaptive = lambda rtol, atol: Integrator(  # noqa: E731
        solver="tsit5", rtol=rtol, atol=atol, state_max=training.state_max, y_max=training.y_max
    )
    dt = training.dt
    return {
        "reference": adaptive(1e-10, 1e-12),
        f"{training.solver} dt={dt:g} (training)": training,
        f"{training.solver} dt={dt / 2:g}": dataclasses.replace(training, dt=dt / 2),
        f"{training.solver} dt={dt / 4:g}": dataclasses.replace(training, dt=dt / 4),
        "tsit5 rtol=1e-6 (before issue 8)": adaptive(1e-6, 1e-8),
    }


def trained_params(problem, run: Path):
    """The trained leaves of a `jaxadapt tune` output folder's checkpoint, read as
    `--resume` reads them; a checkpoint of an older text of the same file is accepted
    when its leaves have this problem's shapes."""
    params, _ = eqx.partition(problem.tunable, problem.spec)
    try:
        data = _read_checkpoint(run / CHECKPOINT)
    except Exception as e:  # missing, truncated, damaged
        raise SystemExit(f"{run}: no readable {CHECKPOINT} ({e})") from None
    if str(data["fingerprint"]) != problem.fingerprint:  # e.g. the file's comments edited since
        print(f"{run}: trained on another version of {problem.path.name}; its leaves are read by shape")
        data["fingerprint"] = np.array(problem.fingerprint)
    opt_state = optimizer_for(problem)[0].init(params)
    try:
        iteration, trained, _, _ = _load_checkpoint(run / CHECKPOINT, data, problem, params, opt_state)
    except CheckpointError as e:
        raise SystemExit(str(e)) from None
    shapes = lambda tree: [jnp.shape(x) for x in jax.tree_util.tree_leaves(tree)]  # noqa: E731
    if shapes(trained) != shapes(params):
        raise SystemExit(f"{run}: its checkpoint trains other leaves than {problem.path.name}")
    return trained, iteration


def compare(parts, ref) -> dict:
    fell, ref_fell = np.asarray(parts.status) != 0, np.asarray(ref.status) != 0
    both = ~fell & ~ref_fell
    err = np.abs(np.asarray(parts.cost) - np.asarray(ref.cost))[both]
    steps = np.asarray(parts.num_steps)
    return {
        "fallen": float(np.mean(fell)),
        "spurious_falls": int(np.sum(fell & ~ref_fell)),
        "missed_falls": int(np.sum(~fell & ref_fell)),
        "cost_error_median": float(np.median(err)),
        "cost_error_max": float(np.max(err)),
        "steps_median": float(np.median(steps)),
        "steps_max": int(np.max(steps)),
    }


def gradients(problem, params, static, batch, ts, b) -> dict:
    """The training gradient at the training step, a half and a quarter of it."""
    dt = problem.integrator.dt
    steps = [dt, dt / 2, dt / 4]
    vs = []
    for h in steps:
        integ = dataclasses.replace(problem.integrator, dt=h)
        _, _, g = loss_and_grad(params, static, batch, ts, integ, problem.objective)
        vs.append(np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(g)]))
    cos = lambda i, j: float(vs[i] @ vs[j] / np.linalg.norm(vs[i]) / np.linalg.norm(vs[j]))  # noqa: E731
    return {
        "batch": b,
        "dt": steps,
        "norm": [float(np.linalg.norm(v)) for v in vs],
        "cosine": {"0-2": cos(0, 2), "1-2": cos(1, 2), "0-1": cos(0, 1)},
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tune", default=str(Path(__file__).resolve().parents[1] / "sweeps" / "tune.toml"))
    ap.add_argument("--run", type=Path, action="append", default=[], help="a `jaxadapt tune` output folder")
    ap.add_argument("--batches", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--gradients", action="store_true", help="also the gradient at the defaults, per step size")
    ap.add_argument("--out", type=Path, default=RESULTS / "train_discretisation", help="writes OUT.json and OUT.md")
    args = ap.parse_args()
    problem = load_problem(args.tune)
    params, static = eqx.partition(problem.tunable, problem.spec)
    designs = {"defaults": params}
    for run in args.run:
        trained, it = trained_params(problem, run)
        designs[f"trained ({run.name}, {it} iterations)"] = trained
    ts = tuple(problem.ts.tolist())
    integrators = solves(problem.integrator)
    loss_fn = eqx.filter_jit(batch_loss)
    rows, grads = [], []
    for b in args.batches:
        batch = make_batch(
            problem.sampler_at(b), problem.base, problem.config["batch"]["seed"], jnp.asarray(problem.batch_indices(b))
        )
        for design, p in designs.items():
            tunable = eqx.combine(p, static)
            out = {}
            for name, integ in integrators.items():
                t0 = time.perf_counter()
                loss, parts = loss_fn(tunable, batch, ts, integ, problem.objective)
                out[name] = (float(loss), jax.device_get(parts), time.perf_counter() - t0)
            ref_loss, ref, _ = out["reference"]
            for name, (loss, parts, seconds) in out.items():
                row = {"batch": b, "design": design, "solve": name, "loss": loss}
                row["loss_rel_error"] = (loss - ref_loss) / ref_loss
                row.update(compare(parts, ref), seconds=seconds)
                rows.append(row)
                print(json.dumps(row), flush=True)
        if args.gradients:
            grads.append(gradients(problem, params, static, batch, ts, b))
            print(json.dumps(grads[-1]), flush=True)
    meta = {
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "machine": f"{cpu_model()}, {os.cpu_count()} cores",
        "jax": jax.__version__,
        "tune_file": args.tune,
        "batch_size": problem.config["batch"]["size"],
        "t1": float(ts[-1]),
        "note": "seconds include compilation for the first batch of each solve",
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(
        json.dumps({"meta": meta, "rows": rows, "gradients": grads}, indent=1) + "\n"
    )
    lines = [
        "# How faithful the training solve is (benchmarks/train_discretisation.py)",
        "",
        f"{meta['date']}, {meta['machine']}, jax {meta['jax']}; `{args.tune}`, batches of "
        f"{meta['batch_size']} rollouts of {meta['t1']:g} s. Reference: Tsit5 at rtol 1e-10, atol 1e-12. "
        "Spurious: falls the reference does not have; missed: the reverse. Cost error: |J - J_ref| "
        "over the rollouts that neither solve stops.",
        "",
        "| batch | design | solve | loss | vs reference | fallen | spurious | missed "
        "| cost error median / max | steps median / max |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['batch']} | {r['design']} | {r['solve']} | {r['loss']:.6f} | {r['loss_rel_error']:+.1e} "
            f"| {100 * r['fallen']:.1f} % | {r['spurious_falls']} | {r['missed_falls']} "
            f"| {r['cost_error_median']:.1e} / {r['cost_error_max']:.1e} | {r['steps_median']:.0f} / {r['steps_max']} |"
        )
    if grads:
        h = [f"h = {dt:g}" for dt in grads[0]["dt"]]
        lines += [
            "",
            f"The training gradient at the defaults ({problem.integrator.solver}, checkpointed reverse mode): "
            "norms, and cosines with the finest step's gradient and between the two coarser.",
            "",
            f"| batch | norm, {', '.join(h)} | cos({h[0]}, {h[2]}) | cos({h[1]}, {h[2]}) | cos({h[0]}, {h[1]}) |",
            "|---|---|---|---|---|",
        ]
        for g in grads:
            c = g["cosine"]
            lines.append(
                f"| {g['batch']} | {', '.join(f'{x:.3f}' for x in g['norm'])} | {c['0-2']:.3f} | {c['1-2']:.3f} "
                f"| {c['0-1']:.3f} |"
            )
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
