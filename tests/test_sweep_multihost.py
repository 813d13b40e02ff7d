"""A sweep over two processes joined by `jax.distributed` (a multi-host run on
one machine) gives the same table as one process."""

import os
import socket
import subprocess
import sys
from pathlib import Path

from test_sweep import REPO, write_sweep

from jaxadapt.sweep import load_spec, run_sweep

WORKER = """
import sys
import jax
jax.config.update("jax_cpu_collectives_implementation", "gloo")
jax.distributed.initialize(coordinator_address=sys.argv[1], num_processes=2, process_id=int(sys.argv[2]))
jax.config.update("jax_enable_x64", True)
from jaxadapt.cache import enable_cache
from jaxadapt.sweep import load_spec, run_sweep
enable_cache()  # as the command does: process 0 loads its program (jax caches process 0's only)
assert len(jax.devices()) == 2 and len(jax.local_devices()) == 1
run_sweep(load_spec(sys.argv[3]), sys.argv[4], progress=False, plots=False)
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def test_two_processes_give_the_one_process_table(tmp_path: Path):
    path = write_sweep(tmp_path, 4, controllers=["adaptive"])
    address = f"localhost:{_free_port()}"
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    # one device per process; XLA_FLAGS as conftest set them
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", WORKER, address, str(rank), str(path), str(tmp_path / "multi")],
            env=env,
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        for rank in (0, 1)
    ]
    errors = [p.communicate(timeout=300)[1] for p in procs]
    assert all(p.returncode == 0 for p in procs), "\n".join(e[-2000:] for e in errors)
    run_sweep(load_spec(path), tmp_path / "single", progress=False, plots=False)
    assert (tmp_path / "multi" / "rollouts.csv").read_text() == (tmp_path / "single" / "rollouts.csv").read_text()
    # only process 0 wrote: 3 chunks, one manifest
    assert len(list((tmp_path / "multi" / "chunks").glob("*.npz"))) == 3
