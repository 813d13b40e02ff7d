import os
import tempfile

# compile faster, run slower: the tests' programs are compiled once and run briefly, so
# XLA's CPU backend skips LLVM's optimisation passes (about 1.3-1.5x less compile time).
# The last bits differ from an optimised build's (a sweep program's outputs do), so every
# comparison in the tests is made within this one setting or to a tolerance. Set before
# JAX starts, and inherited by the command-line subprocesses the tests launch. (Adding --xla_cpu_use_fusion_emitters=false saves more,
# but then a 1-device and a 2-device sweep no longer give the same bits.)
TEST_XLA_FLAGS = "--xla_backend_optimization_level=0"
os.environ["XLA_FLAGS"] = f"{TEST_XLA_FLAGS} {os.environ.get('XLA_FLAGS', '')}".strip()

import jax  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402

jax.config.update("jax_enable_x64", True)

# one persistent compilation cache for the test processes (pytest-xdist workers and the
# command-line subprocesses alike), outside the user's home: a program one worker
# compiled, the others load
os.environ.setdefault("JAXADAPT_CACHE_DIR", os.path.join(tempfile.gettempdir(), f"jaxadapt-test-cache-{os.getuid()}"))
import pytest  # noqa: E402

from jaxadapt.cache import cacheable_checks, enable_cache  # noqa: E402

enable_cache()


@pytest.fixture(scope="module")
def cacheable_programs():
    """The module's programs traced with equinox's checks as NaNs, so that they are
    stored in and loaded from the persistent cache (`jaxadapt.cache.cacheable_checks`:
    diffrax's save-time check is otherwise a host callback, which jax never caches).
    For modules that test no raised check: a failed one gives NaNs, which their value
    assertions see. `pytestmark = pytest.mark.usefixtures("cacheable_programs")`."""
    with cacheable_checks():
        yield


# property tests: a fixed, derandomised budget in CI; the full one with HYPOTHESIS_PROFILE=full
_common = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.register_profile("ci", max_examples=25, derandomize=True, database=None, **_common)
settings.register_profile("full", max_examples=2000, **_common)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


#: the modules in the order the workers take them: the one that starts subprocesses of its
#: own (three processes on two cores) first, then the heaviest (measured: compile and
#: tracing), so that pytest-xdist's whole-module scheduling ends with the light ones
#: filling the gaps (longest first) instead of one worker finishing a heavy module alone
FIRST = (
    "test_sweep_multihost.py",
    "test_engine.py",
    "test_sweep.py",
    "test_unroll.py",
    "test_adjoint.py",
    "test_tune.py",
    "test_docs.py",
    "test_grad.py",
    "test_cli_errors.py",
    "test_cli.py",
    "test_three_link_arm.py",
)


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(FIRST)))  # stable: the rest keep their order
