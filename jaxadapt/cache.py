"""JAX's persistent compilation cache for the `jaxadapt` command.

A second `jaxadapt simulate` (or sweep, tune, reproduce) of a scenario with the same
shapes loads its compiled programs from disk instead of compiling them again.

Where: `$JAXADAPT_CACHE_DIR` if set, else `$XDG_CACHE_HOME/jaxadapt/jax`, else
`~/.cache/jaxadapt/jax`. A `JAX_COMPILATION_CACHE_DIR` of the user's own wins over
all of these (jax reads it itself).
Off: `JAXADAPT_CACHE=0` (or `off`, `false`, `no`) in the environment, or
`jaxadapt --no-cache ...`; `1`, `on`, `true` or `yes` leave it on, another word is an
error. The directory may be deleted at any time; where the `filelock` package is
installed it is capped at `MAX_BYTES` (least recently used entries go first),
otherwise it grows (fig5.toml's programs take about 1 MB).

Every program is cached, however fast it compiled (`min_compile_time_secs = 0`):
a start-up is many small programs, each of which costs more to compile than to
load. The cache key is jax's own (the program, the jax/jaxlib version, the
compile options and the device), so a change of code or version simply misses;
but a one-device program on the CPU is keyed by its device's kind, not by the
host's topology (`_one_device_keys`), so that it loads whatever the host device
count (`--devices`) of the process that compiled it.

A sweep's engine programs and a scenario's solve are also kept traced
(`lowered_program`: `jax.export`, in `exported/` of the same directory, the
`MAX_EXPORTED` most recently used, a few hundred KB each), because tracing one takes
seconds. Their key is a digest of what
they are built from and of the source files they run, so an edit of the package or
of a plant's file traces afresh.
"""

import contextlib
import os
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import jax

ENV_SWITCH = "JAXADAPT_CACHE"
ENV_DIR = "JAXADAPT_CACHE_DIR"
OFF = ("0", "off", "false", "no")
ON = ("1", "on", "true", "yes")
#: the cache directory is kept below this size (bytes)
MAX_BYTES = 2 * 1024**3


def default_dir() -> Path:
    """The cache directory used when `JAXADAPT_CACHE_DIR` is not set."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "jaxadapt" / "jax"


def cache_dir() -> Path | None:
    """The directory `enable_cache` would use, or None when the cache is switched off."""
    if os.environ.get(ENV_SWITCH, "").strip().lower() in OFF:
        return None
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
    return Path(os.environ[ENV_DIR]).expanduser() if os.environ.get(ENV_DIR) else default_dir()


def switch_error() -> str | None:
    """A message naming `JAXADAPT_CACHE` when it holds neither an off nor an on word
    (a typo such as `JAXADAPT_CACHE=of` would otherwise leave the cache on), else None."""
    value = os.environ.get(ENV_SWITCH)
    if value is None or value.strip().lower() in ("", *OFF, *ON):
        return None
    return f"{ENV_SWITCH}: expected one of {', '.join(OFF)} (off) or {', '.join(ON)} (on), got {value!r}"


def enable_cache(enabled: bool = True) -> Path | None:
    """Switch on JAX's persistent compilation cache (before anything compiles).
    Returns the directory, or None when it is off (`enabled=False`, `JAXADAPT_CACHE=0`)
    or the directory cannot be created or written to (then everything still works,
    uncached, and stderr says so once)."""
    import jax

    path = cache_dir() if enabled else None
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):  # writable? (else jax warns at every program)
            pass
    except OSError as e:
        jax.config.update("jax_compilation_cache_dir", None)  # JAX_COMPILATION_CACHE_DIR's, if that was it
        print(
            f"jaxadapt: running without the compilation cache: cannot write to {path} ({e.strerror or e})",
            file=sys.stderr,
        )
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    _one_device_keys()
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)  # no size floor: small programs too
    try:  # jax's size cap (least recently used out) needs the filelock package
        import filelock  # noqa: F401

        jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    except ImportError:
        pass
    return path


def _one_device_keys() -> None:
    """Key a one-device CPU program by its device's kind instead of the host's topology.

    jax hashes the topology of the program's devices into the cache key, and on the
    CPU that holds the host device count (`--xla_force_host_platform_device_count`,
    which `jaxadapt sweep` and `tune` set to the cores): a draw, a design computation
    or a tuning block compiled by `jaxadapt sweep` then missed in `jaxadapt simulate`
    (one device) or `sweep --devices 1`, and compiled again. A one-device CPU program
    does not depend on how many host devices sit beside it (its compile options,
    hashed as before, name its device); programs of several devices keep jax's key.
    Where jax's internals are laid out otherwise, nothing changes."""
    try:
        from jax._src import cache_key
    except ImportError:  # pragma: no cover - another jax layout
        return
    original = getattr(cache_key, "_hash_accelerator_config", None)
    if original is None or getattr(original, "one_device_keys", False) or not hasattr(cache_key, "_hash_devices"):
        return

    def hash_config(hash_obj, devices) -> None:
        flat = list(devices.flat)
        if len(flat) == 1 and flat[0].platform == "cpu":
            cache_key._hash_devices(hash_obj, devices)
        else:
            original(hash_obj, devices)

    hash_config.one_device_keys = True
    cache_key._hash_accelerator_config = hash_config


@contextlib.contextmanager
def cacheable_checks():
    """Trace with equinox's run-time checks (`eqx.error_if`) turned into NaNs instead
    of host callbacks, so that the compiled program can be stored in the cache.

    JAX does not store programs with host callbacks, and diffrax checks its save
    times with `error_if` (a host callback whenever they are traced). Only for
    programs whose inputs are validated beforehand (a scenario's save grid is
    increasing and inside [t0, t1] by construction): a failed check then gives
    NaNs rather than an exception. Uses equinox's `EQX_ON_ERROR` setting (read at
    trace time from `equinox._errors`); without it, this does nothing.

    The traces of equinox's check and of `diffrax.diffeqsolve` are cached in the
    process (jit), so they are dropped on entry (to trace afresh, without callbacks)
    and on exit (so that no later solve in this process reuses a NaN-mode check)."""
    try:
        from equinox import _errors
    except ImportError:  # pragma: no cover - another equinox layout: no caching of such programs
        _errors = None
    if _errors is None or getattr(_errors, "EQX_ON_ERROR", None) != "raise":
        yield  # the user chose another setting (EQX_ON_ERROR=...): keep it
        return
    _evict_check_traces(_errors)
    _errors.EQX_ON_ERROR = "nan"
    try:
        yield
    finally:
        _errors.EQX_ON_ERROR = "raise"
        _evict_check_traces(_errors)


def _evict_check_traces(_errors) -> None:
    """Forget the in-process traces that embed equinox's check (see `cacheable_checks`)."""
    import diffrax

    for fn in (getattr(_errors, "branched_error_if_impl_jit", None), diffrax.diffeqsolve):
        clear = getattr(getattr(fn, "_cached", None), "clear_cache", None)
        if clear is not None:
            clear()


#: the exported programs' folder, inside the compilation cache's directory
EXPORTED = "exported"
#: the most recently used exported programs kept there
MAX_EXPORTED = 200


def lowered_program(fn, args, key) -> "jax.stages.Lowered":
    """`fn` (jitted) lowered for `args` (a pytree of `jax.ShapeDtypeStruct`), as a
    function of the flat leaves of `args`; call its compiled form with
    `jax.tree_util.tree_leaves(...)` of real arguments.

    With the compilation cache on, the lowered program is also stored with
    `jax.export` (in `EXPORTED/` of the cache's directory) under a digest of `key`
    (everything `fn` is built from), of the structure and shapes of `args`, of the
    versions of jax, jaxlib, equinox and diffrax, of the source of the jaxadapt
    package and of every class in `key` and `args`. A later process with the same
    digest loads it instead of tracing again (the trace of a sweep's engine program
    takes seconds; the compile is then a hit in the compilation cache)."""
    import hashlib

    import jax

    leaves, treedef = jax.tree_util.tree_flatten(args)
    flat = jax.jit(lambda *xs: fn(*jax.tree_util.tree_unflatten(treedef, xs)))
    folder = export_dir()
    if folder is None:
        return flat.lower(*leaves)
    h = hashlib.sha256()
    from .unroll import _Constants

    for part in (_versions(), _sources(key, args), str(treedef), _Constants(key)._key):
        h.update(part if isinstance(part, bytes) else repr(part).encode())
    for x in leaves:
        h.update(repr((x.shape, x.dtype.str, getattr(x, "sharding", None))).encode())
    path = folder / f"{h.hexdigest()}.jaxexport"
    try:
        exported = jax.export.deserialize(bytearray(path.read_bytes()))
        os.utime(path)  # recently used: kept by the pruning in `_store`
    except Exception:  # absent, unreadable or damaged: trace it (again)
        try:
            exported = jax.export.export(flat)(*leaves)
        except Exception:  # not exportable (a plant's host callback, say): lowered as usual, unstored
            return flat.lower(*leaves)
        _store(exported, path)
    return jax.jit(exported.call).lower(*leaves)


def storable_outputs(*classes) -> None:
    """Let `lowered_program` store programs whose outputs contain these NamedTuple
    classes (`jax.export` serialises only the pytree nodes registered with it; a
    program with another node in its output still runs, unstored)."""
    import jax

    for cls in classes:
        try:
            jax.export.register_namedtuple_serialization(cls, serialized_name=f"{cls.__module__}.{cls.__qualname__}")
        except ValueError:  # registered already
            pass


def _store(exported, path: Path) -> None:
    """Write `exported` at `path` atomically and prune the folder to the `MAX_EXPORTED`
    most recently used; a program that cannot be stored (no flatbuffers, an unwritable
    cache) still runs, traced in each process."""
    try:
        blob = exported.serialize()
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_bytes(blob)
        os.replace(tmp, path)
        for old in sorted(path.parent.glob("*.jaxexport"), key=lambda f: f.stat().st_mtime)[:-MAX_EXPORTED]:
            old.unlink(missing_ok=True)  # programs of older code and settings
    except Exception:
        pass


def export_dir() -> Path | None:
    """Where `lowered_program` stores programs: EXPORTED/ in the compilation cache's
    directory, or None when the cache is off (or the run has several processes)."""
    import jax

    folder = jax.config.jax_compilation_cache_dir
    return Path(folder) / EXPORTED if folder and jax.process_count() == 1 else None


def _versions() -> tuple:
    import diffrax
    import equinox
    import jax
    import jaxlib

    return (jax.__version__, jaxlib.__version__, equinox.__version__, diffrax.__version__, jax.config.jax_enable_x64)


def _sources(*trees) -> bytes:
    """The source files of the jaxadapt package and of every class in `trees`."""
    import hashlib
    import inspect

    import jax

    files = set(Path(__file__).parent.rglob("*.py"))

    def visit(node):
        if isinstance(node, type):
            try:
                files.add(Path(inspect.getsourcefile(node)))
            except (TypeError, OSError):
                pass
        elif isinstance(node, tuple | list | dict):
            for x in node.values() if isinstance(node, dict) else node:
                visit(x)

    def classes(td):
        visit(td.node_data())
        for child in td.children():
            classes(child)

    for tree in trees:
        classes(jax.tree_util.tree_structure(tree))
    h = hashlib.sha256()
    for f in sorted(files):
        h.update(str(f).encode() + f.read_bytes())
    return h.digest()
