"""Held-out validation: default against tuned constants on a fresh Monte-Carlo batch.

Both designs are read from scenario files (the base and `tuned.toml`) and sampled
with the same seed, so rollout i of the two sides shares q(0), the arm and the
relative perturbation of the initial estimates (a paired comparison). Each side
runs under every switch of `[validate] switches` with the accurate adaptive
solver on the batch engine (`jaxadapt.engine`); the rows report the success rate (settled: |y| < 0.01 rad from some
saved time to the end, without a fall) with a 95 % Wilson interval, mean and
CVaR of the objective's J, settling-time quantiles and peak torque.

`training_solve` checks the training solve itself: the first training batch at the
default and the tuned constants, with the training integrator and with the accurate
one (docs/tuning.md, "How faithful the training solve is").
"""

import concurrent.futures
import dataclasses
import json
import math
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..assemble import initial_state, make_loop
from ..engine import Joint, reduce_batch
from ..files import atomic_write
from ..integrate import Integrator, save_times
from ..metrics import summary_reducer
from ..scenario import Scenario
from ..sweep.samplers import draw_batch
from .objective import Objective, aggregate, cost_reducer, make_batch, places
from .params import Tunable
from .search import forward_loss

#: rollouts integrated at once by the engine in a validation chunk
LANES = 64


def wilson(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95 % by default)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


@eqx.filter_jit
def _chunk(design, plants, initials, count, ts: tuple, integrator, objective, lanes: int):
    """Summaries and costs of one chunk on the batch engine (both folded in one pass),
    `lanes` rollouts at a time; only its first `count` rollouts are integrated. A
    single-device program of one chunk's shape, whatever the device count, so a
    rollout's numbers cannot depend on it."""
    ts_ = np.asarray(ts)
    loop = make_loop(plants, design)
    state0 = jax.vmap(lambda i: initial_state(loop, i))(initials)
    reducer = Joint((summary_reducer(design, ts_), cost_reducer(design, ts_, objective)))
    s, c = reduce_batch(loop, state0, ts_, integrator, reducer, lanes=lanes, count=count)
    return {
        "status": s.status,
        "settled": s.settled,
        "settling_time": s.settling_time,
        "peak_abs_u": s.peak_abs_u,
        "num_steps": s.num_steps,
        "J": c.cost,
    }


def rollouts(
    scenario: Scenario,
    switch: str,
    realisation: str,
    sampler,
    seed: int,
    size: int,
    t1: float,
    save_dt: float,
    integrator: Integrator,
    objective: Objective,
    chunk: int = 128,
) -> dict:
    """Per-rollout numbers of `size` held-out rollouts of `scenario` (numpy), in
    chunks of `chunk`: each chunk one call of one single-device program (`_chunk`),
    the chunks dealt in turn to a thread per device (`places`, as the gradient's
    blocks, `train.loss_and_grad`). So the rows are bitwise the same on any number of
    devices; one `jax.shard_map` over the devices was not (its J and peak |u|
    differed in the last bits between 1 and 2 devices)."""
    design = dataclasses.replace(scenario.design, switch=switch, realisation=realisation)
    ts = tuple(save_times(t1, save_dt).tolist())
    lanes = LANES if chunk % LANES == 0 else chunk
    starts = range(0, size, chunk)
    devices = places(len(starts))
    # drawn here, full chunks always (one shape), the last one cut below
    samples = [jax.device_get(draw_batch(sampler, scenario, seed, jnp.arange(s, s + chunk))) for s in starts]

    def on_device(d):
        out = {}
        for j in range(d, len(starts), len(devices)):
            count = np.int32(min(chunk, size - starts[j]))
            args = jax.device_put((design, samples[j].plant, samples[j].initial, count), devices[d])
            out[j] = jax.device_get(_chunk(*args, ts, integrator, objective, lanes))
        return out

    with concurrent.futures.ThreadPoolExecutor(len(devices)) as pool:
        parts = {j: part for done in pool.map(on_device, range(len(devices))) for j, part in done.items()}
    return {key: np.concatenate([parts[j][key] for j in range(len(starts))])[:size] for key in parts[0]}


def accurate(vc: dict, limits: Integrator) -> Integrator:
    """The validation's solve (`[validate]` rtol, atol, max_steps) within `limits`' bounds."""
    return Integrator(
        solver="tsit5",
        rtol=vc["rtol"],
        atol=vc["atol"],
        max_steps=vc["max_steps"],
        y_max=limits.y_max,
        state_max=limits.state_max,
    )


def held_out(problem, scenario: Scenario, switch: str, size: int | None = None, seed: int | None = None) -> dict:
    """`rollouts` of `scenario` on `problem`'s held-out batch (`[validate]`; its first
    `size` rollouts if given, another batch of the same distribution with `seed`), with
    the accurate adaptive solver and the scenario's limits."""
    vc = problem.config["validate"]
    integrator = accurate(vc, scenario.integrator)
    return rollouts(
        scenario,
        switch,
        problem.config["integrator"]["realisation"],
        problem.sampler,
        vc["seed"] if seed is None else seed,
        vc["size"] if size is None else size,
        vc["t1"],
        problem.config["objective"]["save_dt"],
        integrator,
        problem.objective,
        vc["chunk"],
    )


def summarise(r: dict, alpha: float) -> dict:
    n = len(r["J"])
    k = int(np.sum(r["settled"]))
    lo, hi = wilson(k, n)
    ts = np.sort(r["settling_time"])
    settled_ts = r["settling_time"][r["settled"]]
    # "inverted_cdf": an order statistic, so unsettled rollouts (inf) give inf, not nan
    q = lambda a, p: float(np.quantile(a, p, method="inverted_cdf")) if len(a) else math.inf  # noqa: E731
    return {
        "n": n,
        "settled": k,
        "success_rate": k / n,
        "success_95": [lo, hi],
        "fallen_rate": float(np.mean(r["status"] != 0)),
        "J_mean": float(np.mean(r["J"])),
        f"J_cvar_{alpha:g}": float(aggregate(jnp.asarray(r["J"]), alpha)),
        "settling_time_p50": q(ts, 0.5),
        "settling_time_p90": q(ts, 0.9),
        "settling_time_p50_of_settled": q(settled_ts, 0.5),
        "settling_time_p90_of_settled": q(settled_ts, 0.9),
        "peak_abs_u_p50": float(np.median(r["peak_abs_u"])),
        "peak_abs_u_p95": q(r["peak_abs_u"], 0.95),
        "peak_abs_u_p50_of_settled": q(r["peak_abs_u"][r["settled"]], 0.5),
        "num_steps_max": int(np.max(r["num_steps"])),
    }


def validate(problem, tuned: Scenario, progress=print) -> dict:
    """Default (the base scenario) against `tuned` on the held-out batch."""
    vc = problem.config["validate"]
    alpha = vc["cvar_alpha"]
    report = {
        "held_out": {k: vc[k] for k in ("size", "seed", "t1", "switches", "rtol", "atol")},
        "batch": problem.config["batch"],
        "cvar_alpha": alpha,
        "rows": {},
        "paired": {},
    }
    for switch in vc["switches"]:
        raw = {}
        for name, sc in (("default", problem.base), ("tuned", tuned)):
            progress(f"validate: {name} constants, {switch} switch, {vc['size']} held-out rollouts ...")
            raw[name] = held_out(problem, sc, switch)
            report["rows"][f"{name}/{switch}"] = summarise(raw[name], alpha)
        d, t = raw["default"]["settled"], raw["tuned"]["settled"]
        report["paired"][switch] = {
            "only_tuned_settles": int(np.sum(t & ~d)),
            "only_default_settles": int(np.sum(d & ~t)),
            "both": int(np.sum(t & d)),
            "neither": int(np.sum(~t & ~d)),
        }
    return report


#: share of the first training batch that may fall in one solve only, at the tuned
#: constants, before `training_solve_warning` warns
DISAGREE_WARN = 0.01


def training_solve(problem, tunables: dict[str, Tunable], progress=print) -> dict:
    """Each of `tunables` (name: constants) on the first training batch (drawn from the
    full distribution) with the training integrator and with the accurate one (tsit5 at
    `[validate]` rtol, atol; the training limits): both losses, and the rollouts that
    fall in one solve only. Forward only (`search.forward_loss`)."""
    vc, cfg = problem.config["validate"], problem.config["batch"]
    training = problem.integrator
    solves = (training, accurate(vc, training))
    batch = make_batch(problem.sampler, problem.base, cfg["seed"], jnp.asarray(problem.batch_indices(0)))
    ts = tuple(problem.ts.tolist())
    rows = {}
    for name, tunable in tunables.items():
        progress(f"validate: the training solve against tsit5, {name} constants, {cfg['size']} rollouts ...")
        params, static = eqx.partition(tunable, problem.spec)
        params = jax.device_get(params)  # on the host: the batch's devices place it (train's lie on one)
        (lt, pt), (la, pa) = (
            jax.device_get(forward_loss(params, static, batch, ts, i, problem.objective)) for i in solves
        )
        ft, fa = pt.status != 0, pa.status != 0
        rows[name] = {
            "loss_training": float(lt),
            "loss_accurate": float(la),
            "loss_relative_error": float((lt - la) / abs(la)),
            "fallen_training": int(np.sum(ft)),
            "fallen_accurate": int(np.sum(fa)),
            "fall_only_in_training": int(np.sum(ft & ~fa)),
            "fall_only_in_accurate": int(np.sum(fa & ~ft)),
            "num_steps_accurate_p50": float(np.median(pa.num_steps)),
        }
    return {
        "n": cfg["size"],
        "seed": cfg["seed"],
        "t1": float(problem.ts[-1]),
        "training": {"solver": training.solver, "dt": training.dt},
        "accurate": {"solver": "tsit5", "rtol": vc["rtol"], "atol": vc["atol"]},
        "rows": rows,
    }


def training_solve_warning(check: dict, name: str = "tuned") -> str | None:
    """A warning when more than `DISAGREE_WARN` of the batch's rollouts fall in one
    solve only at the `name` constants: the design was trained partly on the discretisation."""
    r, n = check["rows"][name], check["n"]
    k = r["fall_only_in_training"] + r["fall_only_in_accurate"]
    if k <= DISAGREE_WARN * n:
        return None
    return (
        f"training solve: at the {name} constants {r['fall_only_in_training']} of {n} rollouts of the first "
        f"training batch fall only in the training solve ({check['training']['solver']}, dt "
        f"{check['training']['dt']:g}) and {r['fall_only_in_accurate']} only in the accurate one (loss "
        f"{100 * r['loss_relative_error']:+.2g} %): the design was trained partly on the discretisation; "
        "a smaller [integrator] dt trains on a more faithful solve (docs/tuning.md)"
    )


def _fmt(x, digits=3):
    if isinstance(x, float) and math.isinf(x):
        return "inf"
    return f"{x:.{digits}g}"


def markdown(report: dict) -> str:
    a = report["cvar_alpha"]
    h = report["held_out"]
    lines = [
        f"Held-out batch: {h['size']} rollouts, seed {h['seed']}, horizon {h['t1']:g} s, tsit5 rtol {h['rtol']:g}.",
        "",
        f"| constants / switch | settled | 95 % interval | fallen | mean J | CVaR{a:g} J | t_s p50 | t_s p90 "
        "| t_s p50 (settled) | peak abs u p50 | peak abs u p95 |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in report["rows"].items():
        lo, hi = r["success_95"]
        lines.append(
            f"| {name} | {r['settled']}/{r['n']} ({100 * r['success_rate']:.1f} %) | [{100 * lo:.1f}, {100 * hi:.1f}] % "
            f"| {100 * r['fallen_rate']:.1f} % | {_fmt(r['J_mean'])} | {_fmt(r[f'J_cvar_{a:g}'])} "
            f"| {_fmt(r['settling_time_p50'])} | {_fmt(r['settling_time_p90'])} | {_fmt(r['settling_time_p50_of_settled'])} "
            f"| {_fmt(r['peak_abs_u_p50'])} | {_fmt(r['peak_abs_u_p95'])} |"
        )
    if "budget" in report:
        lines += ["", _budget_line(report["budget"])]
    lines += ["", "Paired (same rollout index, same draw):", ""]
    for switch, p in report["paired"].items():
        lines.append(
            f"- {switch}: only tuned settles {p['only_tuned_settles']}, only default settles "
            f"{p['only_default_settles']}, both {p['both']}, neither {p['neither']}"
        )
    if "training_solve" in report:
        c = report["training_solve"]
        lines += [
            "",
            f"The training solve ({c['training']['solver']}, dt {c['training']['dt']:g} s) against tsit5 rtol "
            f"{c['accurate']['rtol']:g} on the first training batch ({c['n']} rollouts, seed {c['seed']}, "
            f"{c['t1']:g} s):",
            "",
            "| constants | loss, training solve | loss, accurate | relative error | fallen, training / accurate "
            "| fall only in training | fall only in accurate |",
            "|---|---|---|---|---|---|---|",
        ]
        for name, r in c["rows"].items():
            lines.append(
                f"| {name} | {r['loss_training']:.6g} | {r['loss_accurate']:.6g} | {100 * r['loss_relative_error']:+.2g} % "
                f"| {r['fallen_training']} / {r['fallen_accurate']} | {r['fall_only_in_training']} "
                f"| {r['fall_only_in_accurate']} |"
            )
    return "\n".join(lines) + "\n"


def _budget_line(b: dict) -> str:
    """What the tuning spent (`search.budget_report`, `search.gradient_budget`)."""
    line = (
        f"Tuned by {b['method']}: {b['rollouts']:,} rollout evaluations in {b['steps']} steps, {_fmt(b['seconds'])} s"
    )
    if b["compile_seconds"] is not None:
        line += f" (and {_fmt(b['compile_seconds'])} s to compile)"
    return line + "."


def _json_ready(x):
    """`x` with numpy and jax values as Python ones and non-finite floats (a median
    settling time where half never settle) as None: JSON has no Infinity."""
    if isinstance(x, dict):
        return {k: _json_ready(v) for k, v in x.items()}
    if isinstance(x, np.ndarray | np.generic | jax.Array):
        return _json_ready(np.asarray(x).tolist())
    if isinstance(x, list | tuple):
        return [_json_ready(v) for v in x]
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    return x


def write(report: dict, out) -> None:
    out = Path(out)
    text = json.dumps(_json_ready(report), indent=2, allow_nan=False)
    atomic_write(out / "validation.json", lambda tmp: Path(tmp).write_text(text))
    atomic_write(out / "validation.md", lambda tmp: Path(tmp).write_text(markdown(report)))
