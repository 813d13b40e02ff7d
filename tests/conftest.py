import os
import tempfile

import jax
from hypothesis import HealthCheck, settings

jax.config.update("jax_enable_x64", True)

# one persistent compilation cache for the test processes (pytest-xdist workers and the
# command-line subprocesses alike), outside the user's home: a program one worker
# compiled, the others load
os.environ.setdefault("JAXADAPT_CACHE_DIR", os.path.join(tempfile.gettempdir(), f"jaxadapt-test-cache-{os.getuid()}"))
from jaxadapt.cache import enable_cache  # noqa: E402

enable_cache()

# property tests: a fixed, derandomised budget in CI; the full one with HYPOTHESIS_PROFILE=full
_common = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.register_profile("ci", max_examples=25, derandomize=True, database=None, **_common)
settings.register_profile("full", max_examples=2000, **_common)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
