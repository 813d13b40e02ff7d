"""Writes golden_rows.npz: the unrolled engine's rows of `tests/test_engine.py`'s
`both_engines` fixture (the first 200 rows of each shipped sweep's first case, 2 s
horizon, each controller), as computed before the plant-generic redesign (issue 10).

    git worktree add /tmp/golden 21ffaac && cd /tmp/golden && \
        JAX_ENABLE_X64=1 XLA_FLAGS=--xla_force_host_platform_device_count=2 \
        python /work/main/tests/data/make_golden_rows.py /work/main/tests/data/golden_rows.npz

Run from the older checkout (its `jaxadapt` first on sys.path); the test compares
today's rows with these.
"""

import dataclasses
import sys
import tomllib
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path.cwd()))
from jaxadapt.sweep.runner import Runner  # noqa: E402
from jaxadapt.sweep.spec import from_spec_dict  # noqa: E402

REPO = Path.cwd()
out = {}
for name in ("perturb30", "basin", "random_init"):
    path = REPO / "sweeps" / f"{name}.toml"
    raw = tomllib.loads(path.read_text())
    raw["sweep"]["base"] = str((path.parent / raw["sweep"]["base"]).resolve())
    raw["sweep"]["trajectories"] = 0
    raw.setdefault("scenario", {}).setdefault("simulation", {})["t1"] = 2.0
    spec = from_spec_dict(raw, REPO / "sweeps")
    case = spec.cases[0]
    runner = Runner(dataclasses.replace(spec, engine="unrolled", lanes=64, chunk=200))
    for controller in spec.controllers:
        rows = runner.chunk(case, controller, np.arange(min(200, case.n)))
        for k, v in rows.items():
            out[f"{name}/{controller}/{k}"] = np.asarray(v)
    print(name, file=sys.stderr)
np.savez_compressed(sys.argv[1], **out)
