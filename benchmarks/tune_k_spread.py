"""Does the tuned design survive random K(0)? Default vs tuned on held-out rollouts
whose K(0) is also perturbed (docs/tuning.md, "Where tuning cannot help").

    nice -n 10 python benchmarks/tune_k_spread.py sweeps/tune.toml /work/runs/tune/tuned.toml [size]
"""

import argparse
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

from jaxadapt.integrate import Integrator  # noqa: E402
from jaxadapt.scenario import load  # noqa: E402
from jaxadapt.sweep.samplers import Sampler  # noqa: E402
from jaxadapt.tune.config import load_problem  # noqa: E402
from jaxadapt.tune.validate import rollouts, summarise  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def main(tune=REPO / "sweeps" / "tune.toml", tuned="/work/runs/tune/tuned.toml", size=256):
    p = load_problem(tune)
    tuned = load(tuned)
    b, v = p.config["batch"], p.config["validate"]
    print("| spread_K | spread_B_hat, G_hat | constants | settled | 95 % interval | fallen |")
    print("|---|---|---|---|---|---|")
    for spread_K, spread_BG in ((0.1, 0.2), (0.2, 0.2), (0.2, 0.0)):
        sampler = Sampler(
            q0_low=jnp.asarray(b["q0_low"]),
            q0_high=jnp.asarray(b["q0_high"]),
            perturb=b["perturb"],
            spread_B_hat=spread_BG,
            spread_G_hat=spread_BG,
            spread_K=spread_K,
        )
        for name, sc in (("default", p.base), ("tuned", tuned)):
            integ = Integrator(rtol=v["rtol"], atol=v["atol"], max_steps=v["max_steps"])
            r = summarise(
                rollouts(
                    sc,
                    "continuous",
                    "reduced",
                    sampler,
                    v["seed"],
                    size,
                    v["t1"],
                    p.config["objective"]["save_dt"],
                    integ,
                    p.objective,
                    min(size, v["chunk"]),
                ),
                0.8,
            )
            lo, hi = r["success_95"]
            print(
                f"| {spread_K:g} | {spread_BG:g} | {name} | {r['settled']}/{r['n']} ({100 * r['success_rate']:.1f} %) "
                f"| [{100 * lo:.1f}, {100 * hi:.1f}] % | {100 * r['fallen_rate']:.1f} % |",
                flush=True,
            )


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tune", nargs="?", default=REPO / "sweeps" / "tune.toml", help="the tune file")
    ap.add_argument("tuned", nargs="?", default="/work/runs/tune/tuned.toml", help="its tuned.toml")
    ap.add_argument("size", nargs="?", type=int, default=256, help="held-out rollouts per row")
    a = ap.parse_args()
    if a.size <= 0:
        ap.error(f"size: must be positive, got {a.size}")
    main(a.tune, a.tuned, a.size)
