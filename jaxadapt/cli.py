"""The `jaxadapt` command: argument parsing only.

Errors never show a traceback: a bad file or output path is `jaxadapt: error:
...` with exit 2, an unexpected failure one line with exit 1 (`--debug` shows
the traceback).
"""

import argparse
import contextlib
import gc
import importlib.util
import mmap
import os
import signal
import sys

from .cache import enable_cache, switch_error
from .errors import describe
from .machine import OWN_XLA_FLAGS, cpu


def _warn(scenario_warnings):
    for w in scenario_warnings:
        print(f"jaxadapt: warning: {w}", file=sys.stderr)


def _simulate(args):
    from .files import check_dir, check_file
    from .run import run, save_npz
    from .scenario import load

    scenario = load(args.scenario)
    check_file(args.out, "--out", inputs=[args.scenario])
    if args.plots is not None:  # an empty --plots is refused, not taken for no plots
        from . import plots

        check_dir(args.plots, "--plots", files=[f"{name}.png" for name in plots.FIGURES])
    _warn(scenario.warnings)
    print(f"simulating {args.scenario} to t1 = {scenario.ts[-1]:g} s ...", flush=True)
    result = run(scenario)
    save_npz(args.out, result, {"A_m": scenario.design.A_m, "G0": scenario.design.G0})
    s = result.summary.as_row()
    print(
        f"status {s['status']}; final max|y| {s['final_max_abs_y']:.3g}; settling time {s['settling_time']:.3g} s; "
        f"peak |u| {s['peak_abs_u']:.3g}; wrote {args.out}"
    )
    if args.plots:
        from pathlib import Path

        Path(args.plots).mkdir(parents=True, exist_ok=True)
        for name, fn in plots.FIGURES.items():
            fn(result, scenario, Path(args.scenario).stem, Path(args.plots) / f"{name}.png")
        print(f"plots in {args.plots}")
    return 0 if s["status"] == "ok" else 3


def _reproduce(args):
    from .errors import OutputError
    from .files import check_dir
    from .reproduce import output_files, reproduce
    from .sweep.store import MANIFEST

    out = check_dir(args.out, "--out", files=output_files())
    if (out / MANIFEST).exists():  # reproduce's summary.json would replace the sweep's
        raise OutputError(f"--out: {out} holds a sweep ({MANIFEST}); name another folder")
    summary = reproduce(args.out, progress=lambda msg: print(msg, flush=True))
    failed = [k for k, v in summary.items() if not v["settled"]]
    print(
        f"wrote figures and summary.json to {args.out}"
        + (f"; NOT settled: {failed}" if failed else "; every scenario settled")
    )
    return 0 if not failed else 3


def _common(top: bool) -> argparse.ArgumentParser:
    """Options accepted before or after the command (a subcommand's default must
    not overwrite the value given before it, hence SUPPRESS there)."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument(
        "--debug",
        action="store_true",
        default=False if top else argparse.SUPPRESS,
        help="show the traceback of an unexpected error",
    )
    p.add_argument(
        "--memory-limit",
        type=float,
        metavar="GB",
        default=None if top else argparse.SUPPRESS,
        help="memory a run may plan to use (default: half this machine's memory; also JAXADAPT_MEMORY_LIMIT_GB)",
    )
    p.add_argument(
        "--no-cache",
        action="store_true",
        default=False if top else argparse.SUPPRESS,
        help="do not use the persistent compilation cache (default: on, in $JAXADAPT_CACHE_DIR, else "
        "$XDG_CACHE_HOME/jaxadapt/jax, else ~/.cache/jaxadapt/jax; also JAXADAPT_CACHE=0)",
    )
    p.add_argument(
        "--float32",
        action="store_true",
        default=False if top else argparse.SUPPRESS,
        help="compute in float32 (default float64)",
    )
    return p


def _import_jax() -> str | None:
    """jax parses its `JAX_*` variables as it is imported (its backend starts later): a
    value it cannot read is an error message, not a traceback."""
    try:
        import jax  # noqa: F401
    except ValueError as e:  # "invalid truth value 'maybe' for environment 'JAX_ENABLE_X64'"
        return f"{e} (jax reads its JAX_* environment variables when it is imported)"
    return None


def _host_devices(args) -> str | None:
    """Before jax starts its backend: the host (CPU) device count. `sweep` and `tune`
    use one device per core unless `--devices N`, which also wins over the user's
    `XLA_FLAGS` count and `JAX_NUM_CPU_DEVICES`. Returns an error message or None
    (also for an `XLA_FLAGS` entry that is no XLA flag, which XLA would abort on)."""
    given = os.environ.get("XLA_FLAGS", "").split()
    for flag in given:
        if flag.startswith("-") and not flag.startswith("--xla_"):  # not checked: a quoted value's words
            return f"XLA_FLAGS: {flag!r} is not an XLA flag (they read --xla_NAME=VALUE)"
    if name := _unknown_xla_flag(given):
        return f"XLA_FLAGS: --{name} is not a flag of this jaxlib's XLA (a misspelt or retired name?)"
    if why := _bad_device_count(given):
        return why
    if args.command not in ("sweep", "tune"):
        return None
    cores = os.cpu_count() or 1
    n = getattr(args, "devices", None)
    if n is not None and n <= 0:
        return f"--devices: must be a positive integer, got {n}"
    flags = os.environ.get("XLA_FLAGS", "")
    if n is None and "xla_force_host_platform_device_count" in flags:
        return None  # the user's own setting
    count = min(n or cores, cores)
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={count}".strip()
    if n is not None and os.environ.get("JAX_NUM_CPU_DEVICES"):  # jax's own count, which wins over XLA_FLAGS'
        import jax

        with contextlib.suppress(RuntimeError):  # an in-process caller's backend has started
            jax.config.update("jax_num_cpu_devices", count)
    return None


def _bad_device_count(flags: list[str]) -> str | None:
    """A host device count (in `flags`, XLA_FLAGS' entries, or JAX_NUM_CPU_DEVICES) the
    CPU backend cannot start with (XLA aborts on a count that is no integer, printing its
    every flag; a count of 0 fails the backend's start)."""
    for flag in flags:
        if flag.startswith("--xla_force_host_platform_device_count="):
            value = flag.split("=", 1)[1]
            if not (value.isdigit() and int(value) > 0):
                return f"XLA_FLAGS: --xla_force_host_platform_device_count must be a positive integer, got {value!r}"
    value = os.environ.get("JAX_NUM_CPU_DEVICES", "").strip()
    with contextlib.suppress(ValueError):  # not an integer: jax's own message names it at import
        if value and (int(value) == 0 or int(value) < -1):
            return f"JAX_NUM_CPU_DEVICES: must be a positive integer (or -1, jax's default), got {value!r}"
    return None


def _unknown_xla_flag(flags: list[str]) -> str | None:
    """The first `--xla_NAME` of `flags` whose name appears nowhere in this jaxlib
    (XLA aborts on an unknown flag at start-up, with its own log line), or None.
    Every flag's name is a string constant of jaxlib's library, which is searched
    (memory-mapped, about 0.2 s) only for names the command does not set itself; None
    too where the library cannot be found or read. Lenient: a name the library holds
    for another purpose (a field of XLA's options that is no flag, such as
    xla_cpu_disable_slp_vectorizer) passes, and XLA's own check still stops it."""
    names = [f[2:].split("=", 1)[0] for f in flags if f.startswith("--xla_")]
    names = [n for n in dict.fromkeys(names) if n not in OWN_XLA_FLAGS]
    spec = importlib.util.find_spec("jaxlib") if names else None
    if spec is None or not spec.submodule_search_locations:
        return None
    try:
        with open(os.path.join(spec.submodule_search_locations[0], "libjax_common.so"), "rb") as f:
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as library:
                return next((n for n in names if library.find(b"\0" + n.encode() + b"\0") < 0), None)
    except (OSError, ValueError):
        return None


def _wide_vectors(args) -> None:
    """Before jax starts its backend: on a CPU with AVX-512, `sweep` lets XLA's CPU code
    use 512-bit vectors (XLA's default is 256) unless XLA_FLAGS sets the width. The
    batch engine's arithmetic is per lane, so its rows are the same bits at either
    width (all 20,000 of perturb30: the same rollouts.csv); a perturb30 sweep took 6-9 %
    less wall time (docs/sweeps.md). Not for `tune`, whose matrix products (the vmap
    layout) change in their last bits with the width."""
    flags = os.environ.get("XLA_FLAGS", "")
    if args.command != "sweep" or "xla_cpu_prefer_vector_width" in flags or not _avx512():
        return
    os.environ["XLA_FLAGS"] = f"{flags} --xla_cpu_prefer_vector_width=512".strip()


def _avx512() -> bool:
    return "avx512f" in cpu()[1]


class _Version(argparse.Action):
    """`--version`: the versions a bug report needs, read from the installed packages'
    metadata on demand (importing them would take a second)."""

    PACKAGES = ("jaxadapt", "jax", "jaxlib", "diffrax", "equinox", "optax")

    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, help="print the versions and exit")

    def __call__(self, parser, namespace, values, option_string=None):
        from importlib.metadata import version

        print(", ".join(f"{name} {version(name)}" for name in self.PACKAGES))
        parser.exit()


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxadapt",
        description="Adaptive observer-based output-feedback regulation, in JAX.",
        parents=[_common(True)],
    )
    parser.add_argument("--version", action=_Version)
    sub = parser.add_subparsers(dest="command", required=True)
    common = [_common(False)]
    p = sub.add_parser("simulate", help="simulate one scenario file", parents=common)
    p.add_argument("scenario", help='scenario file (TOML; README, "Scenario files")')
    p.add_argument("--out", required=True, help="the .npz file to write (exactly this path, whatever its suffix)")
    p.add_argument("--plots", help="folder for PNG plots")
    p.set_defaults(func=_simulate)
    p = sub.add_parser("reproduce", help="the paper's Section 4: figures and summary.json", parents=common)
    p.add_argument("--out", default="reproduce", help="output folder (default: ./reproduce)")
    p.set_defaults(func=_reproduce)
    for name, module, helptext, doc, writes in (
        ("sweep", "sweep.cli", "batch Monte-Carlo sweep", "sweeps", "rollouts.csv, summary.json, plots/"),
        ("tune", "tune.cli", "gradient-based tuning", "tuning", "tuned.toml, history.csv, loss.png, validation.md"),
    ):
        p = sub.add_parser(name, help=helptext, parents=common)
        p.add_argument("file", help=f"{name} file (TOML; docs/{doc}.md)")
        p.add_argument("--out", required=True, help=f"output folder ({writes})")
        p.add_argument(
            "--resume",
            action="store_true",
            help="go on with an interrupted run in --out (refused if the file's settings changed)",
        )
        p.add_argument(
            "--devices",
            type=int,
            default=None,
            help="devices to shard over (default: all; on the CPU one per core)",
        )
        if name == "sweep":
            p.add_argument(
                "--engine",
                choices=("unrolled", "diffrax"),
                default=None,
                help='the batch engine (default: the file\'s [sweep] engine, else "unrolled"); '
                '"diffrax" is the jax.vmap(simulate) reference path',
            )
        p.set_defaults(func=lambda a, module=module: __import__(f"jaxadapt.{module}", fromlist=["main"]).main(a))
    return parser


def _check_devices(args) -> str | None:
    """After the backend started: `--devices` no more than the devices there are
    (on the CPU: no more than the cores)."""
    import jax

    n = getattr(args, "devices", None)
    try:
        have = len(jax.devices())
    except (RuntimeError, AssertionError) as e:  # jax asserts where no platform of the list started
        if not (platforms := os.environ.get("JAX_PLATFORMS")):
            raise
        why = str(e).split(" (set JAX_PLATFORMS", 1)[0] or "none of them is available"
        return f"JAX_PLATFORMS={platforms!r}: jax could not start it ({why}); unset it, or set JAX_PLATFORMS=cpu"
    if jax.default_backend() == "cpu":
        have = min(have, os.cpu_count() or 1)
    if n is not None and n > have:
        return f"--devices: {n} is more than the {have} {jax.default_backend()} device(s) available"
    return None


def main(argv=None) -> int:
    saved = {k: os.environ.get(k) for k in ("XLA_FLAGS", "JAXADAPT_MEMORY_LIMIT_GB")}
    try:
        return _main(argv)
    finally:  # an in-process caller (tests) keeps its environment; the backend has started by now
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def console() -> None:
    """The `jaxadapt` command: `main`, and after an interrupt or an error an exit that
    does not wait for work in flight in other threads (a compile: waiting delayed the
    exit, and tearing XLA down beside it aborted the process). Results are written
    atomically, so nothing half-written is left behind. Once `main` has returned, a
    Ctrl-C ends the process at once (jax's exit handlers would print its traceback)."""
    # tracing allocates millions of short-lived objects beside jax's large heap: rarer
    # collections cut a cold sweep's trace by about a sixth (docs/sweeps.md)
    gc.set_threshold(10_000, 50, 50)
    code = main()
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    if code != 0:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


def _main(argv) -> int:
    args = _parser().parse_args(argv)
    if args.memory_limit is not None:
        if not (0 < args.memory_limit < float("inf")):
            print(
                f"jaxadapt: error: --memory-limit: must be a positive number of GB, got {args.memory_limit}",
                file=sys.stderr,
            )
            return 2
        os.environ["JAXADAPT_MEMORY_LIMIT_GB"] = repr(args.memory_limit)
    message = switch_error() or _import_jax() or _host_devices(args)
    if message:
        print(f"jaxadapt: error: {message}", file=sys.stderr)
        return 2
    _wide_vectors(args)
    try:
        import jax

        jax.config.update("jax_enable_x64", not args.float32)
        enable_cache(not args.no_cache)
        message = _check_devices(args)
        if message:
            print(f"jaxadapt: error: {message}", file=sys.stderr)
            return 2
        return args.func(args)
    except KeyboardInterrupt:
        print("jaxadapt: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        message, code, known = describe(e, args.command)
        if args.debug and not (known and code == 2):
            raise
        print(f"jaxadapt: error: {message}", file=sys.stderr)
        return code


if __name__ == "__main__":
    console()
