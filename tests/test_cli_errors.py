"""The command line never shows a traceback (issue 9). Every bad input is one row
of `CASES`: the files it starts from, the command, the exit code and the words
the one-line message must hold. Output paths are checked before any work."""

import os
import signal
import subprocess
import sys
from argparse import Namespace
from pathlib import Path

import numpy as np
import pytest

from jaxadapt import cli

ROOT = Path(__file__).resolve().parents[1]
FIG5 = (ROOT / "jaxadapt" / "scenarios" / "fig5.toml").as_posix()

TINY = "[plant]\nq0 = [0.5, -0.3]\n[simulation]\nt1 = 0.5\nsave_dt = 0.05\n"
SWEEP = f'[sweep]\nbase = "{FIG5}"\nn = 2\nlanes = 2\n[sample]\npercent = 10\n[scenario.simulation]\nt1 = 0.5\n'
TUNE = (
    f'[problem]\nbase = "{FIG5}"\n[batch]\nsize = 2\nseed = 5\n[objective]\nt1 = 0.5\n'
    "[optimizer]\niterations = 1\n[validate]\nsize = 2\nchunk = 2\nseed = 6\n"
)
FILES = {"s.toml": TINY, "sweep.toml": SWEEP, "tune.toml": TUNE}

#: (case, extra files (a name ending in "/" is a folder), command, exit code, words in the message)
CASES = [
    # ---- bad files (every kind of bad value: test_validation.py, test_fuzz.py)
    (
        "a field out of range",
        {"bad.toml": "[controller]\nK0 = -1.0\n"},
        "simulate bad.toml --out r.npz",
        2,
        ["[controller] K0", "must be positive"],
    ),
    ("scenario missing", {}, "simulate missing.toml --out r.npz", 2, ["missing.toml", "no such file"]),
    ("scenario not TOML", {"bad.toml": "[controller\nK0 = 1"}, "simulate bad.toml --out r.npz", 2, ["not valid TOML"]),
    # ---- a file of another kind is named as such, not by its first missing key
    ("tune given a sweep file", {}, "tune sweep.toml --out t", 2, ["is a sweep file", "[sweep]", "jaxadapt sweep`"]),
    (
        "case names that differ only in case",
        {"cases.toml": f'[sweep]\nbase = "{FIG5}"\nn = 2\n[cases.Arm]\n[cases.arm]\n'},
        "sweep cases.toml --out o",
        2,
        ["[cases.arm]", "[cases.Arm] only in case"],
    ),
    (
        "a sweep's fixed step longer than its save interval",
        {"dt.toml": SWEEP + 'solver = "rk4"\ndt = 0.1\nsave_dt = 0.05\n'},
        "sweep dt.toml --out o",
        2,
        ["[simulation] dt (case default)", "longer than the save interval", "--engine diffrax"],
    ),
    (
        "a sweep's start beyond y_max",
        {"far.toml": SWEEP.replace("[sample]\n", '[sample]\nq0 = "points"\nq0_points = [[0.1, 0.2], [3.5, 0.0]]\n')},
        "sweep far.toml --out o",
        2,
        ["[sample] q0_points[1]", "|y| = 3.5, beyond [simulation] y_max = 3.14159"],
    ),
    (
        "a sweep's box beyond y_max",
        {"box.toml": SWEEP.replace("[sample]\n", '[sample]\nq0 = "uniform"\nq0_low = [-4, 0]\nq0_high = [0, 1]\n')},
        "sweep box.toml --out o",
        2,
        ["[sample] q0_low, q0_high", "|y| = 4"],
    ),
    ("tune into a sweep's folder", {"o/manifest.json": "{}"}, "tune tune.toml --out o", 2, ["holds a sweep"]),
    ("sweep into a tune's folder", {"t/tuned.toml": "x"}, "sweep sweep.toml --out t", 2, ["holds a tuning run"]),
    (
        "a validation switch named twice",
        {"dup.toml": TUNE.replace("[validate]\n", '[validate]\nswitches = ["hard", "hard"]\n')},
        "tune dup.toml --out t",
        2,
        ["[validate] switches", "distinct names"],
    ),
    (
        "a validation horizon off the save grid",
        {"vt1.toml": TUNE.replace("[validate]\n", "[validate]\nt1 = 1.23\n")},
        "tune vt1.toml --out t",
        2,
        ["[validate] t1: must be a whole number of [objective] save_dt"],
    ),
    ("sweep given a tune file", {}, "sweep tune.toml --out o", 2, ["is a tune file", "[problem]", "jaxadapt tune`"]),
    ("simulate given a sweep file", {}, "simulate sweep.toml --out r.npz", 2, ["is a sweep file", "jaxadapt sweep`"]),
    ("sweep given a scenario", {}, "sweep s.toml --out o", 2, ["is a scenario file", "jaxadapt simulate`"]),
    ("tune given a scenario", {}, "tune s.toml --out t", 2, ["is a scenario file", "[plant]", "jaxadapt simulate`"]),
    (
        "sections of two kinds",
        {"mixed.toml": '[sweep]\nn = 3\n[problem]\nbase = "x"\n'},
        "tune mixed.toml --out t",
        2,
        ["unknown section [sweep]"],
    ),
    # ---- output paths, checked before any work (issue 9, 2)
    (
        "--out names a directory",
        {"outdir/": None},
        "simulate s.toml --out outdir",
        2,
        ["--out", "outdir", "is a directory"],
    ),
    ("--out inside a file", {"afile": "x"}, "simulate s.toml --out afile/run.npz", 2, ["--out", "afile", "is a file"]),
    ("--out not writable", {}, "simulate s.toml --out /sys/jaxadapt-test/run.npz", 2, ["--out", "cannot write"]),
    ("--out name too long", {}, f"simulate s.toml --out {'x' * 300}.npz", 2, ["--out", "cannot use", "too long"]),
    ("sweep --out name too long", {}, f"sweep sweep.toml --out {'x' * 300}", 2, ["--out", "cannot use", "too long"]),
    ("--plots names a file", {"p.png": "x"}, "simulate s.toml --out r.npz --plots p.png", 2, ["--plots", "is a file"]),
    (
        "--plots holds a folder named like a plot",
        {"p/angles.png/": None},
        "simulate s.toml --out r.npz --plots p",
        2,
        ["--plots", "angles.png", "is a directory"],
    ),
    ("reproduce --out is a file", {"afile": "x"}, "reproduce --out afile", 2, ["--out", "is a file"]),
    (
        "reproduce: a figure's name is a folder",
        {"rep/fig4_angles.png/": None},
        "reproduce --out rep",
        2,
        ["fig4_angles.png", "is a directory"],
    ),
    ("sweep --out is a file", {"afile": "x"}, "sweep sweep.toml --out afile", 2, ["--out", "is a file"]),
    ("sweep: chunks is a file", {"o/chunks": "x"}, "sweep sweep.toml --out o", 2, ["chunks", "is a file"]),
    (
        "sweep: a plot's name is a folder",
        {"o/plots/histograms.png/": None},
        "sweep sweep.toml --out o",
        2,
        ["histograms.png", "is a directory"],
    ),
    ("tune --out is a file", {"afile": "x"}, "tune tune.toml --out afile", 2, ["--out", "is a file"]),
    # ---- other inputs (issue 9, 3)
    ("scenario is a directory", {"adir/": None}, "simulate adir --out r.npz", 2, ["adir", "is a directory"]),
    ("sweep file is a directory", {"adir/": None}, "sweep adir --out o", 2, ["adir", "is a directory"]),
    (
        "save grid beyond the memory limit",
        {"big.toml": "[simulation]\nt1 = 1e6\n"},
        "simulate big.toml --out r.npz",
        2,
        ["[simulation] t1, save_dt", "GB", "half this machine's memory", "--memory-limit"],
    ),
    (
        "t1 = 1e308, save_dt = 1e-300",
        {"inf.toml": "[simulation]\nt1 = 1e308\nsave_dt = 1e-300\n"},
        "simulate inf.toml --out r.npz",
        2,
        ["[simulation] t1", "absurdly large"],
    ),
    (
        "save grid overflows",
        {"inf.toml": "[simulation]\nt1 = 1e12\nsave_dt = 1e-12\n"},
        "simulate inf.toml --out r.npz",
        2,
        ["[simulation] t1, save_dt", "not a usable grid"],
    ),
    (
        "--memory-limit lowered",
        {},
        "--memory-limit 1e-6 simulate s.toml --out r.npz",
        2,
        ["[simulation] t1, save_dt", "set by --memory-limit"],
    ),
    (
        "--memory-limit after the command",
        {},
        "simulate s.toml --out r.npz --memory-limit 1e-6",
        2,
        ["set by --memory-limit"],
    ),
    ("--memory-limit negative", {}, "--memory-limit -1 simulate s.toml --out r.npz", 2, ["--memory-limit", "positive"]),
    (
        "sweep trajectories beyond the memory limit",
        {"traj.toml": SWEEP.replace("lanes = 2", "lanes = 2\ntrajectories = 2\ntrajectory_dt = 1e-9")},
        "sweep traj.toml --out o",
        2,
        ["[sweep] trajectories, trajectory_dt", "GB"],
    ),
    (
        "sweep seed beyond 32 bits",
        {"seed.toml": SWEEP.replace("n = 2", "n = 2\nseed = 1e10")},
        "sweep seed.toml --out o",
        2,
        ["[sweep] seed", "below"],
    ),
    (
        "tune batch beyond the memory limit",
        {"bigtune.toml": TUNE + "[integrator]\ndt = 1e-9\n"},
        "tune bigtune.toml --out t",
        2,
        ["[batch] size, [integrator]", "GB"],
    ),
    ("--devices -1", {}, "sweep sweep.toml --out o --devices -1", 2, ["--devices", "positive integer", "-1"]),
    ("--devices 0", {}, "sweep sweep.toml --out o --devices 0", 2, ["--devices", "positive integer", "0"]),
    ("--devices above the cores", {}, "sweep sweep.toml --out o --devices 4096", 2, ["--devices", "4096", "more than"]),
    ("tune --devices 0", {}, "tune tune.toml --out t --devices 0", 2, ["--devices", "positive integer", "0"]),
    (
        "tune --devices above the cores",
        {},
        "tune tune.toml --out t --devices 4096",
        2,
        ["--devices", "4096", "more than"],
    ),
    # ---- damaged or foreign outputs (issue 9, 4)
    (
        "tune into a folder holding a checkpoint",
        {"t/checkpoint.npz": "x"},
        "tune tune.toml --out t",
        2,
        ["checkpoint.npz", "--resume"],
    ),
    (
        "sweep resume with a damaged manifest",
        {"o/manifest.json": '{"format": 2, "se'},
        "sweep sweep.toml --out o --resume",
        2,
        ["manifest.json", "damaged"],
    ),
    (
        "sweep manifest of the wrong shape",
        {"o/manifest.json": '{"files": {"sweep": null}}'},
        "sweep sweep.toml --out o --resume",
        2,
        ["manifest.json", "damaged", "not a JSON object"],
    ),
    # ---- sizes that would exhaust the memory (the probes of 2026-12-22: an OOM kill)
    (
        "sweep lanes beyond the memory limit",
        {"lanes.toml": SWEEP.replace("lanes = 2", "lanes = 1000000")},
        "sweep lanes.toml --out o",
        2,
        ["[sweep] lanes = 1000000", "the engine's queues", "GB", "--memory-limit"],
    ),
    (
        "sweep table beyond the memory limit",
        {"big.toml": SWEEP.replace("n = 2", "n = 1000000000000")},
        "sweep big.toml --out o",
        2,
        ["[sweep] n", "the table (1,000,000,000,000 rows", "GB"],
    ),
    # ---- results and inputs never overwritten by another command
    ("simulate --out is its input", {}, "simulate s.toml --out s.toml", 2, ["--out", "s.toml is the input file"]),
    (
        "sweep into another command's folder",
        {"o/summary.json": "{}"},
        "sweep sweep.toml --out o",
        2,
        ["o holds summary.json but no manifest.json", "--resume"],
    ),
    ("reproduce into a sweep's folder", {"o/manifest.json": "{}"}, "reproduce --out o", 2, ["o holds a sweep"]),
    (
        "tune: a leaf trained twice",
        {"twice.toml": TUNE + '[tunable]\ntrain = ["K0", "K0"]\n'},
        "tune twice.toml --out t",
        2,
        ["[tunable] train", "K0 named more than once"],
    ),
    # ---- paths inside files
    (
        "sweep base with a NUL",
        {"nul.toml": SWEEP.replace(f'base = "{FIG5}"', f'base = "{FIG5}\\u0000x"')},
        "sweep nul.toml --out o",
        2,
        ["[sweep] base", "NUL"],
    ),
    (
        "tune base with a NUL",
        {"nul.toml": TUNE.replace(f'base = "{FIG5}"', f'base = "{FIG5}\\u0000x"')},
        "tune nul.toml --out t",
        2,
        ["[problem] base", "NUL"],
    ),
    (
        "sweep: an error in the base scenario names the base",
        {"bad.toml": "[plant]\nL1 = 0.0\n", "sb.toml": SWEEP.replace(f'base = "{FIG5}"', 'base = "bad.toml"')},
        "sweep sb.toml --out o",
        2,
        ["(over [sweep] base bad.toml) [plant] L1", "positive"],
    ),
]


def _setup(tmp_path, extra):
    for name, text in {**FILES, **extra}.items():
        path = tmp_path / name
        if name.endswith("/"):
            path.mkdir(parents=True)
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)


def _hidden(tmp_path):
    return sorted(p for p in tmp_path.rglob(".*") if p.is_file())


def _snapshot(tmp_path):
    return sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*"))


@pytest.mark.parametrize("case, extra, command, code, words", CASES, ids=[c[0] for c in CASES])
def test_bad_input(case, extra, command, code, words, tmp_path, monkeypatch, capsys):
    _setup(tmp_path, extra)
    monkeypatch.chdir(tmp_path)
    before = _snapshot(tmp_path)
    assert cli.main(command.split()) == code
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxadapt: error: "), err
    for word in words:
        assert word in lines[0], f"{word!r} not in {lines[0]!r}"
    assert "simulating" not in out and "tuning" not in out  # refused before any work
    assert _snapshot(tmp_path) == before  # nothing written, no temporary file left


@pytest.mark.parametrize(
    "command",
    ["simulate s.toml --out", "sweep sweep.toml --out", "reproduce --out", "simulate s.toml --out r.npz --plots"],
)
def test_empty_out_is_refused(command, tmp_path, monkeypatch, capsys):
    """`--out ""` (an unset variable in a script) would write into the working folder;
    an empty `--plots` was taken for no plots."""
    _setup(tmp_path, {})
    monkeypatch.chdir(tmp_path)
    before = _snapshot(tmp_path)
    assert cli.main([*command.split(), ""]) == 2
    option = command.split()[-1]
    assert capsys.readouterr().err.strip() == f"jaxadapt: error: {option}: empty path; name the output"
    assert _snapshot(tmp_path) == before


@pytest.mark.parametrize("command", ["simulate s.toml --out r.npz", "sweep sweep.toml --out o"])
@pytest.mark.parametrize(
    "flag, message",
    [
        ("--foo", "XLA_FLAGS: '--foo' is not an XLA flag"),
        ("--xla_cpu_mutli_thread_eigen=false", "XLA_FLAGS: --xla_cpu_mutli_thread_eigen is not a flag of this jaxlib"),
    ],
)
def test_a_flag_that_is_no_xla_flag_is_refused(command, flag, message, tmp_path, monkeypatch, capsys):
    """XLA aborts on an unknown XLA_FLAGS entry with its own log line; one that is not
    even spelt as an XLA flag, or a misspelt --xla_ name, is named before jax starts,
    and nothing is written; known flags pass."""
    from jaxadapt.cli import _unknown_xla_flag

    assert (
        _unknown_xla_flag(["--xla_cpu_enable_fast_math=false", "--xla_dump_to=/tmp/d", "--xla_cpu_max_isa=AVX"]) is None
    )
    assert _unknown_xla_flag(["--xla_cpu_enable_fast_math=false", "--xla_cpu_fast_math=1"]) == "xla_cpu_fast_math"
    _setup(tmp_path, {})
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("XLA_FLAGS", f"--xla_cpu_multi_thread_eigen=false {flag}")
    assert cli.main(command.split()) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "r.npz").exists() and not (tmp_path / "o").exists()


def test_float32_with_a_tolerance_below_its_precision_warns(tmp_path, monkeypatch, capsys):
    """rtol 1e-8 (the default) in float32 shrinks the steps until max_steps stops a
    run: the scenario says so (a warning, printed and kept in the summaries)."""
    import jax

    from jaxadapt.scenario import load

    (tmp_path / "s.toml").write_text(TINY)
    try:
        jax.config.update("jax_enable_x64", False)
        warned = load(tmp_path / "s.toml").warnings
    finally:
        jax.config.update("jax_enable_x64", True)
    assert any("rtol = 1e-08 in float32" in w for w in warned), warned
    assert not any("float32" in w for w in load(tmp_path / "s.toml").warnings)


@pytest.mark.parametrize("command", ["--float32 tune tune.toml --out t", "tune tune.toml --out t --float32"])
def test_tune_in_float32_says_it_needs_float64(command, tmp_path, monkeypatch, capsys):
    """`jaxadapt --float32 tune` cannot meet the tuning's 1e-8 check of the base design:
    the one-line error says why, not only that the poles miss G0. (`--float32` goes
    before or after the command, like `--debug`.)"""
    import jax

    _setup(tmp_path, {})
    monkeypatch.chdir(tmp_path)
    try:
        assert cli.main(command.split()) == 2
    finally:
        jax.config.update("jax_enable_x64", True)
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxadapt: error: [tunable] observer_poles"), lines
    assert "float64" in lines[0] and "--float32" in lines[0]
    assert not (tmp_path / "t").exists()


def test_read_only_file_system(tmp_path, monkeypatch, capsys):
    """A real read-only mount (where this test may mount one: as root on Linux)."""
    ro = tmp_path / "ro"
    ro.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(ro)], capture_output=True).returncode:
        pytest.skip("cannot mount a read-only tmpfs here")
    try:
        _setup(tmp_path, {})
        monkeypatch.chdir(tmp_path)
        for command in (
            "simulate s.toml --out ro/r.npz",
            "simulate s.toml --out r.npz --plots ro/plots",
            "reproduce --out ro/rep",
            "sweep sweep.toml --out ro/o",
            "tune tune.toml --out ro/t",
        ):
            assert cli.main(command.split()) == 2, command
            err = capsys.readouterr().err
            assert "read-only file system" in err and err.startswith("jaxadapt: error: --"), err
    finally:
        subprocess.run(["umount", str(ro)], check=True)


@pytest.mark.parametrize("name", ["plainname", "run.data", "run.npz"])
def test_out_is_exactly_the_path_named(name, tmp_path, monkeypatch, capsys):
    """Whatever its suffix (issue 9, 1: np.savez appended .npz to the temporary name)."""
    _setup(tmp_path, {})
    monkeypatch.chdir(tmp_path)
    assert cli.main(["simulate", "s.toml", "--out", name]) == 0
    assert f"wrote {name}" in capsys.readouterr().out
    with np.load(tmp_path / name) as run:
        assert run["t"].shape == (11,) and run["y"].shape == (11, 2) and str(run["status"]) == "ok"
        np.testing.assert_allclose(run["y"][0], [0.5, -0.3])
    assert _hidden(tmp_path) == [] and not list(tmp_path.glob("*.npz.npz"))


def test_failed_write_leaves_no_temporary_and_keeps_the_old_file(tmp_path, monkeypatch, capsys):
    """A write that fails half-way (disk full) is a known failure: exit 1, one line,
    no temporary file, and the previous output untouched."""
    _setup(tmp_path, {"r.npz": "the previous good output"})
    monkeypatch.chdir(tmp_path)
    real = Path.write_bytes

    def disk_full(self, data):
        real(self, data[: len(data) // 2])
        raise OSError(28, "No space left on device", str(self))

    monkeypatch.setattr(Path, "write_bytes", disk_full)
    assert cli.main(["simulate", "s.toml", "--out", "r.npz"]) == 1
    err = capsys.readouterr().err
    assert err == "jaxadapt: error: simulate: r.npz: No space left on device\n"
    assert (tmp_path / "r.npz").read_text() == "the previous good output"
    assert _hidden(tmp_path) == []


def test_unexpected_error_is_one_line_and_debug_shows_the_traceback(tmp_path, monkeypatch, capsys):
    _setup(tmp_path, {})
    monkeypatch.chdir(tmp_path)

    def broken(scenario):
        raise ValueError("something inside\nbroke")

    monkeypatch.setattr("jaxadapt.run.run", broken)
    assert cli.main(["simulate", "s.toml", "--out", "r.npz"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "simulate failed in jaxadapt.cli._simulate: ValueError: something inside broke" in err and "--debug" in err
    with pytest.raises(ValueError, match="something inside"):
        cli.main(["--debug", "simulate", "s.toml", "--out", "r.npz"])
    with pytest.raises(ValueError, match="something inside"):
        cli.main(["simulate", "s.toml", "--out", "r.npz", "--debug"])
    assert not (tmp_path / "r.npz").exists()


def test_no_traceback_in_a_real_process(tmp_path):
    """The same as `test_bad_input`, through the installed entry point's module."""
    _setup(tmp_path, {"adir/": None})
    for args, words in (
        (["simulate", "adir", "--out", "r.npz"], "is a directory"),
        (["sweep", "sweep.toml", "--out", "o", "--devices", "-1"], "--devices"),
    ):
        p = subprocess.run(
            [sys.executable, "-m", "jaxadapt.cli", *args], capture_output=True, text=True, cwd=tmp_path, timeout=600
        )
        assert p.returncode == 2 and words in p.stderr and "Traceback" not in p.stderr, p.stderr


@pytest.mark.parametrize("platforms", ["cuda", "nonsense"])
def test_a_platform_jax_cannot_start_is_one_line(tmp_path, platforms):
    """`JAX_PLATFORMS` naming a platform this machine lacks: exit 2 and a line naming
    the variable (for cuda, jax's own failure was an empty AssertionError)."""
    _setup(tmp_path, {})
    env = {**os.environ, "JAX_PLATFORMS": platforms}
    p = subprocess.run(
        [sys.executable, "-m", "jaxadapt.cli", "simulate", "s.toml", "--out", "r.npz"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=env,
        timeout=300,
    )
    assert p.returncode == 2 and f"JAX_PLATFORMS='{platforms}'" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert not (tmp_path / "r.npz").exists()


@pytest.mark.parametrize(
    "variable, value, command",
    [
        ("JAX_ENABLE_X64", "maybe", ["simulate", "s.toml", "--out", "r.npz"]),
        ("JAX_NUM_CPU_DEVICES", "abc", ["sweep", "sweep.toml", "--out", "o", "--devices", "2"]),
    ],
)
def test_a_jax_variable_jax_cannot_read_is_one_line(tmp_path, variable, value, command):
    """A `JAX_*` value jax cannot parse: exit 2 and one line with the value, before any
    work (jax parses them on import, which printed its traceback while the package
    imported jax eagerly)."""
    _setup(tmp_path, {})
    env = {**os.environ, variable: value}
    p = subprocess.run(
        [sys.executable, "-m", "jaxadapt.cli", *command],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=env,
        timeout=300,
    )
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert p.stderr.count("\n") == 1 and p.stderr.startswith("jaxadapt: error: ") and repr(value)[1:-1] in p.stderr
    assert not (tmp_path / "r.npz").exists() and not (tmp_path / "o").exists()


def test_the_package_imports_jax_on_first_use():
    """`import jaxadapt` and its command line load no jax (so the command can report a
    bad `JAX_*` value or argument at once); every public name resolves to its
    definition, `simulate` the function, whichever module was imported first."""
    code = (
        "import sys, jaxadapt, jaxadapt.cli\n"
        "assert 'jax' not in sys.modules, 'jax imported'\n"
        "import jaxadapt.integrate, jaxadapt.assemble\n"
        "assert jaxadapt.simulate is jaxadapt.integrate.simulate\n"
        "for name in jaxadapt.__all__:\n"
        "    assert getattr(jaxadapt, name).__name__ == name, name\n"
        "assert {*jaxadapt.__all__, '__version__'} <= set(dir(jaxadapt)), dir(jaxadapt)\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr


def test_devices_wins_over_jax_num_cpu_devices(tmp_path):
    """`--devices 2` under the user's `JAX_NUM_CPU_DEVICES=1` runs on 2 devices, as it
    does under an `XLA_FLAGS` device count (jax's own count overrode both, and the
    command then said that only 1 device was available)."""
    _setup(tmp_path, {})
    env = {**os.environ, "JAX_NUM_CPU_DEVICES": "1", "JAXADAPT_CACHE": "0"}
    p = subprocess.Popen(
        [sys.executable, "-m", "jaxadapt.cli", "sweep", "sweep.toml", "--out", "o", "--devices", "2"],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        header = p.stdout.readline()  # printed before anything compiles
    finally:
        p.kill()
        p.communicate()
    assert "x 2 device(s)" in header, header


def test_interrupt_while_compiling_exits_cleanly(tmp_path):
    """Ctrl-C while a sweep's programs compile (an empty cache) ends the process at
    once with exit 130 and one line: it used to wait for the compile and then abort
    in XLA's teardown (SIGABRT, "terminate called ...")."""
    _setup(tmp_path, {})
    env = {**os.environ, "JAXADAPT_CACHE_DIR": str(tmp_path / "cache")}
    p = subprocess.Popen(
        [sys.executable, "-m", "jaxadapt.cli", "sweep", "sweep.toml", "--out", "o"],
        cwd=tmp_path,
        env=env,
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
    )
    seen = ""
    while "compiling" not in seen and p.poll() is None:  # tqdm's postfix while it compiles
        seen += p.stderr.read(1)
    p.send_signal(signal.SIGINT)
    err = seen + p.communicate(timeout=300)[1]
    assert p.returncode == 130, err
    assert "jaxadapt: interrupted" in err and "terminate" not in err and "Traceback" not in err, err


def test_interrupt_after_the_command_ends_the_process_without_a_traceback():
    """A Ctrl-C once the command has finished (in the exit handlers, jax's among them)
    ends the process by the signal; it used to print the handler's traceback."""
    script = (
        "import atexit, os, signal, time; from jaxadapt import cli; cli.main = lambda: 0;"
        "atexit.register(lambda: (os.kill(os.getpid(), signal.SIGINT), time.sleep(5)));"
        "cli.console()"
    )
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert p.returncode == -signal.SIGINT and p.stderr == "", p.stderr


def test_interrupted_prepare_does_not_wait_for_the_compiles(tmp_path, monkeypatch):
    """An interrupt in the main thread (here: in the draws, which run while the engine
    programs compile in a pool) leaves `Runner.prepare` at once; waiting for a compile
    delayed the exit by the compile's length."""
    import threading

    from jaxadapt.sweep.runner import Runner
    from jaxadapt.sweep.spec import load_spec

    _setup(tmp_path, {})
    spec = load_spec(tmp_path / "sweep.toml")
    runner = Runner(spec)
    release, finished = threading.Event(), threading.Event()

    class Slow:
        def compile(self):
            release.wait(30)
            finished.set()

    def interrupted(*_):
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "engine_program", lambda *_: (object(), None, ()))
    monkeypatch.setattr(runner, "engine_lowered", lambda *_: Slow())
    monkeypatch.setattr(runner, "draw", interrupted)
    try:
        with pytest.raises(KeyboardInterrupt):
            runner.prepare([(spec.cases[0], "adaptive")], [(spec.cases[0], [0])])
        assert not finished.is_set()  # left while the compile still ran
    finally:
        release.set()


def test_sweep_and_tune_use_every_core_by_default(monkeypatch):
    """Without --devices the host device count is the core count (issue 8, 3); a
    count the user set in XLA_FLAGS is kept; --devices N sets N."""
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    for command in ("sweep", "tune"):
        assert cli._host_devices(Namespace(command=command, devices=None)) is None
        assert os.environ["XLA_FLAGS"] == f"--xla_force_host_platform_device_count={os.cpu_count()}"
        monkeypatch.delenv("XLA_FLAGS")
    assert cli._host_devices(Namespace(command="simulate")) is None and "XLA_FLAGS" not in os.environ
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
    cli._host_devices(Namespace(command="sweep", devices=None))
    assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=1"
    cli._host_devices(Namespace(command="sweep", devices=1))
    assert os.environ["XLA_FLAGS"].endswith(" --xla_force_host_platform_device_count=1")
    code = (
        "import sys; from jaxadapt import cli; a = cli._parser().parse_args(['sweep', 'x', '--out', 'y']); "
        "cli._host_devices(a); import jax; print(len(jax.devices()))"
    )
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    p = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env={**env, "JAX_PLATFORMS": "cpu"}, timeout=600
    )
    assert p.stdout.strip() == str(os.cpu_count()), p.stderr


def test_sweep_asks_for_wide_vectors_on_avx512_only(monkeypatch):
    """`sweep` adds XLA's 512-bit vector width on an AVX-512 CPU, unless XLA_FLAGS sets
    a width; `tune` and `simulate` keep XLA's default."""
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    monkeypatch.setattr(cli, "_avx512", lambda: True)
    for command in ("tune", "simulate"):
        cli._wide_vectors(Namespace(command=command))
        assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=2"
    cli._wide_vectors(Namespace(command="sweep"))
    assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=2 --xla_cpu_prefer_vector_width=512"
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_prefer_vector_width=256")
    cli._wide_vectors(Namespace(command="sweep"))
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_prefer_vector_width=256"
    monkeypatch.delenv("XLA_FLAGS")
    monkeypatch.setattr(cli, "_avx512", lambda: False)
    cli._wide_vectors(Namespace(command="sweep"))
    assert "XLA_FLAGS" not in os.environ


def test_atomic_write_refuses_the_savez_pitfall(tmp_path):
    """np.savez(name) writes name + ".npz": atomic_write notices instead of renaming an empty file."""
    from jaxadapt.files import atomic_write

    with pytest.raises(RuntimeError, match="np.savez appends"):
        atomic_write(tmp_path / "plainname", lambda tmp: np.savez(tmp, x=np.zeros(3)))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "name, value, words",
    [
        ("XLA_FLAGS", "--xla_force_host_platform_device_count=0", "device_count must be a positive integer, got '0'"),
        ("XLA_FLAGS", "--xla_force_host_platform_device_count=two", "a positive integer, got 'two'"),
        ("JAX_NUM_CPU_DEVICES", "0", "JAX_NUM_CPU_DEVICES: must be a positive integer (or -1, jax's default)"),
    ],
)
def test_a_host_device_count_the_backend_cannot_start_with_is_named(name, value, words, monkeypatch):
    """Before: a count of 0 failed the backend's start ('Could not determine
    process_index', exit 1), and one that is no integer made XLA abort, printing its
    every flag."""
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.setenv(name, value)
    for command in ("simulate", "sweep"):
        assert words in cli._host_devices(Namespace(command=command, devices=None))
    monkeypatch.setenv(name, "-1" if name == "JAX_NUM_CPU_DEVICES" else "--xla_force_host_platform_device_count=2")
    assert cli._host_devices(Namespace(command="simulate")) is None
