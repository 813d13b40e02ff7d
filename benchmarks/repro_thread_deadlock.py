"""One jitted program with a batched linear solve, run on two CPU devices at once: a hang.

Found when `Runner.prepare` drew two cases' first samples in two threads (that hung
the test suite in CI on 2026-12-21; the draws now run in the calling thread). The
program here draws 4 of perturb30's arms (`jaxadapt.sweep.samplers.draw_batch`) and
their true (G, B, T) (`jaxadapt.design.plant_truth`: the linearisation and a
least-squares solve, so a batched SVD). Each iteration runs it on two devices at
once; a wait of more than 30 s counts as a hang.

Seen on the 2-core machine (jax and jaxlib 0.10.2, x86_64, AMD EPYC): a hang at the
second or third iteration, whether a thread per device dispatches or the main thread
dispatches to both devices without waiting in between (`--dispatch main`), and with
OPENBLAS_NUM_THREADS=1. Threads are not the cause; running two programs at once is.

The cause (gdb, 2026-12-22): both threads of XLA's intra-op pool ("tf_XLAEigen",
one per core) wait in `jax::ParallelBatchMap` (an `absl::BlockingCounter`) inside
`lapack_dgesdd_ffi`. jaxlib's CPU LAPACK kernels split a batch of matrices into
chunks, schedule them on that same pool and wait for them on the calling pool
thread (`jaxlib/cpu/lapack_kernels.cc`); with every pool thread such a waiter, no
chunk can run. A single matrix, or a batch of under 2e5 flops
(`GetLapackBatchChunkSize`), is solved in place and cannot hang. That is why a
batched solve alone (one execution at a time) never hung here. A bug of jaxlib's
CPU runtime (not reported upstream from here).

The rule in jaxadapt: a program that runs on several devices at once holds no
batched LAPACK call. The sweep's engine and `--engine diffrax` programs and the
tuning blocks' forward and reverse passes do not (tests/test_sweep.py and
tests/test_tune.py lower them and check, `jaxadapt.unroll.batched_lapack_calls`); the
draws, which do, run alone in the calling thread. A plant whose vector field calls
`jnp.linalg` (none shipped) is solved one matrix at a time by the default engine
(`jaxadapt.unroll._calls_lapack`), and where it is vmapped (`--engine diffrax`,
tuning) its programs run one at a time (`jaxadapt.assemble.vmap_calls_lapack`).

    python benchmarks/repro_thread_deadlock.py [--devices 2] [--iterations 50] [--dispatch main]
"""

import argparse
import concurrent.futures
import os
import sys


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--devices", type=int, default=1, help="1: both threads on device 0; 2: one device each")
    p.add_argument("--iterations", type=int, default=50)
    p.add_argument(
        "--dispatch", choices=("threads", "main"), default="threads", help="a thread per device, or the main thread"
    )
    a = p.parse_args()
    if a.devices <= 0 or a.iterations <= 0:
        p.error(f"--devices and --iterations must be positive, got {a.devices}, {a.iterations}")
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

            def one(k):
                return truth(jax.device_put(indices[k], devices[k % len(devices)]))

            if a.dispatch == "main":  # both dispatched here, then waited for
                outs = [one(k) for k in range(2)]
                runs = [pool.submit(jax.device_get, out) for out in outs]
            else:
                runs = [pool.submit(lambda k=k: jax.device_get(one(k))) for k in range(2)]
            try:
                [r.result(timeout=30) for r in runs]
            except concurrent.futures.TimeoutError:
                print(f"hung at iteration {i}: a thread's result did not come back within 30 s", flush=True)
                os._exit(1)  # the hung threads never join
    print(f"no hang in {a.iterations} iterations")
    return 0


if __name__ == "__main__":
    sys.exit(main())
