"""Cost of one tuning gradient against one forward batch (docs/tuning.md).

    nice -n 10 python benchmarks/tune_gradient.py [sweeps/tune.toml] [repeats]

Times the jitted forward (`batch_loss`) and `loss_and_grad` on the tune file's
first training batch (compilation timed separately; the minimum of the repeats
is reported), and prints XLA's memory analysis of both programs."""

import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from jaxadapt.tune.config import load_problem  # noqa: E402
from jaxadapt.tune.objective import batch_loss, make_batch  # noqa: E402
from jaxadapt.tune.train import loss_and_grad  # noqa: E402


@eqx.filter_jit
def forward(params, static, batch, ts, integrator, objective):
    return batch_loss(eqx.combine(params, static), batch, ts, integrator, objective)


def main(path="sweeps/tune.toml", repeats=3):
    p = load_problem(path)
    batch = make_batch(p.sampler, p.base, p.config["batch"]["seed"], jnp.asarray(p.batch_indices(0)))
    params, static = eqx.partition(p.tunable, p.spec)
    args = (params, static, batch, jnp.asarray(p.ts), p.integrator, p.objective)
    n, t1 = p.config["batch"]["size"], p.config["objective"]["t1"]
    print(f"{n} rollouts of {t1:g} s, {p.integrator.solver} rtol {p.integrator.rtol:g}, max_steps {p.integrator.max_steps}")
    result = {}
    for name, fn in (("forward", forward), ("gradient", loss_and_grad)):
        t = time.perf_counter()
        compiled = fn.lower(*args).compile()
        compile_s = time.perf_counter() - t
        jax.block_until_ready(fn(*args))
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            out = jax.block_until_ready(fn(*args))
            times.append(time.perf_counter() - t)
        mem = compiled.compiled.memory_analysis()
        temp = getattr(mem, "temp_size_in_bytes", float("nan")) / 2**20 if mem is not None else float("nan")
        result[name] = min(times)
        steps = int(jnp.max(out[1]["num_steps"]))
        print(f"{name:8s}: compile {compile_s:6.1f} s, run {min(times):6.2f} s (min of {repeats}), "
              f"XLA temp memory {temp:8.1f} MiB, max steps in batch {steps}")
    print(f"gradient / forward: {result['gradient'] / result['forward']:.2f}")


if __name__ == "__main__":
    main(*(sys.argv[1:2] or ["sweeps/tune.toml"]), *(int(x) for x in sys.argv[2:3]))
