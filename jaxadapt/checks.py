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


def arguments(where: str, *, finite: bool = True, batch: bool = False, **arrays: tuple) -> None:
    """Refuse arrays whose shapes disagree with their specs ("n n", "m n", ...), each
    letter one size across all of them (`arguments("f", A=(A, "n n"), C=(C, "m n"))`),
    and, with `finite`, concrete ones that are not real and finite (`check`). With
    `batch`, leading axes before the spec's are allowed (a batch of modules). A `where`
    ending in "." names fields (`Design.A`), any other arguments (`spr_pair: A_m`)."""
    sizes: dict[str, int] = {}
    for name, (value, spec) in arrays.items():
        name = f"{where}{name}" if where.endswith(".") else f"{where}: {name}"
        shape, dims, known = np.shape(value), spec.split(), dict(sizes)
        tail = shape[-len(dims) :] if batch else shape
        if len(tail) != len(dims) or any(sizes.setdefault(d, s) != s for d, s in zip(dims, tail)):
            want = ", ".join(str(known.get(d, d)) for d in dims)
            raise ValueError(f"{name} must have shape ({want}{',' * (len(dims) == 1)}), got {shape}")
        if finite:
            check(name, value)


def hurwitz(where: str, M) -> None:
    """Refuse a concrete matrix with an eigenvalue in the closed right half-plane."""
    check(where, M)
    if not isinstance(M, jax.core.Tracer) and (worst := np.max(np.linalg.eigvals(np.asarray(M)).real)) >= 0:
        raise ValueError(f"{where} must be Hurwitz, but has an eigenvalue with real part {worst:.4g}")


def positive_definite(where: str, M) -> None:
    """Refuse a concrete matrix that is not symmetric positive definite."""
    check(where, M)
    if not isinstance(M, jax.core.Tracer):
        M = np.asarray(M)
        if not (np.allclose(M, M.T, rtol=1e-12, atol=0) and np.all(np.linalg.eigvalsh(M) > 0)):
            raise ValueError(f"{where} must be symmetric positive definite")
