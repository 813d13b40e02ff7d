"""How the command line reports a failure, in one line: known failures get their
own message, anything else names the exception and where it was raised."""

import traceback
from pathlib import Path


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
    from .scenario import ScenarioError

    if isinstance(e, ScenarioError):
        return str(e), 2, True
    if _out_of_memory(e):
        return (f"{command}: ran out of memory ({_one_line(e, 160)}); shorten the run or save less often, or "
                "lower --memory-limit so that such runs are refused before they start"), 1, True
    if isinstance(e, OSError):
        name = f" {e.filename}:" if e.filename else ""
        return f"{command}:{name} {e.strerror or _one_line(e)}", 1, True
    return (f"{command} failed{_where(e)}: {type(e).__name__}: {_one_line(e)} "
            f"(run `jaxadapt --debug {command} ...` to see the traceback)"), 1, False
