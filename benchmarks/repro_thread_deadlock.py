"""Two threads running one jitted program at once on XLA's CPU client: a hang.

Found when `Runner.prepare` drew two cases' first samples in two threads (that hung
the test suite in CI on 2026-12-21; the draws now run in the calling thread). The
program here draws 4 of perturb30's arms (`jaxadapt.sweep.samplers.draw_batch`) and
their true (G, B, T) (`jaxadapt.design.plant_truth`: the linearisation and a
least-squares solve). Each iteration runs it in two threads; a wait of more than
30 s counts as a hang.

Seen on the 2-core machine (jax and jaxlib 0.10.2, x86_64, AMD EPYC): a hang within
the first few iterations, whether the threads wait for their results or only
dispatch (the main thread waiting), on one device or on two (`--devices 2`), and
with OPENBLAS_NUM_THREADS=1. Not reproduced (300 iterations each) with only
`jnp.linalg.lstsq`, `svd`, `solve`, `qr` or `eigh` of batches of 24 x 24 matrices,
nor with the sampling alone, nor with the truth of arms scaled without sampling.
JAX documents its dispatch as thread-safe, so this looks like a bug of jaxlib's CPU
runtime (not reported upstream from here). `jaxadapt tune` also dispatches from a
thread per device (`jaxadapt.tune.train.loss_and_grad`): 60 gradients on 2 devices
ran through.

    python benchmarks/repro_thread_deadlock.py [--devices 2] [--iterations 50]
"""

import argparse
import concurrent.futures
import os
import sys


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--devices", type=int, default=1, help="1: both threads on device 0; 2: one device each")
    p.add_argument("--iterations", type=int, default=50)
    a = p.parse_args()
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={a.devices}"
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import jaxlib

    from jaxadapt import plant_truth
    from jaxadapt.sweep import load_spec
    from jaxadapt.sweep.samplers import draw_batch

    case = load_spec(os.path.join(os.path.dirname(__file__), "..", "sweeps", "perturb30.toml")).cases[0]
    sc = case.scenario

    @jax.jit
    def truth(indices):  # the sweep's samples `indices` (arms perturbed by up to 30 %) and their truth
        arms = draw_batch(case.sampler, sc, 0, indices).plant
        return jax.vmap(lambda p: plant_truth(p, sc.design.A, sc.design.C)[:2])(arms)

    devices = jax.devices()
    print(f"jax {jax.__version__}, jaxlib {jaxlib.__version__}, {len(devices)} device(s)", flush=True)
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        for i in range(a.iterations):
            indices = [np.arange(4) + 4 * (2 * i + k) for k in range(2)]
            runs = [
                pool.submit(lambda k=k: jax.device_get(truth(jax.device_put(indices[k], devices[k % len(devices)]))))
                for k in range(2)
            ]
            try:
                [r.result(timeout=30) for r in runs]
            except concurrent.futures.TimeoutError:
                print(f"hung at iteration {i}: a thread's result did not come back within 30 s", flush=True)
                os._exit(1)  # the hung threads never join
    print(f"no hang in {a.iterations} iterations")
    return 0


if __name__ == "__main__":
    sys.exit(main())
