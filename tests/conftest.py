import os

import jax
from hypothesis import HealthCheck, settings

jax.config.update("jax_enable_x64", True)

# property tests: a fixed, derandomised budget in CI; the full one with HYPOTHESIS_PROFILE=full
_common = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.register_profile("ci", max_examples=25, derandomize=True, database=None, **_common)
settings.register_profile("full", max_examples=2000, **_common)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
