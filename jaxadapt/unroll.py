"""A faster layout of the same per-rollout code: unrolled arithmetic on batch-last rows.

performance.md: on the CPU, a batch of this closed loop runs about 5x faster when
every small matrix product is unrolled into multiply-adds on `(N,)` vectors (one
vector per state entry, the batch last) than as a vmapped per-rollout function of
small matmuls. This module obtains that form from the *one* vector field, at trace
time, instead of writing the equations a second time:

1. trace the per-rollout function to a jaxpr (`jax.make_jaxpr`);
2. re-evaluate the jaxpr with every array replaced by a numpy object array whose
   entries are `(N,)` jax arrays (batched), `()` jax arrays (unbatched, traced) or
   numpy scalars (known constants). `dot_general` becomes unrolled multiply-adds,
   elementwise primitives stay elementwise, and reshapes, slices, transposes and
   concatenations are object-array manipulations that cost nothing at run time.
   Products and sums with known zeros and ones are skipped (the structural zeros
   of A, C, the identity blocks, the Faddeev-LeVerrier matrices);
3. hook it in as the batching rule (`jax.custom_batching.custom_vmap`), so that
   `jax.vmap` of a function that calls it uses the fast form, with a `custom_jvp`
   whose tangents come from the plain function (gradients keep the plain path).

Exact up to rounding order: 0 * x is dropped (so a non-finite x times a known zero
gives 0, not NaN); everything else is the same arithmetic, summed in index order.

**Supported primitives:** elementwise arithmetic and comparisons, `dot_general`,
`reduce_sum/max/min`, broadcasts, reshapes, slices (static), transposes, `rev`,
`concatenate`, `stack`, `split`, `iota`, and nested `jit` / `custom_jvp_call` /
`custom_vjp_call` / `checkpoint` (evaluated through their bodies). Anything else
(control flow, gathers) raises `NotImplementedError` naming the primitive: use the
plain vmapped function there.
"""

from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend import core as jcore

ELEMENTWISE = frozenset(
    """add sub mul div neg max min pow integer_pow sqrt rsqrt cbrt exp exp2 log log1p expm1
    sin cos tan asin acos atan atan2 sinh cosh tanh asinh acosh atanh logistic abs sign floor
    ceil round nextafter rem square erf erfc erf_inv lgamma digamma is_finite eq ne ge gt le lt
    and or not xor select_n clamp convert_element_type copy copy_p reduce_precision""".split()
)
#: elementwise primitives folded with numpy when every operand is a known constant
#: (exact IEEE operations, so folding gives the same bits as XLA would)
_NUMPY_FOLD = {
    "add": np.add, "sub": np.subtract, "mul": np.multiply, "div": np.divide, "neg": np.negative,
    "max": np.maximum, "min": np.minimum, "sqrt": np.sqrt, "abs": np.abs, "eq": np.equal,
    "ne": np.not_equal, "ge": np.greater_equal, "gt": np.greater, "le": np.less_equal, "lt": np.less,
    "and": np.logical_and, "or": np.logical_or, "not": np.logical_not,
}  # fmt: skip
_CALLS = {"jit": "jaxpr", "closed_call": "call_jaxpr", "core_call": "call_jaxpr", "checkpoint": "jaxpr",
          "remat": "jaxpr", "custom_jvp_call": "call_jaxpr", "custom_vjp_call": "call_jaxpr",
          "custom_vmap_call": "call"}  # fmt: skip


# ---------------------------------------------------------------- entries of object arrays


def _is_const(v) -> bool:
    return isinstance(v, np.generic)


def _is_value(v, x) -> bool:
    return _is_const(v) and v.dtype.kind in "fiub" and v == x


def _const(value, dtype) -> np.generic:
    return np.asarray(value, dtype)[()]


def _lift(v, dtype, shape):
    """An entry as a jax array of `shape` () or (N,) and `dtype`."""
    if _is_const(v):
        return jnp.full(shape, v, dtype)
    v = v.astype(dtype) if v.dtype != dtype else v
    return v if v.shape == shape else jnp.broadcast_to(v, shape)


def _shape(entries) -> tuple:
    """() unless some entry is batched, then (N,)."""
    for v in entries:
        if not _is_const(v) and v.ndim == 1:
            return v.shape
    return ()


def _apply(prim, params, vals, in_dtypes, out_dtype):
    """One elementwise primitive on entries, with constant folding and the exact
    identities x * 0 = 0, x * 1 = x, x + 0 = x, x - 0 = x, 0 / x = 0, x / 1 = x."""
    name = prim.name
    if all(_is_const(v) for v in vals):
        fold = _NUMPY_FOLD.get(name)
        if fold is not None:
            return _const(fold(*[np.asarray(v, d) for v, d in zip(vals, in_dtypes)]), out_dtype)
        if name == "convert_element_type":
            return _const(vals[0], out_dtype)
        if name == "select_n":
            return _const(vals[1 + int(vals[0])], out_dtype)
        with jax.ensure_compile_time_eval():
            out = prim.bind(*[jnp.asarray(v, d) for v, d in zip(vals, in_dtypes)], **params)
        return _const(np.asarray(out), out_dtype)
    if name in ("mul", "add", "sub", "div") and np.dtype(out_dtype).kind == "f":
        a, b = vals
        if name == "mul":
            if _is_value(a, 0) or _is_value(b, 0):
                return _const(0, out_dtype)
            if _is_value(a, 1):
                return b
            if _is_value(b, 1):
                return a
            if _is_value(a, -1):
                return -b
            if _is_value(b, -1):
                return -a
        elif name == "add":
            if _is_value(a, 0):
                return b
            if _is_value(b, 0):
                return a
        elif name == "sub":
            if _is_value(b, 0):
                return a
            if _is_value(a, 0):
                return -b
        elif name == "div":
            if _is_value(a, 0):
                return _const(0, out_dtype)
            if _is_value(b, 1):
                return a
    if name == "neg":
        return -vals[0]
    if name == "convert_element_type" and vals[0].dtype == out_dtype:
        return vals[0]
    if name == "select_n" and _is_const(vals[0]):
        return vals[1 + int(vals[0])]
    shape = _shape(vals)
    return prim.bind(*[_lift(v, d, shape) for v, d in zip(vals, in_dtypes)], **params)


def _sum(terms, dtype):
    """Sum of entries in index order, skipping known zeros and folding constants."""
    acc = None
    for t in terms:
        if _is_value(t, 0):
            continue
        acc = t if acc is None else _apply(lax.add_p, {}, (acc, t), (dtype, dtype), dtype)
    return _const(0, dtype) if acc is None else acc


def _obj(shape) -> np.ndarray:
    return np.empty(shape, dtype=object)


# ---------------------------------------------------------------- arrays <-> object arrays


def to_rows(x, batched: bool, n: int | None = None) -> np.ndarray:
    """An array as an object array of entries; a batched `x` has its batch axis last."""
    if not isinstance(x, jax.core.Tracer) and not batched:
        x = np.asarray(x)
        out = _obj(x.shape)
        for idx in np.ndindex(x.shape):
            out[idx] = x[idx]
        return out
    shape = x.shape[:-1] if batched else x.shape
    flat = x.reshape((-1, x.shape[-1]) if batched else (-1,))
    out = _obj((int(np.prod(shape, dtype=int)),))
    for i in range(out.shape[0]):
        out[i] = flat[i]
    return out.reshape(shape)


def from_rows(entries: np.ndarray, dtype, n: int) -> jax.Array:
    """An object array of entries as one array with the batch axis last, `(*shape, n)`."""
    flat = [_lift(v, dtype, (n,)) for v in entries.reshape(-1)]
    if not flat:
        return jnp.zeros((*entries.shape, n), dtype)
    return jnp.stack(flat).reshape((*entries.shape, n))


# ---------------------------------------------------------------- the interpreter


def _dot_general(lhs, rhs, params, dtype):
    (lc, rc), (lb, rb) = params["dimension_numbers"]
    lf = [d for d in range(lhs.ndim) if d not in lc and d not in lb]
    rf = [d for d in range(rhs.ndim) if d not in rc and d not in rb]
    bshape = [lhs.shape[d] for d in lb]
    lfs, rfs = [lhs.shape[d] for d in lf], [rhs.shape[d] for d in rf]
    k = int(np.prod([lhs.shape[d] for d in lc], dtype=int))
    B, F1, F2 = int(np.prod(bshape, dtype=int)), int(np.prod(lfs, dtype=int)), int(np.prod(rfs, dtype=int))
    L = lhs.transpose([*lb, *lf, *lc]).reshape(B, F1, k)
    R = rhs.transpose([*rb, *rf, *rc]).reshape(B, F2, k)
    out = _obj((B, F1, F2))
    mul = lambda a, b: _apply(lax.mul_p, {}, (a, b), (dtype, dtype), dtype)  # noqa: E731
    for b in range(B):
        for i in range(F1):
            for j in range(F2):
                out[b, i, j] = _sum((mul(L[b, i, q], R[b, j, q]) for q in range(k)), dtype)
    return out.reshape((*bshape, *lfs, *rfs))


def _reduce(x, axes, combine, dtype):
    keep = [d for d in range(x.ndim) if d not in axes]
    xt = x.transpose([*keep, *axes]).reshape(*[x.shape[d] for d in keep], -1)
    out = _obj(xt.shape[:-1])
    for idx in np.ndindex(out.shape):
        out[idx] = combine(list(xt[idx]), dtype)
    return out


def _combine_with(prim):
    def combine(terms, dtype):
        acc = terms[0]
        for t in terms[1:]:
            acc = _apply(prim, {}, (acc, t), (dtype, dtype), dtype)
        return acc

    return combine


def _elementwise(eqn, ins):
    out_aval = eqn.outvars[0].aval
    shape = out_aval.shape
    ins = [np.broadcast_to(x, shape) for x in ins]  # clamp takes scalar bounds
    in_dtypes = [v.aval.dtype for v in eqn.invars]
    out = _obj(shape)
    for idx in np.ndindex(shape):
        out[idx] = _apply(eqn.primitive, eqn.params, [x[idx] for x in ins], in_dtypes, out_aval.dtype)
    return out


def _broadcast_in_dim(x, shape, dims):
    expanded = [1] * len(shape)
    for src, dst in enumerate(dims):
        expanded[dst] = x.shape[src]
    return np.broadcast_to(x.reshape(expanded), shape)


def _rule(eqn, ins):
    """Outputs (a list of object arrays) of one equation."""
    name, p = eqn.primitive.name, eqn.params
    dtype = eqn.outvars[0].aval.dtype
    if name in ELEMENTWISE:
        return [_elementwise(eqn, ins)]
    if name in _CALLS:
        inner = p[_CALLS[name]]
        if isinstance(inner, jcore.ClosedJaxpr):
            consts = [to_rows(c, False) for c in inner.consts]
            return evaluate(inner.jaxpr, consts, ins)
        return evaluate(inner, [], ins)
    x = ins[0] if ins else None
    if name == "dot_general":
        return [_dot_general(ins[0], ins[1], p, dtype)]
    if name == "broadcast_in_dim":
        return [_broadcast_in_dim(x, p["shape"], p["broadcast_dimensions"])]
    if name == "reshape":
        if p.get("dimensions") is not None:
            x = x.transpose(p["dimensions"])
        return [x.reshape(p["new_sizes"])]
    if name == "squeeze":
        return [np.squeeze(x, axis=tuple(p["dimensions"]))]
    if name == "expand_dims":
        return [np.expand_dims(x, tuple(p["dimensions"]))]
    if name == "transpose":
        return [x.transpose(p["permutation"])]
    if name == "rev":
        return [np.flip(x, axis=tuple(p["dimensions"]))]
    if name == "slice":
        strides = p["strides"] or (1,) * x.ndim
        return [x[tuple(slice(a, b, s) for a, b, s in zip(p["start_indices"], p["limit_indices"], strides))]]
    if name == "dynamic_slice":
        starts = ins[1 : 1 + x.ndim]
        if not all(s.shape == () and _is_const(s[()]) for s in starts):
            raise NotImplementedError("unroll: dynamic_slice needs indices known at trace time")
        idx = [min(max(int(s[()]), 0), d - k) for s, d, k in zip(starts, x.shape, p["slice_sizes"])]
        return [x[tuple(slice(i, i + k) for i, k in zip(idx, p["slice_sizes"]))]]
    if name == "concatenate":
        return [np.concatenate(ins, axis=p["dimension"])]
    if name == "stack":
        return [np.stack(ins, axis=p["axis"])]
    if name == "split":
        return list(np.split(x, np.cumsum(p["sizes"])[:-1], axis=p["axis"]))
    if name == "iota":
        shape, dim = p["shape"], p["dimension"]
        values = np.arange(shape[dim], dtype=p["dtype"]).reshape([-1 if d == dim else 1 for d in range(len(shape))])
        return [to_rows(np.broadcast_to(values, shape), False)]
    if name == "reduce_sum":
        return [_reduce(x, tuple(p["axes"]), _sum, dtype)]
    if name in ("reduce_max", "reduce_min"):
        return [_reduce(x, tuple(p["axes"]), _combine_with(lax.max_p if name == "reduce_max" else lax.min_p), dtype)]
    raise NotImplementedError(f"unroll: primitive {name!r} is not supported; use the plain vmapped function")


def evaluate(jaxpr: jcore.Jaxpr, consts: Sequence[np.ndarray], args: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Evaluate `jaxpr` on object arrays of entries (see the module docstring)."""
    env = {}

    def read(v):
        if isinstance(v, jcore.Literal):
            return to_rows(np.asarray(v.val, v.aval.dtype), False)
        return env[v]

    for v, x in zip(jaxpr.constvars, consts):
        env[v] = x
    for v, x in zip(jaxpr.invars, args):
        env[v] = x
    for eqn in jaxpr.eqns:
        outs = _rule(eqn, [read(v) for v in eqn.invars])
        for v, o in zip(eqn.outvars, outs):
            if not isinstance(v, jcore.DropVar):
                assert o.shape == tuple(v.aval.shape), (eqn.primitive, o.shape, v.aval.shape)
                env[v] = o
    return [read(v) for v in jaxpr.outvars]


# ---------------------------------------------------------------- transforms


def batch_last(fn: Callable, in_batched: Sequence[bool], n: int) -> Callable:
    """`fn` (a per-rollout function of arrays) for a batch of `n`, in the unrolled form.

    The returned function takes the same arguments, those flagged in `in_batched`
    with a trailing batch axis of size `n`, and returns `fn`'s outputs (a pytree),
    every leaf with a trailing batch axis. What `fn` closes over is a known constant
    (if concrete) and never batched."""

    def batched_fn(*args):
        avals = [
            jax.ShapeDtypeStruct(a.shape[:-1] if b else jnp.shape(a), jnp.result_type(a))
            for a, b in zip(args, in_batched)
        ]
        closed, out_shape = jax.make_jaxpr(fn, return_shape=True)(*avals)
        consts = [to_rows(c, False) for c in closed.consts]
        ins = [to_rows(a, b) for a, b in zip(args, in_batched)]
        outs = evaluate(closed.jaxpr, consts, ins)
        flat = [from_rows(o, v.aval.dtype, n) for o, v in zip(outs, closed.jaxpr.outvars)]
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(out_shape), flat)

    return batched_fn


def unrolled_vmap(fn: Callable) -> Callable:
    """`fn` (a function of arrays) with the unrolled batch-last form as its vmap rule.

    Unbatched, it is `fn`. Under `jax.vmap` the rule moves batch axes last, runs
    `batch_last(fn, ...)` and moves them back. Tangents (forward and reverse mode)
    are those of the plain `fn`."""
    fast = jax.custom_batching.custom_vmap(fn)

    @fast.def_vmap
    def rule(axis_size, in_batched, *args):
        last = [jnp.moveaxis(a, 0, -1) if b else a for a, b in zip(args, in_batched)]
        outs = batch_last(fn, in_batched, axis_size)(*last)
        outs = jax.tree_util.tree_map(lambda o: jnp.moveaxis(o, -1, 0), outs)
        return outs, jax.tree_util.tree_map(lambda _: True, outs)

    wrapped = jax.custom_jvp(fast)

    @wrapped.defjvp
    def jvp(primals, tangents):
        return fast(*primals), jax.jvp(fn, primals, tangents)[1]

    return wrapped


class _Constants:
    """Concrete leaves kept out of tracing (a static field), compared by value."""

    def __init__(self, tree):
        self.tree = tree
        leaves, treedef = jax.tree_util.tree_flatten(tree)
        self._key = (treedef, tuple(_leaf_key(x) for x in leaves))

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, _Constants) and self._key == other._key


def _leaf_key(x):
    if isinstance(x, np.ndarray | np.generic | jax.Array):
        x = np.asarray(x)
        return (x.shape, x.dtype.str, x.tobytes())
    return x


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


class Unrolled(eqx.Module):
    """A callable pytree `fn` (e.g. `loop.vector_field`) whose batched evaluation is
    unrolled: `jax.vmap(Unrolled(f))` computes what `jax.vmap(f)` does, faster.

    Leaves of `fn` that are concrete when `Unrolled(fn)` is built (design constants
    built outside `jit`) are kept as static known constants, whose zeros and ones are
    skipped at trace time; traced leaves (and the call's arguments) are passed to the
    fast form explicitly, so they may be batched."""

    dynamic: Callable
    constants: _Constants = eqx.field(static=True)

    def __init__(self, fn: Callable):
        dynamic, constants = eqx.partition(fn, lambda x: not _is_concrete(x))
        self.dynamic = dynamic
        self.constants = _Constants(constants)

    def __call__(self, *args):
        leaves, treedef = jax.tree_util.tree_flatten((self.dynamic, args))
        dynamic = [not _is_concrete(x) for x in leaves]
        constants = self.constants.tree

        def per_rollout(*dyn):
            it = iter(dyn)
            fn, a = jax.tree_util.tree_unflatten(treedef, [next(it) if d else x for x, d in zip(leaves, dynamic)])
            return eqx.combine(fn, constants)(*a)

        return unrolled_vmap(per_rollout)(*[x for x, d in zip(leaves, dynamic) if d])
