"""The errors a user's input can raise, and how the command line reports a failure in
one line: known failures get their own message, anything else names the exception
and where it was raised.

    ConfigError              an input is invalid; the message names the field or option
    +-- ScenarioError        a scenario file (`jaxadapt.load`, `from_dict`)
    +-- SweepFileError       a sweep file (`jaxadapt.sweep.load_spec`, `from_spec_dict`)
    +-- TuneFileError        a tune file (`jaxadapt.tune.load_problem`)
    +-- OutputError          an output path that cannot be written
    +-- ResumeError          an output folder that holds another sweep, or one not resumed
    +-- CheckpointError      a tuning folder's checkpoint that is refused

The command line reports every `ConfigError` as `jaxadapt: error: ...` with exit 2.
"""

import functools
import traceback
from pathlib import Path


class ConfigError(ValueError):
    """An input is invalid; the message names the field (`[section] key`) or option."""


class ScenarioError(ConfigError):
    """A scenario file is invalid."""


class SweepFileError(ConfigError):
    """A sweep file (or the scenario it builds) is invalid."""


class TuneFileError(ConfigError):
    """A tune file (or its base scenario) is invalid."""


class OutputError(ConfigError):
    """An output path cannot be written; the message names the option."""


class ResumeError(ConfigError):
    """The output folder holds a different sweep (or one not asked to be resumed)."""


class CheckpointError(ConfigError):
    """A tuning folder's checkpoint is refused (another problem, or not asked to resume)."""


def raises(kind: type[ConfigError]):
    """Decorate a file kind's loader: any ConfigError from inside it (a shared helper's,
    or a nested scenario's) leaves it as `kind`, with the same message."""

    def wrap(fn):
        @functools.wraps(fn)
        def inner(*args, **kwargs):
            try:
                return fn(*args, **kwargs)
            except ConfigError as e:
                if isinstance(e, kind):
                    raise
                raise kind(str(e)) from None

        return inner

    return wrap


def _one_line(e: BaseException, limit: int = 300) -> str:
    text = " ".join(str(e).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _where(e: BaseException) -> str:
    """The innermost frame of jaxadapt's own code, as `module.function`."""
    package = Path(__file__).resolve().parent
    frames = [f for f in traceback.extract_tb(e.__traceback__) if Path(f.filename).resolve().is_relative_to(package)]
    if not frames:
        return ""
    f = frames[-1]
    module = ".".join(Path(f.filename).resolve().relative_to(package.parent).with_suffix("").parts)
    return f" in {module}.{f.name}"


def _out_of_memory(e: BaseException) -> bool:
    return isinstance(e, MemoryError) or any(s in str(e) for s in ("RESOURCE_EXHAUSTED", "Out of memory"))


def describe(e: BaseException, command: str) -> tuple[str, int, bool]:
    """(message, exit code, known) for an exception that ended `jaxadapt COMMAND`."""
    if isinstance(e, ConfigError):
        return str(e), 2, True
    if _out_of_memory(e):
        return (
            (
                f"{command}: ran out of memory ({_one_line(e, 160)}); shorten the run or save less often, or "
                "lower --memory-limit so that such runs are refused before they start"
            ),
            1,
            True,
        )
    if isinstance(e, OSError):
        name = f" {e.filename}:" if e.filename else ""
        return f"{command}:{name} {e.strerror or _one_line(e)}", 1, True
    return (
        (
            f"{command} failed{_where(e)}: {type(e).__name__}: {_one_line(e)} "
            f"(run `jaxadapt --debug {command} ...` to see the traceback)"
        ),
        1,
        False,
    )
