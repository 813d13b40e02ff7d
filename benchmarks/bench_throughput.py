#!/usr/bin/env python
"""Throughput of jaxadapt's forward rollouts and gradients, against honest baselines (issue 5).

The workload: the two-link arm of fig5.toml over 20 s, each rollout with its own
+-30 % perturbation of L1, L2, M1, M2 and q(0) uniform in [-pi/3, pi/3]^2
(`jaxadapt.sweep.samplers.Sampler`, seed 0), the reduced filter realisation
(64 states). Before anything is timed, the baselines and jaxadapt are checked to
agree on final states; accuracy is measured against a tight scipy DOP853
reference of the independent numpy equations (benchmarks/numpy_model.py).

    python benchmarks/bench_throughput.py --quick    # < 2 minutes
    python benchmarks/bench_throughput.py            # the full run (about 15 minutes)

Writes benchmarks/results/latest.json and latest.md (see benchmarks/README.md).
"""

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import targets

HERE = Path(__file__).resolve().parent


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="small sizes and subsets (under two minutes)")
    p.add_argument("--devices", type=int, default=2, help="host devices for the sharded rows (default 2)")
    p.add_argument("--lanes", type=int, default=256, help="rollouts integrated at once per device")
    p.add_argument(
        "--sizes",
        type=lambda s: [int(x) for x in s.split(",")],
        default=None,
        help="batch sizes of the jaxadapt rows (default 1,10,100,1000,10000; quick: 1000)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="writes OUT and OUT with .md (default results/latest.json; with --quick results/latest_quick.json)",
    )
    args = p.parse_args(argv)
    if args.sizes is not None and min(args.sizes) <= 0:
        p.error(f"--sizes: batch sizes must be positive, got {args.sizes}")
    if args.out is None:
        args.out = HERE / "results" / ("latest_quick.json" if args.quick else "latest.json")
    if args.out.is_dir() or any(q.exists() and not q.is_dir() for q in args.out.parents):
        p.error(f"--out: {args.out} must be a file path whose folders are folders")
    return args


# ---------------------------------------------------------------- measurement helpers


def peak_rss_reset():
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def peak_rss_mb():
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def cpu_model():
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def load_average():
    try:
        return [float(x) for x in open("/proc/loadavg").read().split()[:3]]
    except OSError:
        return None


def timed(fn, *args, repeats=1):
    """(compile seconds, best wall seconds, output) of a jitted fn; compile = lower + compile."""
    import jax

    peak_rss_reset()
    t = time.perf_counter()
    compiled = fn.lower(*args).compile()
    t_compile = time.perf_counter() - t
    out = jax.block_until_ready(compiled(*args))  # warm
    walls = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        walls.append(time.perf_counter() - t)
    try:
        mem = compiled.memory_analysis()
        temp_mb = (mem.temp_size_in_bytes + mem.output_size_in_bytes) / 2**20
    except Exception:
        temp_mb = None
    return t_compile, min(walls), out, peak_rss_mb(), temp_mb


def main(argv=None):
    args = parse_args(argv)
    if args.devices > 1:
        flag = f"--xla_force_host_platform_device_count={args.devices}"
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()
    import diffrax
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import jaxlib
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, str(HERE))
    from numpy_model import ArmLoop, rk4_batch, solve_one

    import jaxadapt
    from jaxadapt import Design, Integrator, initial_state, make_loop, simulate
    from jaxadapt.engine import simulate_batch
    from jaxadapt.integrate import SOLVERS
    from jaxadapt.sweep.samplers import Sampler, draw_batch
    from jaxadapt.unroll import batch_last

    quick = args.quick
    T = 20.0
    BOX = float(np.pi / 3)
    SIZES = args.sizes or ([1000] if quick else [1, 10, 100, 1000, 10000])
    N_MAX = max(SIZES)
    RK4_SIZES = [1000] if quick else SIZES  # the fixed-step rows
    N_ACC = 8 if quick else 48  # accuracy subset (tight scipy reference)
    N_SCIPY = 2 if quick else 12  # timed scipy loop
    REPEATS = 1 if quick else 2
    ADAPTIVE = {
        "float64": dict(solver="tsit5", rtol=1e-7, atol=1e-9),
        "float32": dict(solver="tsit5", rtol=1e-5, atol=1e-7),
    }
    FIXED = dict(solver="rk4", dt=0.01)
    t_start = time.perf_counter()
    log = lambda *a: print(f"[{time.perf_counter() - t_start:6.1f}s]", *a, flush=True)  # noqa: E731

    # ---------------------------------------------------------------- the workload
    sc = jaxadapt.load(Path(jaxadapt.__file__).parent / "scenarios" / "fig5.toml")
    fields = {f: getattr(sc.design, f) for f in sc.design.__dataclass_fields__}
    design = Design(**{**fields, "realisation": "reduced"})
    sampler = Sampler(q0_low=jnp.full(2, -BOX), q0_high=jnp.full(2, BOX), perturb=0.3)
    sample = draw_batch(sampler, sc, 0, np.arange(max(N_MAX, 1000)))
    template64 = make_loop(sc.plant, design)
    template_full = make_loop(sc.plant, Design(**{**fields, "realisation": "full"}))
    state0_all = jax.vmap(lambda init: initial_state(template64, init))(sample.initial)
    state0_full = jax.vmap(lambda init: initial_state(template_full, init))(sample.initial)

    def cast(tree, dtype):
        return jax.tree_util.tree_map(lambda x: x.astype(dtype) if eqx.is_inexact_array(x) else x, tree)

    def batch(n, dtype, realisation="reduced"):
        take = lambda x: x[:n]  # noqa: E731
        s0 = state0_all if realisation == "reduced" else state0_full
        return cast(jax.tree_util.tree_map(take, sample.plant), dtype), cast(jax.tree_util.tree_map(take, s0), dtype)

    def plant_axes(tmpl):
        none = jax.tree_util.tree_map(lambda _: None, tmpl)
        return eqx.tree_at(
            lambda lp: lp.plant, none, jax.tree_util.tree_map(lambda _: 0, tmpl.plant), is_leaf=lambda x: x is None
        )

    def flat(state):
        """(N, 64) in ClosedLoopState order: the numpy model's layout. For full filters,
        the filter blocks are replaced by their reduced-size counterparts' positions
        filled with NaN (they are compared on plant, x_hat, B_hat, G_hat and K only)."""
        leaves = [np.asarray(x, np.float64).reshape(x.shape[0], -1) for x in jax.tree_util.tree_leaves(state)]
        if leaves[4].shape[1] != 16:  # full realisation: X (2m n^2) and Y (n^3)
            nan = lambda k: np.full((leaves[0].shape[0], k), np.nan)  # noqa: E731
            leaves = leaves[:4] + [nan(16), leaves[5], nan(16)]
        return np.concatenate(leaves, axis=1)

    arms = np.stack([np.asarray(getattr(sample.plant, k)) for k in ("L1", "L2", "M1", "M2", "g")], axis=1)
    x0_all = flat(state0_all)
    d = design
    npl = ArmLoop(d.A, d.C, d.G0, d.gamma_theta, d.A_m, d.gamma_k, d.sigma0, d.K0, "reduced")
    assert npl.nstates == x0_all.shape[1] == 64

    def error(x, ref, ok):
        """Largest |x - ref| / (1 + |ref|) over the rollouts `ok` and all 64 states."""
        e = np.abs(x - ref) / (1 + np.abs(ref))
        return float(np.nanmax(e[ok])) if np.any(ok) else float("nan")

    results = {"rows": [], "checks": {}, "accuracy": {}, "targets": {}}
    rows = results["rows"]

    # ---------------------------------------------------------------- jaxadapt, fast path
    devices = jax.devices()

    def fast_fn(integrator, dtype, n, lanes, n_devices=1, realisation="reduced"):
        tmpl = cast(template64 if realisation == "reduced" else template_full, dtype)
        axes = plant_axes(tmpl)

        def run(plants, state0):
            loop = eqx.tree_at(lambda lp: lp.plant, tmpl, plants)
            return simulate_batch(loop, state0, T, integrator, loop_axes=axes, lanes=lanes)

        if n_devices > 1:
            from jax.sharding import Mesh, PartitionSpec

            mesh = Mesh(np.array(devices[:n_devices]), ("batch",))
            run = jax.shard_map(
                run, mesh=mesh, in_specs=PartitionSpec("batch"), out_specs=PartitionSpec("batch"), check_vma=False
            )
        return jax.jit(run)

    def plain_fn(integrator, realisation="reduced"):
        ts = jnp.array([0.0, T])
        tmpl = template64 if realisation == "reduced" else template_full

        def run(plants, state0):
            def one(p, s):
                r = simulate(eqx.tree_at(lambda lp: lp.plant, tmpl, p), s, ts, integrator)
                return r.final, r.status, r.num_steps

            return jax.vmap(one)(plants, state0)

        return jax.jit(run)

    def record(method, dtype, integrator, n, t_compile, wall, out_state, status, steps, rss, temp, **extra):
        steps = np.asarray(steps)
        status = np.asarray(status)
        k = min(n, N_ACC)
        row = {
            "method": method,
            "dtype": dtype,
            "solver": integrator.solver,
            "tol_or_dt": integrator.dt if integrator.dt is not None else integrator.rtol,
            "N": n,
            "compile_s": round(t_compile, 3),
            "wall_s": round(wall, 4),
            "us_per_rollout_step": round(wall / max(int(steps.sum()), 1) * 1e6, 4),
            "rollouts_per_s": round(n / wall, 2),
            "mean_steps": round(float(steps.mean()), 1),
            "max_steps": int(steps.max()),
            "diverged": int(np.sum(status == 1)),
            "peak_rss_mb": round(rss, 1),
            "xla_temp_mb": None if temp is None else round(temp, 1),
            "_final_subset": flat(out_state)[:k],
            "_status_subset": status[:k],
            **extra,
        }
        rows.append(row)
        log(
            f"{method:28s} {dtype} {integrator.solver:5s} N={n:6d}: compile {t_compile:6.1f}s wall {wall:8.3f}s "
            f"{row['us_per_rollout_step']:8.3f} us/rollout-step  {row['rollouts_per_s']:10.1f} rollouts/s"
        )
        return row

    def run_fast(integrator, dtype, n, n_devices=1, method=None, realisation="reduced"):
        lanes = min(args.lanes, -(-n // n_devices))
        fn = fast_fn(integrator, dtype, n, lanes, n_devices, realisation)
        plants, s0 = batch(n, dtype, realisation)
        t_c, wall, out, rss, temp = timed(fn, plants, s0, repeats=REPEATS)
        name = method or ("jaxadapt simulate_batch" + (f" x{n_devices} devices" if n_devices > 1 else ""))
        if realisation != "reduced":
            name += f" ({realisation} filters)"
        return record(
            name,
            jnp.dtype(dtype).name,
            integrator,
            n,
            t_c,
            wall,
            out.final,
            out.status,
            out.num_steps,
            rss,
            temp,
            lanes=lanes,
            devices=n_devices,
        )

    def run_plain(integrator, n, batching, realisation="reduced"):
        fn = plain_fn(Integrator(**{**_integrator_kwargs(integrator), "batching": batching}), realisation)
        plants, s0 = batch(n, jnp.float64, realisation)
        t_c, wall, out, rss, temp = timed(fn, plants, s0, repeats=REPEATS)
        name = f"jax.vmap(simulate) {batching}" + (f" ({realisation} filters)" if realisation != "reduced" else "")
        return record(name, "float64", integrator, n, t_c, wall, out[0], out[1], out[2], rss, temp)

    def _integrator_kwargs(i):
        return {k: getattr(i, k) for k in ("solver", "rtol", "atol", "dt", "max_steps", "y_max", "state_max")}

    env = {
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "diffrax": __import__("diffrax").__version__,
        "numpy": np.__version__,
        "scipy": __import__("scipy").__version__,
        "python": platform.python_version(),
        "XLA_FLAGS": os.environ.get("XLA_FLAGS", ""),
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "devices": len(devices),
        "load_average_start": load_average(),
        "quick": quick,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    try:
        env["git"] = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=HERE
        ).stdout.strip()
    except OSError:
        pass
    results["env"] = env
    results["workload"] = {
        "scenario": "fig5.toml",
        "t1": T,
        "perturb": 0.3,
        "q0_box": [-BOX, BOX],
        "seed": 0,
        "realisation": "reduced",
        "states": 64,
        "adaptive": ADAPTIVE,
        "fixed": FIXED,
        "lanes": args.lanes,
    }
    log("env", env)

    # ---------------------------------------------------------------- 1. reference and agreement
    log(f"tight scipy DOP853 reference (rtol 1e-12) on {N_ACC} rollouts")
    ref, ref_status = np.zeros((N_ACC, 64)), np.zeros(N_ACC, int)
    for i in range(N_ACC):
        ref[i], ref_status[i], _ = solve_one(npl, x0_all[i], arms[i], T, 1e-12, 1e-14)
    ok_ref = ref_status == 0
    results["accuracy"]["reference"] = {
        "method": "scipy DOP853 rtol 1e-12 atol 1e-14 (numpy model)",
        "N": N_ACC,
        "diverged": int(np.sum(~ok_ref)),
    }

    # agreement at the same fixed step: numpy batch RK4 vs jaxadapt RK4 over 2 s
    n_chk = 64 if not quick else 16
    plants_c, s0_c = batch(n_chk, jnp.float64)
    short = jax.jit(
        lambda p, s: simulate_batch(
            eqx.tree_at(lambda lp: lp.plant, template64, p),
            s,
            2.0,
            Integrator(**FIXED),
            loop_axes=plant_axes(template64),
        )
    )(plants_c, s0_c)
    X_np, _ = rk4_batch(npl, x0_all[:n_chk], arms[:n_chk], 2.0, FIXED["dt"])
    ok = np.asarray(short.status) == 0
    results["checks"]["rk4_numpy_vs_jaxadapt_2s"] = error(flat(short.final), X_np, ok)
    log("agreement numpy RK4 vs jaxadapt RK4 (2 s, same h):", results["checks"]["rk4_numpy_vs_jaxadapt_2s"])
    assert results["checks"]["rk4_numpy_vs_jaxadapt_2s"] < 1e-9, "numpy and jaxadapt RK4 disagree"

    # ---------------------------------------------------------------- 2. jaxadapt forward
    for dtype_name, dtype in (("float64", jnp.float64), ("float32", jnp.float32)):
        sizes = SIZES if (dtype_name == "float64" or not quick) else [1000]
        for n in sizes:
            run_fast(Integrator(**ADAPTIVE[dtype_name]), dtype, n)
        for n in RK4_SIZES if (dtype_name == "float64" or not quick) else []:
            run_fast(Integrator(**FIXED), dtype, n)
    if len(devices) > 1:
        run_fast(Integrator(**ADAPTIVE["float64"]), jnp.float64, N_MAX, n_devices=len(devices))
        if not quick:
            run_fast(Integrator(**FIXED), jnp.float64, N_MAX, n_devices=len(devices))
    for n in [100] if quick else [1, 10, 100, 1000]:
        for batching in ("vmap",) if quick else ("vmap", "unrolled"):
            run_plain(Integrator(**ADAPTIVE["float64"]), n, batching)
    if not quick:
        run_plain(Integrator(**FIXED), 1000, "vmap")
        run_plain(Integrator(**FIXED), 1000, "unrolled")
        # the full filter realisation (160 states) against the reduced one (64)
        run_fast(Integrator(**ADAPTIVE["float64"]), jnp.float64, 1000, realisation="full")
        run_plain(Integrator(**ADAPTIVE["float64"]), 100, "vmap", realisation="full")

    # accuracy of every row on the subset (the adaptive float64 rows must match the reference)
    for row in rows:
        k = len(row["_status_subset"])
        ok = ok_ref[:k] & (row["_status_subset"] == 0)
        row["final_error_vs_ref"] = error(row["_final_subset"], ref[:k], ok)
        row["status_matches_ref"] = bool(np.all((row["_status_subset"] == 0) == ok_ref[:k]))

    # matched-accuracy fixed step for RK4: the largest h of a halving sequence within 1e-6
    rk4_errors = {}
    plants_a, s0_a = batch(N_ACC, jnp.float64)
    for h in (0.01,) if quick else (0.01, 0.005, 0.0025, 0.00125):
        out = jax.jit(
            lambda p, s: simulate_batch(
                eqx.tree_at(lambda lp: lp.plant, template64, p),
                s,
                T,
                Integrator(solver="rk4", dt=h),
                loop_axes=plant_axes(template64),
            )
        )(plants_a, s0_a)
        rk4_errors[h] = error(flat(out.final), ref, ok_ref & (np.asarray(out.status) == 0))
        if rk4_errors[h] <= 1e-6:
            break
    h_matched = max((h for h, e in rk4_errors.items() if e <= 1e-6), default=None)
    if h_matched is None:  # quick run: RK4's fourth order from the coarsest step
        h_matched = 0.01 * (1e-6 / rk4_errors[0.01]) ** 0.25
    results["accuracy"]["rk4_error_by_h"] = {str(h): e for h, e in rk4_errors.items()}
    results["accuracy"]["rk4_h_matched"] = h_matched
    log("RK4 error vs reference by h:", rk4_errors)

    # ---------------------------------------------------------------- 3. scipy solve_ivp loop
    # the loosest tolerance that is within 1e-6 of the reference: matched accuracy, fair to scipy
    for tol in ((1e-6, 1e-8), (1e-7, 1e-9), (1e-8, 1e-10), (1e-9, 1e-11), (1e-10, 1e-12)):
        xs = [solve_one(npl, x0_all[i], arms[i], T, *tol) for i in range(min(N_ACC, 8 if quick else 16))]
        st = np.array([x[1] for x in xs])
        e = error(np.stack([x[0] for x in xs]), ref[: len(xs)], ok_ref[: len(xs)] & (st == 0))
        scipy_tol = tol
        if e <= 1e-6:
            break
    results["accuracy"]["scipy_matched_tol"] = {"rtol": scipy_tol[0], "atol": scipy_tol[1], "error": e}
    t = time.perf_counter()
    nfev = 0
    for i in range(N_SCIPY):
        nfev += solve_one(npl, x0_all[i], arms[i], T, *scipy_tol)[2]
    scipy_per_rollout = (time.perf_counter() - t) / N_SCIPY
    results["baselines"] = {
        "scipy": {
            "method": "scipy.integrate.solve_ivp DOP853 loop, numpy rhs",
            "rtol": scipy_tol[0],
            "atol": scipy_tol[1],
            "rollouts_timed": N_SCIPY,
            "s_per_rollout": scipy_per_rollout,
            "rhs_evals_per_rollout": nfev / N_SCIPY,
            "error_vs_ref": e,
        }
    }
    log(f"scipy DOP853 loop (rtol {scipy_tol[0]}): {scipy_per_rollout:.3f} s/rollout, error {e:.2e}")

    # ---------------------------------------------------------------- 4. numpy batch RK4
    n_np = 1000
    t_np = 0.5 if quick else 2.0
    t = time.perf_counter()
    _, steps = rk4_batch(npl, x0_all[:n_np], arms[:n_np], t_np, FIXED["dt"])
    wall = time.perf_counter() - t
    np_us = wall / (n_np * steps) * 1e6
    results["baselines"]["numpy_rk4"] = {
        "method": "hand-vectorised numpy RK4 on (N, 64)",
        "N": n_np,
        "h": FIXED["dt"],
        "horizon_timed": t_np,
        "us_per_rollout_step": np_us,
    }
    log(f"numpy batch RK4: {np_us:.3f} us/rollout-step (N={n_np}, h={FIXED['dt']})")

    # ---------------------------------------------------------------- 5. gradient vs forward
    n_g, t_g = (8, 2.0) if quick else (100, 20.0)
    ts_g = jnp.linspace(0.0, t_g, int(t_g / 0.05) + 1)
    plants_g, s0_g = batch(n_g, jnp.float64)

    def batch_loss(gammas, batching, adjoint):
        """mean over the batch of int |y|^2 dt (trapezoid on a 0.05 s grid)."""
        gamma_k, gamma_theta = gammas
        loop = eqx.tree_at(lambda lp: (lp.regulator.gamma, lp.observer.gamma), template64, (gamma_k, gamma_theta))
        integ = Integrator(**ADAPTIVE["float64"], batching=batching)

        def one(p, s):
            r = simulate(
                eqx.tree_at(lambda lp: lp.plant, loop, p),
                s,
                ts_g,
                integ,
                saveat_fn=lambda t, x, a: jnp.sum(x.plant[:2] ** 2),
                adjoint=adjoint,
            )
            return jnp.trapezoid(r.states, ts_g)

        return jnp.mean(jax.vmap(one)(plants_g, s0_g))

    gammas = (jnp.asarray(1.0), jnp.asarray(1.0))
    grads = {}
    reverse, forward_mode = diffrax.RecursiveCheckpointAdjoint(), diffrax.ForwardMode()
    variants = [
        ("reverse (jax.grad), vmap", "vmap", reverse, jax.grad),
        ("forward (jax.jacfwd), vmap", "vmap", forward_mode, jax.jacfwd),
    ]
    if not quick:
        variants += [
            ("reverse (jax.grad), unrolled", "unrolled", reverse, jax.grad),
            ("forward (jax.jacfwd), unrolled", "unrolled", forward_mode, jax.jacfwd),
        ]
    forwards = {}
    for name, batching, adjoint, diff in variants:
        if batching not in forwards:
            fwd = jax.jit(lambda g, b=batching: batch_loss(g, b, reverse))
            forwards[batching] = timed(fwd, gammas, repeats=REPEATS)
        tc_f, w_f, v_f, _, _ = forwards[batching]
        grd = jax.jit(diff(lambda g, b=batching, a=adjoint: batch_loss(g, b, a)))
        tc_g, w_g, v_g, rss_g, _ = timed(grd, gammas, repeats=REPEATS)
        grads[name] = {
            "N": n_g,
            "t1": t_g,
            "forward_s": w_f,
            "gradient_s": w_g,
            "ratio": w_g / w_f,
            "compile_forward_s": tc_f,
            "compile_gradient_s": tc_g,
            "peak_rss_mb": rss_g,
            "loss": float(v_f),
            "grad": [float(x) for x in v_g],
        }
        log(
            f"gradient {name}: forward {w_f:.3f}s gradient {w_g:.3f}s ratio {w_g / w_f:.2f} "
            f"(compile {tc_f:.1f}s / {tc_g:.1f}s)"
        )
    for g in grads.values():  # every way of differentiating gives the same gradient
        np.testing.assert_allclose(g["grad"], grads["reverse (jax.grad), vmap"]["grad"], rtol=1e-6)
    results["gradient"] = grads

    # ---------------------------------------------------------------- 6. arithmetic limit
    lanes = args.lanes
    plants_l, s0_l = batch(lanes, jnp.float64)
    pl = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, -1), plants_l)
    sl = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, -1), s0_l)

    def vf(p, s):
        return eqx.tree_at(lambda lp: lp.plant, template64, p).vector_field(0.0, s, None)

    vf_unrolled = jax.jit(lambda p, s: batch_last(vf, (True, True), lanes)(p, s)).lower(pl, sl).compile()
    vf_plain = jax.jit(jax.vmap(vf)).lower(plants_l, s0_l).compile()
    flops_vf = vf_unrolled.cost_analysis()["flops"] / lanes
    flops_vf_plain = vf_plain.cost_analysis()["flops"] / lanes
    rows_n = 64

    def step_flops(solver, adaptive):
        tab = SOLVERS[solver].tableau
        evals = tab.num_stages - (1 if tab.fsal else 0)
        nnz = sum(int(np.count_nonzero(a)) for a in tab.a_lower) + int(np.count_nonzero(tab.b_sol))
        combos = len(tab.a_lower) + 1
        extra = 0
        if adaptive:
            nnz += int(np.count_nonzero(tab.b_error))
            combos += 1
            extra = 6 * rows_n  # scaled error: |y|, max, *rtol, +atol, /, square-and-sum
        return evals * flops_vf + rows_n * (2 * nnz + combos) + extra

    # sustained rate: long chains of fused multiply-adds on (64, lanes) rows, in a loop
    def fma_rate(n_devices):
        x = jnp.full((n_devices * 64, lanes), 0.5)

        def body(i, x):
            out = []
            for k in range(64):
                v, b, c = x[k], x[(k + 1) % 64], x[(k + 7) % 64]
                for _ in range(16):
                    v = v * b + c
                out.append(v * 0.5)
            return jnp.concatenate([jnp.stack(out[j : j + 8]) for j in range(0, 64, 8)])

        run = lambda x: jax.lax.fori_loop(0, 200, body, x)  # noqa: E731
        if n_devices > 1:
            from jax.sharding import Mesh, PartitionSpec

            mesh = Mesh(np.array(devices[:n_devices]), ("batch",))
            run = jax.shard_map(
                run, mesh=mesh, in_specs=PartitionSpec("batch"), out_specs=PartitionSpec("batch"), check_vma=False
            )
        _, wall, _, _, _ = timed(jax.jit(run), x, repeats=3)
        return n_devices * 200 * 64 * (16 * 2 + 1) * lanes / wall

    rate1 = fma_rate(1)
    rate_all = fma_rate(len(devices)) if len(devices) > 1 else rate1
    results["arithmetic"] = {
        "flops_per_vf_unrolled": flops_vf,
        "flops_per_vf_vmap": flops_vf_plain,
        "transcendentals_per_vf": vf_unrolled.cost_analysis().get("transcendentals", 0) / lanes,
        "flops_per_step": {"tsit5": step_flops("tsit5", True), "rk4": step_flops("rk4", False)},
        "fma_rate_gflops_1_device": rate1 / 1e9,
        "fma_rate_gflops_all_devices": rate_all / 1e9,
    }
    log(
        f"arithmetic: {flops_vf:.0f} flops per vector field (vmap form {flops_vf_plain:.0f}); "
        f"FMA rate {rate1 / 1e9:.1f} GFLOP/s on 1 device, {rate_all / 1e9:.1f} on {len(devices)}"
    )
    for row in rows:
        if row["method"].startswith("jaxadapt simulate_batch"):
            rate = rate_all if row.get("devices", 1) > 1 else rate1
            limit_us = step_flops(row["solver"], row["solver"] != "rk4") / rate * 1e6
            row["limit_us_per_rollout_step"] = round(limit_us, 4)
            row["ratio_to_limit"] = round(row["us_per_rollout_step"] / limit_us, 2)

    # ---------------------------------------------------------------- 7. targets, as ratios
    def find(method, dtype, solver, n):
        return next(
            (
                r
                for r in rows
                if r["method"] == method and r["dtype"] == dtype and r["solver"] == solver and r["N"] == n
            ),
            None,
        )

    head = (
        find(f"jaxadapt simulate_batch x{len(devices)} devices", "float64", "tsit5", N_MAX)
        if len(devices) > 1
        else None
    )
    head1 = find("jaxadapt simulate_batch", "float64", "tsit5", N_MAX)
    head = head or head1
    rk4_fast = find(
        "jaxadapt simulate_batch", "float64", "rk4", max((n for n in RK4_SIZES if n <= 1000), default=min(RK4_SIZES))
    )
    scale = 10000 / N_MAX
    wall_10k = head["wall_s"] * scale
    np_steps = int(np.ceil(T / h_matched))
    numpy_10k_matched = np_us * 1e-6 * np_steps * 10000
    scipy_10k = scipy_per_rollout * 10000
    tg_rev, tg_fwd = grads["reverse (jax.grad), vmap"], grads["forward (jax.jacfwd), vmap"]
    results["targets"] = {
        "headline": {
            "method": head["method"],
            "N": head["N"],
            "wall_s": head["wall_s"],
            "final_error_vs_ref": head["final_error_vs_ref"],
        },
        "wall_10k_float64_matched_s": {
            "value": wall_10k,
            "target": 8.0,
            "met": wall_10k <= 8.0,
            "extrapolated_from_N": head["N"],
        },
        "speedup_vs_scipy_loop": {"value": scipy_10k / wall_10k, "target": 100.0, "met": scipy_10k / wall_10k >= 100},
        "speedup_vs_numpy_rk4_matched": {
            "value": numpy_10k_matched / wall_10k,
            "target": 10.0,
            "met": numpy_10k_matched / wall_10k >= 10,
            "numpy_h": h_matched,
        },
        "speedup_vs_numpy_rk4_same_step": {
            "value": np_us / rk4_fast["us_per_rollout_step"],
            "jaxadapt_rk4_us": rk4_fast["us_per_rollout_step"],
            "numpy_rk4_us": np_us,
        },
        "gradient_over_forward_reverse_mode": {"value": tg_rev["ratio"], "target": 5.0, "met": tg_rev["ratio"] <= 5.0},
        "gradient_over_forward_forward_mode": {"value": tg_fwd["ratio"], "target": 5.0, "met": tg_fwd["ratio"] <= 5.0},
        "compile_s_headline": {"value": head["compile_s"], "target": 30.0, "met": head["compile_s"] < 30.0},
        "ratio_to_arithmetic_limit_rk4": {"value": rk4_fast.get("ratio_to_limit"), "target": 2.0},
        "ratio_to_arithmetic_limit_tsit5": {"value": head.get("ratio_to_limit"), "target": 2.0},
        "matched_accuracy_error": {
            "value": head["final_error_vs_ref"],
            "target": 1e-6,
            "met": head["final_error_vs_ref"] <= 1e-6,
        },
    }
    results["env"]["load_average_end"] = load_average()
    results["env"]["total_s"] = time.perf_counter() - t_start

    # ---------------------------------------------------------------- write
    for row in rows:
        row.pop("_final_subset"), row.pop("_status_subset")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1, default=float))
    table = markdown(results)
    args.out.with_suffix(".md").write_text(table)
    print(table)
    if args.out == HERE / "results" / "latest.json":
        targets.update()  # issue 8's targets, from this run and the commands' latest
    log(f"wrote {args.out} and {args.out.with_suffix('.md')}")
    return 0


def _num(x) -> str:
    return "-" if x is None or x != x else f"{x:.1e}"


def markdown(results) -> str:
    env = results["env"]
    lines = [
        f"# Throughput ({'quick' if env['quick'] else 'full'} run, {env['date']})",
        "",
        f"jax {env['jax']}, jaxlib {env['jaxlib']}, diffrax {env['diffrax']}; {env['cpu']}, {env['cores']} cores, "
        f"{env['devices']} host devices; XLA_FLAGS=`{env['XLA_FLAGS']}`; load average {env['load_average_start']} "
        f"at start, {env['load_average_end']} at end (a shared machine).",
        "",
        "| method | dtype | solver | rtol / h | N | compile s | wall s | us / rollout-step | rollouts/s | mean steps "
        "| peak RSS MB | error vs ref | x limit |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results["rows"]:
        lines.append(
            f"| {r['method']} | {r['dtype']} | {r['solver']} | {r['tol_or_dt']:g} | {r['N']} | {r['compile_s']:.1f} "
            f"| {r['wall_s']:.3f} | {r['us_per_rollout_step']:.3f} | {r['rollouts_per_s']:.0f} | {r['mean_steps']:.0f} "
            f"| {r['peak_rss_mb']:.0f} | {_num(r['final_error_vs_ref'])} | {r.get('ratio_to_limit', '')} |"
        )
    b = results["baselines"]
    lines += [
        "",
        f"scipy `solve_ivp` DOP853 loop (rtol {b['scipy']['rtol']:g}, error {b['scipy']['error_vs_ref']:.1e}): "
        f"{b['scipy']['s_per_rollout']:.3f} s per rollout ({b['scipy']['rhs_evals_per_rollout']:.0f} rhs evaluations).",
        f"numpy batch RK4 (N = {b['numpy_rk4']['N']}, h = {b['numpy_rk4']['h']}): "
        f"{b['numpy_rk4']['us_per_rollout_step']:.3f} us per rollout-step.",
        "",
        "| gradient of the batch loss | N | t1 | forward s | gradient s | ratio | compile fwd / grad s |",
        "|---|---|---|---|---|---|---|",
    ]
    for k, g in results["gradient"].items():
        lines.append(
            f"| {k} | {g['N']} | {g['t1']} | {g['forward_s']:.3f} | {g['gradient_s']:.3f} "
            f"| {g['ratio']:.2f} | {g['compile_forward_s']:.1f} / {g['compile_gradient_s']:.1f} |"
        )
    lines += ["", "| target | value | target | met |", "|---|---|---|---|"]
    for k, t in results["targets"].items():
        if k == "headline":
            continue
        v = t.get("value")
        lines.append(
            f"| {k} | {v:.3g} | {t.get('target', '')} | {t.get('met', '')} |" if v is not None else f"| {k} | - | | |"
        )
    a = results["arithmetic"]
    lines += [
        "",
        f"Arithmetic: {a['flops_per_vf_unrolled']:.0f} flops per vector-field evaluation in the unrolled form "
        f"({a['flops_per_vf_vmap']:.0f} in the vmapped form), {a['transcendentals_per_vf']:.0f} transcendentals; "
        f"per step {a['flops_per_step']['tsit5']:.0f} (Tsit5) and {a['flops_per_step']['rk4']:.0f} (RK4); "
        f"sustained FMA rate {a['fma_rate_gflops_1_device']:.1f} GFLOP/s (1 device), "
        f"{a['fma_rate_gflops_all_devices']:.1f} GFLOP/s (all devices).",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
