"""One tuning gradient's blocks on threads of the first device's program (the
default, `jaxadapt.tune.objective.places`) against a program per device (the
layout before 2026-12-22): six gradients of `sweeps/tune.toml`'s batch of 512.

    XLA_FLAGS=--xla_force_host_platform_device_count=2 python benchmarks/tune_threads.py threads
    XLA_FLAGS=--xla_force_host_platform_device_count=2 python benchmarks/tune_threads.py devices

Run the two alternately (the machine's speed drifts); docs/tuning.md has the medians.
"""

import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp

jax.config.update("jax_enable_x64", True)

from jaxadapt.cache import enable_cache  # noqa: E402
from jaxadapt.tune import train  # noqa: E402
from jaxadapt.tune.config import load_problem  # noqa: E402
from jaxadapt.tune.objective import make_batch  # noqa: E402


def main(mode: str) -> None:
    enable_cache(True)
    if mode == "devices":
        train.places = lambda k: jax.devices()[: max(1, min(k, len(jax.devices())))]
    elif mode != "threads":
        raise SystemExit("usage: tune_threads.py threads|devices")
    problem = load_problem(Path(__file__).resolve().parents[1] / "sweeps" / "tune.toml")
    params, static = eqx.partition(problem.tunable, problem.spec)
    params = jax.device_put(params, jax.devices()[0])
    ts = tuple(problem.ts.tolist())
    seconds = []
    for it in range(6):
        batch = make_batch(problem.sampler, problem.base, 1 + it, jnp.arange(512))
        t0 = time.perf_counter()
        jax.block_until_ready(train.loss_and_grad(params, static, batch, ts, problem.integrator, problem.objective))
        seconds.append(round(time.perf_counter() - t0, 2))
    print(mode, len(jax.devices()), "device(s), seconds per gradient (the first compiles or loads):", seconds)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "threads")
