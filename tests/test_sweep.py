"""Batch sweeps (issue 3): determinism over chunk sizes, devices and crashes;
failures as data; agreement with single runs; sweep-file validation."""

import hashlib
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import jax
import numpy as np
import pytest
from helpers import SolvedArm

from jaxadapt import TwoLinkArm, cli, plant_truth
from jaxadapt.cache import cacheable_checks
from jaxadapt.cli import main as cli_main
from jaxadapt.errors import SweepFileError
from jaxadapt.run import run
from jaxadapt.scenario import from_dict
from jaxadapt.sweep import (
    ResumeError,
    Runner,
    Store,
    draw,
    from_spec_dict,
    load_spec,
    read_table,
    run_sweep,
    sample_scenario_toml,
    wilson,
)
from jaxadapt.sweep.runner import _draw, _program, sweep_devices
from jaxadapt.unroll import batched_lapack_calls

REPO = Path(__file__).resolve().parents[1]
FIG5 = REPO / "jaxadapt" / "scenarios" / "fig5.toml"

# every in-process sweep below shares one compiled program: same horizon, save
# times, integrator and lanes; the reduced filters (jaxadapt/filters.py, tested against
# the full ones in test_unroll.py) compile about 3x faster
SWEEP = """\
[sweep]
base = "{base}"
n = 9
seed = 11
chunk = {chunk}
lanes = 4
controllers = {controllers}

[sample]
q0 = "uniform"
q0_low = ["-pi/3", "-pi/3"]
q0_high = ["pi/3", "pi/3"]
percent = 30
spread_K = 0.002

[scenario.simulation]
t1 = 2.0
save_dt = 0.05
realisation = "reduced"
"""


def write_sweep(folder: Path, chunk: int, name="s.toml", controllers=("adaptive", "frozen")) -> Path:
    path = folder / name
    path.write_text(SWEEP.format(base=FIG5.as_posix(), chunk=chunk, controllers=json.dumps(list(controllers))))
    return path


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The reference table: chunk 64 (one chunk per controller), one device."""
    folder = tmp_path_factory.mktemp("ref")
    run_sweep(load_spec(write_sweep(folder, 64)), folder / "out", progress=False, plots=False)
    return (folder / "out" / "rollouts.csv").read_text()


def test_reference_table_shape(reference, tmp_path):
    rows = read_table(_write(tmp_path / "r.csv", reference))
    assert len(rows["index"]) == 18
    assert list(rows["controller"]) == ["adaptive"] * 9 + ["frozen"] * 9
    assert np.array_equal(rows["index"], np.tile(np.arange(9), 2))
    # the two controllers see the same samples (a paired comparison)
    for key in ("q1_0", "q2_0", "L1", "L2", "M1", "M2", "dK0"):
        assert np.array_equal(rows[key][:9], rows[key][9:])
    assert np.all(np.abs(rows["L1"] / 1.0 - 1) <= 0.3) and np.ptp(rows["L1"]) > 0.1
    assert np.all(np.abs(rows["q1_0"]) <= math.pi / 3)
    assert np.all(rows["dK0"] > 0) and np.all(rows["dB_hat0"] == 0)
    assert set(rows["status"]) <= {"ok", "diverged", "max_steps"}
    # frozen: B_hat stays at the nominal model's, so its final error is the model error
    sc = from_dict(tomllib.loads(FIG5.read_text()))
    for j in np.nonzero(rows["controller"] == "frozen")[0]:
        arm = TwoLinkArm(*(rows[k][j] for k in ("L1", "L2", "M1", "M2")))
        _, B, _ = plant_truth(arm, sc.design.A, sc.design.C)
        assert rows["final_B_error"][j] == pytest.approx(float(np.linalg.norm(sc.initial.B_hat - B)), rel=1e-12)


def _write(path, text):
    path.write_text(text)
    return path


def test_chunk_size_does_not_change_rows(reference, tmp_path):
    run_sweep(load_spec(write_sweep(tmp_path, 7)), tmp_path / "out", progress=False, plots=False)
    assert (tmp_path / "out" / "rollouts.csv").read_text() == reference
    assert len(list((tmp_path / "out" / "chunks").glob("*.npz"))) == 4  # 2 chunks x 2 controllers


def test_stored_programs_give_the_rows_of_traced_ones(reference, tmp_path, monkeypatch):
    """A sweep loads its engine programs from the disk (`jaxadapt.cache.lowered_program`)
    when they were stored before, as the reference's were; traced afresh with nothing
    stored, they give the same table, byte for byte."""
    from jaxadapt import cache

    assert cache.export_dir() is not None and list(cache.export_dir().glob("*.jaxexport"))
    monkeypatch.setattr(cache, "export_dir", lambda: None)
    run_sweep(load_spec(write_sweep(tmp_path, 64)), tmp_path / "out", progress=False, plots=False)
    assert (tmp_path / "out" / "rollouts.csv").read_text() == reference


def test_chunks_join_into_calls_of_one_unit_up_to_capacity():
    """The runner joins consecutive chunks of a case and controller into the fewest calls
    of at most `capacity` rollouts, as even as the chunks allow (a larger chunk runs
    alone); the order is kept."""
    from types import SimpleNamespace

    from jaxadapt.sweep.runner import _groups

    a, b = SimpleNamespace(name="a"), SimpleNamespace(name="b")
    todo = [(a, "adaptive", k, 10 * k, 10 * k + 10) for k in range(5)] + [(a, "frozen", 0, 0, 30)]
    todo += [(b, "adaptive", 0, 0, 10), (b, "adaptive", 2, 20, 30)]  # chunk 1 already stored
    todo += [(b, "frozen", k, 10 * k, 10 * k + 10) for k in range(4)]
    groups = [[(c.name, ctl, k) for c, ctl, k, *_ in g] for g in _groups(todo, capacity=25)]
    assert groups == [
        [("a", "adaptive", 0), ("a", "adaptive", 1)],  # 50 in three calls: 20, 10, 20 (not 20, 20, 10)
        [("a", "adaptive", 2)],
        [("a", "adaptive", 3), ("a", "adaptive", 4)],
        [("a", "frozen", 0)],
        [("b", "adaptive", 0)],
        [("b", "adaptive", 2)],
        [("b", "frozen", 0), ("b", "frozen", 1)],  # 40 in two calls of 20
        [("b", "frozen", 2), ("b", "frozen", 3)],
    ]
    sizes = [sum(stop - start for *_, start, stop in g) for g in _groups(todo[:5], capacity=45)]
    assert sizes == [20, 30]  # two calls (not 40 and 10), cut at a boundary nearest 25


def test_the_first_cases_calls_are_drawn_while_the_programs_compile(monkeypatch):
    """`run_sweep` hands `Runner.prepare` the first case's samples in the spans its
    calls will ask for (the other controller's calls are the same spans), as many as
    the runner keeps, and none of another case."""
    from types import SimpleNamespace

    from jaxadapt.sweep import runner as runner_module

    a, b = SimpleNamespace(name="a"), SimpleNamespace(name="b")
    todo = [(a, c, k, 10 * k, 10 * k + 10) for c in ("adaptive", "frozen") for k in range(5)]
    todo += [(b, "adaptive", 0, 0, 10)]
    groups = list(runner_module._groups(todo, capacity=25))
    spans = [(case.name, int(i[0]), int(i[-1]) + 1) for case, i in runner_module._first_draws(groups)]
    assert spans == [("a", 0, 20), ("a", 20, 30), ("a", 30, 50)]
    monkeypatch.setattr(runner_module, "KEEP_DRAWN", 30)
    spans = [(case.name, int(i[0]), int(i[-1]) + 1) for case, i in runner_module._first_draws(groups)]
    assert spans == [("a", 0, 20), ("a", 20, 30)]


def test_cases_of_the_same_shapes_compile_one_sampler(monkeypatch):
    """`Runner.prepare` compiles one sampler program per distinct `_draw_key`: the
    basin sweep's two cases share one (not two compiles side by side at start-up),
    random_init's eight, whose spreads differ, are eight."""
    from types import SimpleNamespace

    for name, programs in (("basin", 1), ("random_init", 8)):
        spec = load_spec(REPO / "sweeps" / f"{name}.toml")
        runner, compiled = Runner(spec), []
        monkeypatch.setattr(runner, "engine_program", lambda *_: (None, None, ()))
        monkeypatch.setattr(runner, "engine_lowered", lambda *_: SimpleNamespace(compile=lambda: None))
        monkeypatch.setattr(runner, "_draw_program", lambda case, compiled=compiled: compiled.append(case.name))
        runner.prepare([(case, "adaptive") for case in spec.cases])
        assert len(compiled) == programs and compiled[0] == spec.cases[0].name


def test_programs_run_on_all_devices_at_once_take_no_batch_of_matrices(tmp_path):
    """The engine and diffrax programs run on every device at once, so they must hold
    no batched LAPACK call (`jaxadapt.unroll.batched_lapack_calls`: one can hang XLA's CPU
    client). The draws take batches of matrices (each arm's truth), and run alone."""
    spec = load_spec(write_sweep(tmp_path, chunk=9))
    runner, case = Runner(spec), spec.cases[0]
    assert batched_lapack_calls(runner.engine_lowered(case, "adaptive")) == []
    args, static = runner._draw_args(case)
    assert batched_lapack_calls(_draw.lower(*args, runner._index_block, **static))
    drawn = runner.draw(case, np.arange(runner.block))
    design, ts = runner._replicated[case.name, "adaptive"]
    program = _program(case.scenario.integrator, runner.mesh)
    with cacheable_checks():
        lowered = program.lower(*runner._place((drawn.plant, drawn.initial, drawn.truth)), design, ts)
    assert batched_lapack_calls(lowered) == []


def test_a_plant_calling_lapack_sweeps_on_one_device_with_diffrax(tmp_path):
    """`--engine diffrax` vmaps the plant: one whose vector field calls LAPACK
    (jnp.linalg) then runs on one device, since batched LAPACK calls side by side can
    hang XLA's CPU client; the default engine solves one matrix at a time and keeps
    every device."""
    import dataclasses

    spec = load_spec(write_sweep(tmp_path, chunk=9))
    solved = dataclasses.replace(
        spec,
        cases=tuple(
            dataclasses.replace(c, scenario=dataclasses.replace(c.scenario, plant=SolvedArm())) for c in spec.cases
        ),
    )
    two = jax.devices() * 2  # the choice only: nothing runs
    assert len(sweep_devices(solved.with_engine("diffrax"), two)) == 1
    assert len(sweep_devices(solved, two)) == 2
    assert len(sweep_devices(spec.with_engine("diffrax"), two)) == 2


def test_resume_after_crash_gives_identical_table(reference, tmp_path, monkeypatch):
    spec = load_spec(write_sweep(tmp_path, 4))
    out = tmp_path / "out"
    real_write = Store.write_chunk
    written = []

    def crash_after_three(self, *args):
        if len(written) == 3:
            raise KeyboardInterrupt  # a kill between chunks
        real_write(self, *args)
        written.append(args)

    monkeypatch.setattr(Store, "write_chunk", crash_after_three)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(spec, out, progress=False, plots=False)
    monkeypatch.setattr(Store, "write_chunk", real_write)
    assert len(list((out / "chunks").glob("*.npz"))) == 3 and not (out / "rollouts.csv").exists()
    # a kill during a write leaves only a temporary file, which is not a chunk
    (out / "chunks" / ".default.frozen.00000.npz.abc123.npz").write_bytes(b"half a file")
    (out / "plots").mkdir()
    (out / "plots" / ".basin.png.abc123.png").write_bytes(b"half a plot")  # a kill while plotting
    with pytest.raises(ResumeError, match="--resume"):
        run_sweep(spec, out, progress=False, plots=False)
    run_sweep(spec, out, resume=True, progress=False, plots=False)
    assert (out / "rollouts.csv").read_text() == reference
    assert not [p for p in out.rglob(".*") if p.is_file()]  # the temporaries are gone


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process `pid` (Linux's /proc; elsewhere 0)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return 0.0


def _cli(args, env_extra=None, prefix=(), **kw):
    env = {**os.environ, "JAX_PLATFORMS": "cpu", **(env_extra or {})}
    code = "import sys; from jaxadapt.cli import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.Popen([*prefix, sys.executable, "-c", code, *args], env=env, cwd=REPO, text=True, **kw)


def _chunks(out):
    """The chunks written, without an atomic write's hidden temporary (`.NAME....npz`,
    which `Path.glob` matches too and an interrupted write removes)."""
    return [p for p in (out / "chunks").glob("*.npz") if not p.name.startswith(".")]


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT], ids=["kill", "ctrl-c"])
def test_killed_two_device_sweep_resumes_to_the_one_device_table(reference, tmp_path, sig):
    """A sweep sharded over 2 host devices is killed (SIGKILL), or interrupted (Ctrl-C:
    exit 130 at once, one line), once its first chunks
    exist; resumed here on 1 device it completes to the 1-device reference table,
    so the 2-device chunks are row-for-row identical to 1-device ones (the whole
    table on a 2-device mesh is compared in test_sweep_multihost.py). Chunks of one
    rollout: the runner joins a controller's 9 into one call (`Runner.capacity`) and
    writes them one by one; the kill comes once the adaptive ones exist, while the
    frozen controller's call runs."""
    path = write_sweep(tmp_path, 1)
    out = tmp_path / "out"
    flags = {
        "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2"
    }  # conftest's and 2
    with open(tmp_path / "stdout", "w") as so, open(tmp_path / "stderr", "w") as se:
        # niced, so that this process's polling is not starved on a busy machine
        proc = _cli(
            ["sweep", str(path), "--out", str(out), "--devices", "2"],
            flags,
            stdout=so,
            stderr=se,
            prefix=("nice", "-n", "19"),
        )
        try:
            t0 = time.monotonic()
            # the niced child gets little CPU on a busy machine: the limit is its own CPU time
            while proc.poll() is None and _cpu_seconds(proc.pid) < 240 and time.monotonic() - t0 < 1800:
                if len(_chunks(out)) >= 9:
                    break
                time.sleep(0.005)
            finished = proc.poll() is not None
            proc.send_signal(sig)
            rc = proc.wait(timeout=60)
        finally:
            proc.kill()
            proc.wait()
    err = (tmp_path / "stderr").read_text()
    assert not finished, "the sweep ended before it could be killed: " + err[-3000:]
    if sig == signal.SIGINT:
        assert rc == 130 and err.rstrip().endswith("jaxadapt: interrupted") and "Traceback" not in err, err[-3000:]
    n_before = len(_chunks(out))
    assert 9 <= n_before < 18 and not (out / "rollouts.csv").exists()
    assert "2 device(s)" in (tmp_path / "stdout").read_text()
    assert "rollout" in err  # the progress bar
    assert json.loads((out / "manifest.json").read_text())["lanes"] == 4
    run_sweep(load_spec(path), out, resume=True, progress=False, plots=False)
    assert (out / "rollouts.csv").read_text() == reference


@pytest.mark.skipif(not cli._avx512(), reason="no AVX-512: XLA's vectors are 256 bits at most")
def test_vector_width_does_not_change_rows(tmp_path):
    """`jaxadapt sweep` asks XLA for 512-bit vectors on an AVX-512 CPU (`cli._wide_vectors`):
    the engine's arithmetic is per lane, so its rows are the same bits at 256 and 512.
    Both runs optimised as a user's are (LLVM vectorises; the tests' own setting skips it)."""
    path = write_sweep(tmp_path, 64)
    tables = []
    for width in (256, 512):
        out = tmp_path / f"out{width}"
        env = {"XLA_FLAGS": f"--xla_cpu_prefer_vector_width={width}"}
        proc = _cli(
            ["sweep", str(path), "--out", str(out), "--devices", "1"],
            env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        stdout, stderr = proc.communicate(timeout=900)
        assert proc.returncode == 0, stderr[-3000:]
        tables.append((out / "rollouts.csv").read_bytes())
    assert tables[0] == tables[1]


def test_unstable_sample_is_data_and_rows_match_single_runs(tmp_path):
    """q(0) = (2.5, 2.5) falls: recorded as "diverged" (stopped early); the other
    rows equal `jaxadapt.run.run` of the same samples, written as scenario files."""
    raw = tomllib.loads(SWEEP.format(base=FIG5.as_posix(), chunk=64, controllers='["adaptive", "frozen"]'))
    raw["sweep"].pop("n")
    raw["sample"] = {
        "q0": "points",
        "q0_points": [[0.3, -0.2], [2.5, 2.5], [-0.5, 0.4]],
        "percent": 20,
        "spread_K": 0.002,
    }
    spec = from_spec_dict(raw, ".")
    run_sweep(spec, tmp_path / "out", progress=False, plots=False)
    rows = read_table(tmp_path / "out" / "rollouts.csv")
    case = spec.cases[0]
    assert list(rows["status"]) == ["ok", "diverged", "ok"] * 2
    bad = rows["status"] == "diverged"
    assert np.all(rows["t_final"][bad] < 1.5) and np.all(~rows["settled"][bad])
    assert np.all(rows["num_steps"][bad] < rows["num_steps"][~bad].max() * 3)
    # the sweep's engine against `jaxadapt simulate`'s diffrax solve of the same scenario:
    # the same statuses and flags, numbers within 1e3 rtol (rtol 1e-8), steps within 2 %
    # (the engine caps its steps at save_dt). A fall stops at the end of an accepted
    # step, so where the step sequences differ the stop time differs by under a step.
    for j in range(len(rows["index"])):
        controller, i = rows["controller"][j], int(rows["index"][j])
        text = sample_scenario_toml(case, controller, draw(case.sampler, case.scenario, spec.seed, i))
        single = run(from_dict(tomllib.loads(text))).summary.as_row()
        assert single["status"] == rows["status"][j]
        fell = single["status"] == "diverged"
        step = single["t_final"] / single["num_steps"]
        for key, value in single.items():
            if key == "num_steps":
                assert abs(rows[key][j] - value) <= 0.02 * value + 2, f"{controller} {i} {key}"
            elif fell and key == "t_final":
                assert abs(rows[key][j] - value) < step, f"{controller} {i} {key}"
            elif fell and key in ("final_max_abs_y", "final_B_error", "final_G_error"):  # at the stop
                np.testing.assert_allclose(rows[key][j], value, rtol=1e-3, err_msg=f"{controller} {i} {key}")
            elif key in rows and key != "status":
                np.testing.assert_allclose(rows[key][j], value, rtol=1e-5, atol=1e-9, err_msg=f"{controller} {i} {key}")


def test_changed_sweep_file_is_refused_on_resume(tmp_path, capsys):
    path = write_sweep(tmp_path, 4)
    out = tmp_path / "out"
    Store(out, load_spec(path))  # what a started sweep leaves: its manifest
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["files"]["sweep"]["sha256"] and manifest["files"]["base"]["sha256"]
    assert manifest["jaxadapt_version"]
    Store(out, load_spec(path), resume=True)  # unchanged: fine
    path.write_text(path.read_text().replace("percent = 30", "percent = 20"))
    with pytest.raises(ResumeError, match="sweep file changed"):
        Store(out, load_spec(path), resume=True)
    assert cli_main(["sweep", str(path), "--out", str(out), "--resume"]) == 2
    assert "sweep file changed" in capsys.readouterr().err


def test_resume_refuses_a_change_of_engine(tmp_path, capsys):
    """Issue 8: the manifest records the engine, and a resume under the other is
    refused by name (the engine, not the lanes that follow from it)."""
    path = write_sweep(tmp_path, 4)
    path.write_text(path.read_text().replace("lanes = 4\n", ""))  # each engine's default lanes, which differ
    out = tmp_path / "out"
    Store(out, load_spec(path))
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["engine"] == "unrolled" and manifest["lanes"] != load_spec(path).with_engine("diffrax").lanes
    with pytest.raises(ResumeError, match="manifest engine = 'unrolled', this run has 'diffrax'"):
        Store(out, load_spec(path).with_engine("diffrax"), resume=True)
    assert cli_main(["sweep", str(path), "--out", str(out), "--resume", "--engine", "diffrax"]) == 2
    assert "manifest engine = 'unrolled'" in capsys.readouterr().err


def test_resume_of_a_folder_with_no_sweep_says_it_starts(tmp_path, capsys):
    Store(tmp_path / "out", load_spec(write_sweep(tmp_path, 4)), resume=True)
    assert "nothing to resume in" in capsys.readouterr().err
    assert (tmp_path / "out" / "manifest.json").exists()


def test_a_diffrax_sweep_resumes_only_at_its_vector_width(tmp_path, monkeypatch):
    """The manifest records XLA's CPU vector width; a resume under another refuses
    the diffrax path (whose rows differ in their last bits between widths), not the
    engine (whose rows do not: test_vector_width_does_not_change_rows)."""
    for engine in ("unrolled", "diffrax"):
        path = write_sweep(tmp_path, 4, name=f"{engine}.toml")
        path.write_text(path.read_text().replace("lanes = 4", f'lanes = 4\nengine = "{engine}"'))
        out = tmp_path / engine
        monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_prefer_vector_width=512")
        Store(out, load_spec(path))
        assert json.loads((out / "manifest.json").read_text())["vector_width"] == "512"
        Store(out, load_spec(path), resume=True)
        monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_prefer_vector_width=256")
        if engine == "diffrax":
            with pytest.raises(ResumeError, match="vector width 512, this run has 256"):
                Store(out, load_spec(path), resume=True)
            monkeypatch.delenv("XLA_FLAGS")
            with pytest.raises(ResumeError, match="this run has default"):
                Store(out, load_spec(path), resume=True)
        else:
            Store(out, load_spec(path), resume=True)


def test_a_resume_on_another_machine_says_so_and_records_it(tmp_path, monkeypatch, capsys):
    """The manifest records the CPU and the other XLA_FLAGS (`store.host`); a resume
    under others goes on (the rows agree but for their last bits), says what changed
    and adds the new host to the manifest's `resumed_on`; a resume on the same host is
    silent about it."""
    path = write_sweep(tmp_path, 4)
    out = tmp_path / "out"
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    Store(out, load_spec(path))
    first = json.loads((out / "manifest.json").read_text())["host"]
    assert first["xla_flags"] == [] and first["cpu"]
    Store(out, load_spec(path), resume=True)
    assert "another machine" not in capsys.readouterr().err
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=true")
    Store(out, load_spec(path), resume=True)
    assert "xla_flags [] -> ['--xla_cpu_enable_fast_math=true']" in capsys.readouterr().err
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["host"] == first and manifest["resumed_on"][-1]["xla_flags"] == ["--xla_cpu_enable_fast_math=true"]


def test_a_comment_edit_does_not_block_a_resume(tmp_path, capsys):
    """A sweep file or base scenario whose text changed but whose table did not (a
    comment, the layout) resumes, and says so once; a changed value is refused."""
    base = tmp_path / "base.toml"
    base.write_text(FIG5.read_text())
    path = tmp_path / "s.toml"
    path.write_text(SWEEP.format(base=base.as_posix(), chunk=4, controllers='["adaptive"]'))
    out = tmp_path / "out"
    Store(out, load_spec(path))
    path.write_text("# a note on this sweep\n" + path.read_text().replace("percent = 30", "percent   =   30"))
    base.write_text(base.read_text() + "\n# checked by hand\n")
    capsys.readouterr()
    Store(out, load_spec(path), resume=True)
    err = capsys.readouterr().err
    assert err.count("its text changed but not what it says") == 2, err
    Store(out, load_spec(path), resume=True)  # recorded as it is now: said no more
    assert "text changed" not in capsys.readouterr().err
    base.write_text(base.read_text().replace("[plant]", "[plant]\nM1 = 1.1"))
    with pytest.raises(ResumeError, match="base scenario changed"):
        Store(out, load_spec(path), resume=True)


def _spec(**sections):
    raw = {"sweep": {"n": 4}, "sample": {}}
    for section, values in sections.items():
        raw.setdefault(section, {}).update(values)
    return from_spec_dict(raw, ".")


@pytest.mark.parametrize(
    "sections, message",
    [
        ({"sweep": {"sede": 1}}, r"\[sweep\] sede: unknown key"),
        ({"sample": {"pct": 30}}, r"\[sample\] pct: unknown key"),
        ({"sample": {"percent": -5}}, r"\[sample\] percent: must be non-negative"),
        ({"sample": {"percent": 120}}, r"\[sample\] percent: must be below 100"),
        ({"sample": {"spread_K": -0.1}}, r"\[sample\] spread_K: must be non-negative"),
        (
            {"sample": {"q0": "grid", "q0_low": [-1, -1], "q0_high": [1, 1], "q0_num": [0, 41]}},
            r"\[sample\] q0_num\[0\]: empty grid",
        ),
        ({"sample": {"q0": "points", "q0_points": []}}, r"\[sample\] q0_points: empty"),
        ({"sample": {"q0": "grid", "q0_low": [-1, -1], "q0_num": 3}}, r"\[sample\] q0_high: required"),
        (
            {"sample": {"q0": "uniform", "q0_low": ["-pi/2", 0], "q0_high": ["pie", 1]}},
            r"\[sample\] q0_high\[0\]: cannot read",
        ),
        ({"sample": {"q0": "uniform", "q0_low": [1, 1], "q0_high": [0, 2]}}, r"\[sample\] q0_high: must not be below"),
        ({"sample": {"parameters": ["L3"]}}, r"\[sample\] parameters"),
        ({"sweep": {"controllers": ["adaptive", "fixed"]}}, r"\[sweep\] controllers"),
        ({"sweep": {"chunk": 0}}, r"\[sweep\] chunk: must be positive"),
        (
            {"sweep": {"n": 5}, "sample": {"q0": "points", "q0_points": [[0, 0]]}},
            r"\[sweep\] n: q0 = 'points' defines 1",
        ),
        ({"scenario": {"plant": {"L1": -1.0}}}, r"\[scenario\] \[plant\] L1: must be positive"),
        ({"scenario": {"plant": {"L9": 1.0}}}, r"\[scenario\] \[plant\] L9: unknown key"),
        ({"scenario": {"random_init": {"spread_K": 0.1}}}, r"use \[sample\] spread_B_hat"),
        ({"cases": {"a b": {}}}, r"\[cases.a b\]: case names"),
        ({"cases": {"p": {"sample": {"percent": -1}}}}, r"\[cases.p.sample\].* percent: must be non-negative"),
        ({"cases": {"p": {"scenario": {"plant": {"M2": 0}}}}}, r"\[cases.p.scenario\].*\[plant\] M2: must be positive"),
        ({"extra": {}}, r"unknown section \[extra\]"),
    ],
)
def test_bad_sweep_files_name_the_field(sections, message):
    with pytest.raises(SweepFileError, match=message):
        _spec(**sections)


def test_n_required_and_missing_base(tmp_path):
    with pytest.raises(SweepFileError, match=r"\[sweep\] n: required"):
        from_spec_dict({"sample": {"q0": "uniform", "q0_low": [0, 0], "q0_high": [1, 1]}})
    with pytest.raises(SweepFileError, match=r"\[sweep\] base: no such file"):
        from_spec_dict({"sweep": {"n": 1, "base": "nope.toml"}}, tmp_path)


def test_grid_order_angles_and_frozen_design():
    spec = from_spec_dict(
        {
            "sweep": {"controllers": ["adaptive", "frozen"]},
            "sample": {"q0": "grid", "q0_low": ["-pi/2", "-pi/4"], "q0_high": ["pi/2", "2*pi/8"], "q0_num": [3, 2]},
        }
    )
    case = spec.cases[0]
    assert case.n == 6 and spec.total == 12
    grid = np.asarray(case.sampler.q0_grid)
    np.testing.assert_allclose(grid[:, 0], np.repeat([-math.pi / 2, 0, math.pi / 2], 2))  # q1 slowest
    np.testing.assert_allclose(grid[:, 1], np.tile([-math.pi / 4, math.pi / 4], 3))
    from jaxadapt.sweep import controller_design

    frozen = controller_design(case.scenario.design, "frozen")
    assert float(frozen.gamma_theta) == float(frozen.gamma_k) == float(frozen.sigma0) == 0.0
    assert float(case.scenario.design.gamma_k) == 1.0
    # the sweep sizes max_steps to the horizon (500 steps per simulated second)
    assert case.scenario.integrator.max_steps == 10_000


def test_wilson_interval():
    lo, hi = wilson(0, 10)
    assert lo == 0 and hi == pytest.approx(0.27753, abs=1e-5)
    lo, hi = wilson(5, 10)
    assert (lo, hi) == (pytest.approx(0.23659, abs=1e-5), pytest.approx(0.76341, abs=1e-5))
    lo, hi = wilson(9990, 10000)
    assert lo == pytest.approx(0.998162, abs=1e-5) and hi == pytest.approx(0.999457, abs=1e-5)


def test_grid_sweep_summary_and_plots(tmp_path, monkeypatch):
    raw = tomllib.loads(SWEEP.format(base=FIG5.as_posix(), chunk=64, controllers='["adaptive", "frozen"]'))
    raw["sweep"].pop("n")
    raw["sweep"]["trajectories"] = 2
    raw["sample"] = {"q0": "grid", "q0_low": [-0.3, -0.3], "q0_high": [0.3, 2.5], "q0_num": [2, 2]}
    raw["cases"] = {"nominal": {}, "perturbed": {"scenario": {"plant": {"L1": 0.7, "L2": 1.3, "M1": 1.3, "M2": 0.7}}}}
    spec = from_spec_dict(raw, ".")
    threads, real_draw = set(), Runner.draw
    monkeypatch.setattr(Runner, "draw", lambda self, *a: threads.add(threading.get_ident()) or real_draw(self, *a))
    summary = run_sweep(spec, tmp_path / "out", progress=False)
    # the two cases' samples are drawn in the calling thread only: drawn in two threads
    # at once, they deadlocked XLA's CPU client (Runner.prepare)
    assert threads == {threading.get_ident()}
    rows = read_table(tmp_path / "out" / "rollouts.csv")
    assert len(rows["index"]) == 16
    assert set(rows["L1"][rows["case"] == "perturbed"]) == {0.7}
    on_disk = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert on_disk == json.loads(json.dumps(summary))
    for g in on_disk["groups"]:
        m = (rows["case"] == g["case"]) & (rows["controller"] == g["controller"])
        assert g["n"] == m.sum() == 4 and g["settled"] == rows["settled"][m].sum()
        assert sum(g["status"].values()) == 4
        lo, hi = g["success_wilson95"]
        assert lo <= g["success_rate"] <= hi
    assert {p["case"] for p in on_disk["paired"]} == {"nominal", "perturbed"}
    # the cases differ in their base arm only, the controllers in the adaptation's
    # gains only (arguments of the program): one compiled program for all four
    runner = Runner(spec)
    programs = {(c.name, k): runner.engine_program(c, k) for c in spec.cases for k in ("adaptive", "frozen")}
    assert len({id(p) for p, _, _ in programs.values()}) == 1
    adaptive, frozen = programs["nominal", "adaptive"][2], programs["nominal", "frozen"][2]
    assert len(adaptive) == len(frozen) > 0 and all(np.all(np.asarray(v) == 0) for v in frozen)
    assert not any(np.all(np.asarray(v) == 0) for v in adaptive)
    # a case's draws are kept for its next controller (read-only), and are what a new draw gives
    first = runner.draw(spec.cases[0], [0, 1, 2])
    assert runner.draw(spec.cases[0], [0, 1, 2]) is first
    assert not any(x.flags.writeable for x in jax.tree_util.tree_leaves(first))
    runner.draw(spec.cases[1], [0])  # another case: the first's draws are dropped
    again = runner.draw(spec.cases[0], [0, 1, 2])
    assert again is not first
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(first), jax.tree_util.tree_leaves(again)))
    for name in ("basin", "histograms", "success_by_case"):
        png = tmp_path / "out" / "plots" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with np.load(tmp_path / "out" / "trajectories" / "nominal.adaptive.npz") as f:
        assert f["y"].shape == (2, len(f["t"]), 2) and np.array_equal(f["index"], [0, 1])


def _damage(path: Path, how: str):
    data = bytearray(path.read_bytes())
    if how == "truncated":
        path.write_bytes(bytes(data[: len(data) // 2]))
    elif how == "zeroed":
        path.write_bytes(bytes(len(data)))
    elif how == "bit-flipped":
        data[len(data) // 2] ^= 0x10
        path.write_bytes(bytes(data))
    else:  # "swapped": a good chunk of other samples under this name
        path.write_bytes(path.with_name(path.name.replace("00000", "00001")).read_bytes())


def test_resume_recomputes_missing_and_damaged_chunks(tmp_path, capsys):
    """Truncated, zeroed, bit-flipped, swapped and deleted chunks: --resume names
    each one on stderr, recomputes it, and the table is the uninterrupted one."""
    spec = load_spec(write_sweep(tmp_path, 4))  # 3 chunks per controller
    out = tmp_path / "out"
    run_sweep(spec, out, progress=False, plots=False)
    uninterrupted = (out / "rollouts.csv").read_text()
    manifest = json.loads((out / "manifest.json").read_text())
    chunks = sorted((out / "chunks").glob("*.npz"))
    assert len(chunks) == 6 and set(manifest["sha256"]) == {f"chunks/{p.name}" for p in chunks}
    for p in chunks:
        assert manifest["sha256"][f"chunks/{p.name}"] == hashlib.sha256(p.read_bytes()).hexdigest()
    damaged = {
        "default.adaptive.00000.npz": "truncated",
        "default.adaptive.00001.npz": "zeroed",
        "default.adaptive.00002.npz": "bit-flipped",
        "default.frozen.00000.npz": "swapped",
    }
    for name, how in damaged.items():
        _damage(out / "chunks" / name, how)
    (out / "chunks" / "default.frozen.00002.npz").unlink()
    (out / "rollouts.csv").unlink()
    capsys.readouterr()
    run_sweep(spec, out, resume=True, progress=False, plots=False)
    err = capsys.readouterr().err
    for name in damaged:
        assert f"{name}: " in err and "recomputing it" in err, err
    assert "default.frozen.00001.npz" not in err  # the good chunk is kept
    assert "1 of 6 chunks verified, recomputing 1 missing (default.frozen.00002.npz) and 4 damaged" in err
    assert (out / "rollouts.csv").read_text() == uninterrupted


def test_resume_refuses_a_folder_where_a_chunk_goes(tmp_path):
    """A chunk's name taken by a folder is refused before any rollout, not found when
    the recomputed chunk cannot be written; removing it lets the resume finish."""
    spec = load_spec(write_sweep(tmp_path, 4))
    out = tmp_path / "out"
    run_sweep(spec, out, progress=False, plots=False)
    uninterrupted = (out / "rollouts.csv").read_text()
    chunk = out / "chunks" / "default.adaptive.00001.npz"
    chunk.unlink()
    chunk.mkdir()
    with pytest.raises(ResumeError, match="default.adaptive.00001.npz is not a file"):
        run_sweep(spec, out, resume=True, progress=False, plots=False)
    assert (out / "rollouts.csv").read_text() == uninterrupted  # nothing touched
    chunk.rmdir()
    run_sweep(spec, out, resume=True, progress=False, plots=False)
    assert (out / "rollouts.csv").read_text() == uninterrupted


def test_unrecorded_chunk_is_not_trusted(reference, tmp_path, capsys):
    """A chunk the manifest does not know (copied in, or a sweep run without a
    manifest) is recomputed, not used."""
    path = write_sweep(tmp_path, 64)
    out = tmp_path / "out"
    run_sweep(load_spec(path), out, progress=False, plots=False)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["sha256"].pop("chunks/default.frozen.00000.npz")
    (out / "manifest.json").write_text(json.dumps(manifest))
    capsys.readouterr()
    run_sweep(load_spec(path), out, resume=True, progress=False, plots=False)
    assert "default.frozen.00000.npz: not recorded in the manifest; recomputing it" in capsys.readouterr().err
    assert (out / "rollouts.csv").read_text() == reference


def test_the_tuning_files_a_sweep_refuses_to_share_a_folder_with_are_tuning_s():
    from jaxadapt.sweep.store import TUNE_FILES
    from jaxadapt.tune import cli as tune_cli
    from jaxadapt.tune import train

    assert set(TUNE_FILES) == {train.CHECKPOINT, train.SEARCH_CHECKPOINT, tune_cli.TUNED}
