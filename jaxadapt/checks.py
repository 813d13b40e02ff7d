"""The value check of the public constructors and functions: what the file loader
refuses by field name, refused here by argument name, where the value is concrete
(inside `jit` or `grad`, as in a tuning step, a traced value is the caller's)."""

import jax
import numpy as np


def check(where: str, value, sign: int | None = None) -> None:
    """Refuse `value` unless its entries are real and finite, and, with `sign`,
    positive (1) or non-negative (0). `where` names it in the message."""
    if isinstance(value, jax.core.Tracer):
        return
    value = np.asarray(value)
    if np.iscomplexobj(value) or not np.issubdtype(value.dtype, np.number):
        raise ValueError(f"{where} must be real numbers, got {value!r}")
    if not np.all(np.isfinite(value)):
        raise ValueError(f"{where} must be finite, got {value}")
    if sign is not None and not np.all(value > 0 if sign else value >= 0):
        raise ValueError(f"{where} must be {'positive' if sign else 'non-negative'}, got {value}")
