#!/usr/bin/env python
"""Is the tuning gradient a signal or noise? (issue 11)

At the default constants of `sweeps/tune.toml`, the training loss's gradient is
computed on several independent batches (the tune file's sampler, disjoint
indices) for each training horizon T. If the gradient were a usable descent
direction, batches would agree: the cosine between two batches' gradients would be
well above 0 and the batch-mean gradient would be long compared with the spread.
Through an unstable closed loop the sensitivities grow with T (a fall is a
divergence), and past some horizon single rollouts dominate the batch gradient.

    nice -n 5 python benchmarks/grad_consistency.py --out benchmarks/results/grad_consistency.json

Prints and writes, per horizon: the mean pairwise cosine, the norm of the mean
gradient against the mean norm (1 for identical gradients, about 1/sqrt(k) for
k independent ones), the gradient norms and the fallen fractions.
"""

import argparse
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import equinox as eqx  # noqa: E402
import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--file", default=str(REPO / "sweeps" / "tune.toml"))
    p.add_argument("--horizons", nargs="+", type=float, default=[1.0, 2.0, 5.0, 10.0])
    p.add_argument("--batches", type=int, default=4)
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    if a.batches < 2 or a.size <= 0:
        p.error(f"--batches must be at least 2 (a cosine needs two), --size positive; got {a.batches}, {a.size}")
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)

    from jaxadapt.cache import enable_cache
    from jaxadapt.scenario import read_toml
    from jaxadapt.tune.config import from_dict
    from jaxadapt.tune.objective import make_batch
    from jaxadapt.tune.train import loss_and_grad

    enable_cache()
    raw, _ = read_toml(a.file)
    rows = []
    for T in a.horizons:
        raw["objective"]["t1"] = T
        raw["batch"]["size"] = a.size
        problem = from_dict(raw, Path(a.file).parent)
        params, static = eqx.partition(problem.tunable, problem.spec)
        ts = tuple(problem.ts.tolist())
        grads, fallen = [], []
        t0 = time.perf_counter()
        for b in range(a.batches):
            idx = np.arange(b * a.size, (b + 1) * a.size)
            batch = make_batch(problem.sampler, problem.base, problem.config["batch"]["seed"], idx)
            _, parts, g = loss_and_grad(params, static, batch, ts, problem.integrator, problem.objective)
            grads.append(np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(g)]))
            fallen.append(float(np.mean(np.asarray(parts.status) != 0)))
        G = np.stack(grads)
        norms = np.linalg.norm(G, axis=1)
        U = G / norms[:, None]
        k = len(G)
        cos = [float(U[i] @ U[j]) for i in range(k) for j in range(i + 1, k)]
        row = {
            "t1": T,
            "batches": k,
            "size": a.size,
            "mean_cosine": float(np.mean(cos)),
            "cosines": cos,
            "mean_gradient_over_mean_norm": float(np.linalg.norm(G.mean(0)) / norms.mean()),
            "independent_level": 1 / np.sqrt(k),
            "norms": norms.tolist(),
            "fallen": fallen,
            "seconds": time.perf_counter() - t0,
        }
        rows.append(row)
        print(
            f"T = {T:4.1f} s: mean cosine {row['mean_cosine']:+.3f}, |mean g| / mean |g| "
            f"{row['mean_gradient_over_mean_norm']:.3f} (independent: {1 / np.sqrt(k):.3f}), norms "
            f"{', '.join(f'{x:.3g}' for x in norms)}, fallen {', '.join(f'{x:.2f}' for x in fallen)}",
            flush=True,
        )
    if a.out:
        Path(a.out).write_text(json.dumps({"file": a.file, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
