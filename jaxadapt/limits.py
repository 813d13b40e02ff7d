"""Resource guards checked when a file is validated, before any work starts.

The memory a run will hold (its save grid, a sweep's per-device batch and kept
trajectories, a tuning batch's checkpoints) is estimated from the file, and
anything above the limit is refused with the estimate and the limit in the
message. The limit is half the machine's physical memory; raise (or lower) it
with `jaxadapt --memory-limit GB ...` or the environment variable
`JAXADAPT_MEMORY_LIMIT_GB`.
"""

import os

from .scenario import ScenarioError

ENV = "JAXADAPT_MEMORY_LIMIT_GB"
GB = 1e9
#: float64 bytes
ITEM = 8
#: copies of a saved trajectory a single run holds at once (device buffer, host
#: copy, the masked arrays written to RUN.npz)
COPIES = 3


def machine_memory() -> int:
    """Physical memory in bytes (MemTotal of /proc/meminfo, else sysconf)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 16 * 10**9


def memory_limit() -> tuple[float, str]:
    """(limit in bytes, where it comes from)."""
    raw = os.environ.get(ENV)
    if raw:
        try:
            gb = float(raw)
        except ValueError:
            raise ScenarioError(f"{ENV}: expected a number of GB, got {raw!r}") from None
        if not (gb > 0 and gb < float("inf")):
            raise ScenarioError(f"{ENV}: must be a positive number of GB, got {raw!r}")
        return gb * GB, f"set by --memory-limit / {ENV}"
    return machine_memory() / 2, "half this machine's memory"


def check_memory(estimate: float, what: str, where: str) -> None:
    """Refuse `estimate` bytes (of `what`, caused by field(s) `where`) above the limit."""
    limit, source = memory_limit()
    if not estimate < limit:  # also refuses inf and nan
        raise ScenarioError(
            f"{where}: {what} needs about {estimate / GB:.3g} GB of memory, above the limit of "
            f"{limit / GB:.3g} GB ({source}); shorten the run, save less often, or raise the limit "
            f"with `jaxadapt --memory-limit GB ...`"
        )


def state_size(n: int, m: int, p: int, realisation: str) -> int:
    """Floats in one closed-loop state (closed_loop.ClosedLoopState: plant, observer, regulator)."""
    filters = (2 * m + n) * n * (n if realisation == "full" else 1)
    return p + n + 3 * n * m + filters


def trace_size(n: int, m: int) -> int:
    """Floats in one saved trace (metrics.trace_fn: y, u, e1, ||K||, margin, B_hat, G_hat, K)."""
    return 3 * m + 2 + 3 * n * m


def save_count(t1: float, save_dt: float, where: str) -> int:
    """Number of save times of 0, save_dt, ..., t1; refuses grids that overflow."""
    count = t1 / save_dt
    if not count < 1e15:  # beyond this, floats no longer resolve save_dt within t1
        raise ScenarioError(
            f"{where}: t1 / save_dt = {count:.3g} save times is not a usable grid (t1 = {t1!r}, save_dt = {save_dt!r})"
        )
    return int(count) + 2
