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

The batch integrator built on it is `jaxadapt.engine`.

Exact up to rounding: 0 * x is dropped (so a non-finite x times a known zero gives 0,
not NaN); the sine or cosine of a sum of two angles whose own sines or cosines are
taken too comes from the angle-sum identity (`_angle_sums`: fewer libm calls);
everything else is the same arithmetic, summed in index order.

**Supported primitives:** elementwise arithmetic and comparisons, `dot_general`,
`reduce_sum/max/min`, broadcasts, reshapes, slices (static), transposes, `rev`,
`concatenate`, `stack`, `split`, `iota`, `optimization_barrier` (a fusion boundary:
the rows are materialised), `scan` (unrolled: `jnp.polyval` uses it), and nested
`jit` / `custom_jvp_call` / `custom_vjp_call` / `checkpoint` (evaluated through
their bodies). Anything else (control flow, gathers, `jnp.linalg`) runs as itself on
its operands stacked batch-last, vmapped over the lanes (a LAPACK call one lane at a
time, `_calls_lapack`): slower than unrolled arithmetic, but whatever jax can vmap runs.
"""

import re
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend import core as jcore

ELEMENTWISE = frozenset(
    """add add_any sub mul div neg max min pow integer_pow sqrt rsqrt cbrt exp exp2 log log1p expm1
    sin cos tan asin acos atan atan2 sinh cosh tanh asinh acosh atanh logistic abs sign floor
    ceil round nextafter rem square erf erfc erf_inv lgamma digamma is_finite eq ne ge gt le lt
    and or not xor select_n clamp convert_element_type copy copy_p reduce_precision""".split()
)
#: elementwise primitives folded with numpy when every operand is a known constant
#: (exact IEEE operations, so folding gives the same bits as XLA would)
_NUMPY_FOLD = {
    "add": np.add,
    "add_any": np.add,
    "sub": np.subtract,
    "mul": np.multiply,
    "div": np.divide,
    "neg": np.negative,
    "max": np.maximum,
    "min": np.minimum,
    "sqrt": np.sqrt,
    "abs": np.abs,
    "eq": np.equal,
    "ne": np.not_equal,
    "ge": np.greater_equal,
    "gt": np.greater,
    "le": np.less_equal,
    "lt": np.less,
    "and": np.logical_and,
    "or": np.logical_or,
    "not": np.logical_not,
}
_CALLS = {
    "jit": "jaxpr",
    "closed_call": "call_jaxpr",
    "core_call": "call_jaxpr",
    "checkpoint": "jaxpr",
    "remat": "jaxpr",
    "custom_jvp_call": "call_jaxpr",
    "custom_vjp_call": "call_jaxpr",
    "custom_vmap_call": "call",
}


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
    if name == "add_any":
        name = "add"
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


def to_rows(x, batched: bool) -> np.ndarray:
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
    groups = _stack_rows(flat)
    if len(groups) > 1:  # materialise the groups: XLA would merge the concatenations
        groups = lax.optimization_barrier(groups)
    return (groups[0] if len(groups) == 1 else jnp.concatenate(groups)).reshape((*entries.shape, n))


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
    mul = lambda a, b: _apply(lax.mul_p, {"out_dtype": None}, (a, b), (dtype, dtype), dtype)  # noqa: E731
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


_REDUCTIONS = {"reduce_max": lax.max_p, "reduce_min": lax.min_p, "reduce_or": lax.or_p, "reduce_and": lax.and_p}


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


#: rows per stacked group when entries are materialised: XLA's CPU fusion gives up on
#: a concatenation of more than 8 operands (one loop per row instead of one loop)
GROUP = 8


def _stack_rows(rows):
    """Stack (n,) rows into one (k, n) array, group by group."""
    groups = [jnp.stack(rows[i : i + GROUP]) for i in range(0, len(rows), GROUP)]
    return groups


def _barrier(ins):
    """Materialise the traced entries behind `lax.optimization_barrier` (a fusion
    boundary); known constants stay known."""
    entries = [v for x in ins for v in x.reshape(-1) if not _is_const(v)]
    if not entries:
        return list(ins)
    n = _shape(entries)
    dtype = jnp.result_type(*entries)
    groups = lax.optimization_barrier(_stack_rows([_lift(v, dtype, n) for v in entries]))
    rows = iter([row for g in groups for row in g])
    outs = []
    for x in ins:
        out = _obj(x.shape)
        for idx in np.ndindex(x.shape):
            v = x[idx]
            out[idx] = v if _is_const(v) else next(rows).astype(v.dtype)
        outs.append(out)
    return outs


def _pad(x, value, config):
    """`lax.pad` (the transpose of a slice): low, high (either may be negative) and
    interior padding per axis."""
    shape = [lo + hi + d + max(d - 1, 0) * inner for d, (lo, hi, inner) in zip(x.shape, config)]
    out = _obj(shape)
    out.fill(value)
    for idx in np.ndindex(x.shape):
        pos = tuple(lo + i * (inner + 1) for i, (lo, _, inner) in zip(idx, config))
        if all(0 <= q < d for q, d in zip(pos, shape)):
            out[pos] = x[idx]
    return out


def _scan(p, ins):
    """`lax.scan`, unrolled: its body evaluated once per iteration."""
    body, nc, nk = p["jaxpr"], p["num_consts"], p["num_carry"]
    consts, carry, xs = ins[:nc], list(ins[nc : nc + nk]), ins[nc + nk :]
    inner = [to_rows(c, False) for c in body.consts]
    ys = []
    order = range(p["length"] - 1, -1, -1) if p["reverse"] else range(p["length"])
    for i in order:
        outs = evaluate(body.jaxpr, inner, [*consts, *carry, *[x[i] for x in xs]])
        carry, y = outs[:nk], outs[nk:]
        ys.append(y)
    if p["reverse"]:
        ys.reverse()
    stacked = [np.stack([y[k] for y in ys]) for k in range(len(ys[0]))] if ys and ys[0] else []
    return [*carry, *stacked]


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
    if name == "dynamic_slice" and all(_is_const(s[()]) for s in ins[1 : 1 + x.ndim]):
        starts = ins[1 : 1 + x.ndim]
        idx = [min(max(int(s[()]), 0), d - k) for s, d, k in zip(starts, x.shape, p["slice_sizes"])]
        return [x[tuple(slice(i, i + k) for i, k in zip(idx, p["slice_sizes"]))]]
    if name == "optimization_barrier":
        return _barrier(ins)
    if name == "concatenate":
        return [np.concatenate(ins, axis=p["dimension"])]
    if name == "stack":
        return [np.stack(ins, axis=p["axis"])]
    if name == "unstack":
        return [np.squeeze(np.take(x, [i], axis=p["axis"]), axis=p["axis"]) for i in range(x.shape[p["axis"]])]
    if name == "split":
        return list(np.split(x, np.cumsum(p["sizes"])[:-1], axis=p["axis"]))
    if name == "iota":
        shape, dim = p["shape"], p["dimension"]
        values = np.arange(shape[dim], dtype=p["dtype"]).reshape([-1 if d == dim else 1 for d in range(len(shape))])
        return [to_rows(np.broadcast_to(values, shape), False)]
    if name == "scan":
        return _scan(p, ins)
    if name == "pad":
        return [_pad(x, ins[1][()], p["padding_config"])]
    if name == "reduce_sum":
        return [_reduce(x, tuple(p["axes"]), _sum, dtype)]
    if name in _REDUCTIONS:
        return [_reduce(x, tuple(p["axes"]), _combine_with(_REDUCTIONS[name]), dtype)]
    return _vmapped(eqn, ins)


def _vmapped(eqn, ins):
    """Any other primitive (control flow, gathers, linear algebra): its operands stacked
    into batch-last arrays and the primitive vmapped over the lanes by its own batching
    rule, its outputs split into entries again. Correct for whatever jax can vmap, at
    the cost of the stacking; no entry of its outputs is a known constant."""
    prim = eqn.primitive
    dtypes = [v.aval.dtype for v in eqn.invars]

    def bind(*xs):
        out = prim.bind(*xs, **eqn.params)
        return list(out) if prim.multiple_results else [out]

    traced = [v for x in ins for v in x.reshape(-1) if not _is_const(v)]
    if not traced:  # every operand known: the outputs are known too
        with jax.ensure_compile_time_eval():
            outs = bind(*[x.astype(d) for x, d in zip(ins, dtypes)])
        return [to_rows(np.asarray(o), False) for o in outs]
    shape = _shape(traced)
    if shape == ():
        return [to_rows(o, False) for o in bind(*[_unbatched(x, d) for x, d in zip(ins, dtypes)])]
    batched = [any(not _is_const(v) and v.ndim == 1 for v in x.reshape(-1)) for x in ins]
    args = [from_rows(x, d, shape[0]) if b else _unbatched(x, d) for x, d, b in zip(ins, dtypes, batched)]
    axes = [-1 if b else None for b in batched]
    if not _calls_lapack(bind, args, axes):
        outs = jax.vmap(bind, in_axes=axes, out_axes=-1, axis_size=shape[0])(*args)
    else:  # one matrix at a time (see `_calls_lapack`)

        def one(lane):
            it = iter(lane)
            return bind(*[next(it) if b else a for a, b in zip(args, batched)])

        outs = lax.map(one, [jnp.moveaxis(a, -1, 0) for a, b in zip(args, batched) if b])
        outs = [jnp.moveaxis(o, 0, -1) for o in outs]
    return [to_rows(o, True) for o in outs]


def batched_lapack_calls(lowered: jax.stages.Lowered) -> list[str]:
    """The calls of a lowered program to jaxlib's CPU LAPACK kernels that take a batch
    of matrices (name and operand shape).

    Those kernels split a batch over XLA's intra-op thread pool and wait for the parts
    on the calling pool thread: a program with such a call, run on several devices (or
    from several threads) at once, can leave every pool thread waiting and hang
    (benchmarks/repro_thread_deadlock.py). A single matrix is solved in place."""
    calls = []
    for line in lowered.as_text().splitlines():
        if "custom_call @lapack_" not in line:
            continue
        operands = line.rsplit(" : (", 1)[1].split(") -> ")[0]
        for dims in re.findall(r"tensor<([0-9x]+)x[a-z]+[0-9]*>", operands):
            shape = [int(d) for d in dims.split("x")]
            if len(shape) > 2 and np.prod(shape[:-2]) > 1:
                calls.append(line.split("custom_call @")[1].split("(")[0] + f" {shape}")
    return calls


def _calls_lapack(bind, args, axes) -> bool:
    """Does the primitive, vmapped (over 2 lanes), make a batched LAPACK call
    (`batched_lapack_calls`)?"""
    shapes = [
        jax.ShapeDtypeStruct((*a.shape[:-1], 2) if ax is not None else a.shape, a.dtype) for a, ax in zip(args, axes)
    ]
    return bool(batched_lapack_calls(jax.jit(jax.vmap(bind, in_axes=axes, out_axes=-1)).lower(*shapes)))


def _unbatched(entries: np.ndarray, dtype) -> jax.Array:
    """An object array of unbatched entries (known or traced) as one array."""
    flat = [_lift(v, dtype, ()) for v in entries.reshape(-1)]
    return jnp.stack(flat).reshape(entries.shape) if flat else jnp.zeros(entries.shape, dtype)


def _angle_sums(jaxpr: jcore.Jaxpr) -> dict:
    """The sines and cosines of a sum or difference of two variables whose own sine or
    cosine the jaxpr takes as well: {id of the sin/cos equation: the add/sub equation}.

    By the angle-sum identity they cost no libm call of their own, since XLA computes
    the sine and cosine of one argument in one `sincos`: the arm's sin q1, sin(q1 + q2)
    and sin q2, cos q2 become two `sincos` instead of three calls (libm is 14-20 % of a
    sweep's time, docs/sweeps.md)."""
    trig = {e.invars[0] for e in jaxpr.eqns if e.primitive.name in ("sin", "cos")}
    sums = {
        e.outvars[0]: e
        for e in jaxpr.eqns
        if e.primitive.name in ("add", "sub")
        and all(isinstance(v, jcore.Var) and v in trig and v.aval.shape == e.outvars[0].aval.shape for v in e.invars)
    }
    # a term that is such a sum itself would be a libm call of its own: left as it is
    sums = {v: e for v, e in sums.items() if not any(u in sums for u in e.invars)}
    return {
        id(e): sums[e.invars[0]]
        for e in jaxpr.eqns
        if e.primitive.name in ("sin", "cos")
        and e.invars[0] in sums
        and np.issubdtype(e.outvars[0].aval.dtype, np.floating)
    }


def _angle_sum(eqn, total, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """sin or cos (`eqn`) of a + b or a - b (`total`), entry by entry:
    sin(a +- b) = sin a cos b +- cos a sin b, cos(a +- b) = cos a cos b -+ sin a sin b."""
    dtype = eqn.outvars[0].aval.dtype

    def op(prim, *xs):
        return _apply(prim, eqn.params if prim in (lax.sin_p, lax.cos_p) else {}, xs, (dtype,) * len(xs), dtype)

    sine, plus = eqn.primitive.name == "sin", total.primitive.name == "add"
    out = _obj(a.shape)
    for idx in np.ndindex(a.shape):
        sa, ca, sb, cb = (op(f, v) for v in (a[idx], b[idx]) for f in (lax.sin_p, lax.cos_p))
        first, second = (
            (op(lax.mul_p, sa, cb), op(lax.mul_p, ca, sb)) if sine else (op(lax.mul_p, ca, cb), op(lax.mul_p, sa, sb))
        )
        out[idx] = op(lax.add_p if plus == sine else lax.sub_p, first, second)
    return out


def evaluate(jaxpr: jcore.Jaxpr, consts: Sequence[np.ndarray], args: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Evaluate `jaxpr` on object arrays of entries (see the module docstring)."""
    env = {}
    sums = _angle_sums(jaxpr)

    def read(v):
        if isinstance(v, jcore.Literal):
            return to_rows(np.asarray(v.val, v.aval.dtype), False)
        return env[v]

    for v, x in zip(jaxpr.constvars, consts):
        env[v] = x
    for v, x in zip(jaxpr.invars, args):
        env[v] = x
    for eqn in jaxpr.eqns:
        if (total := sums.get(id(eqn))) is not None:
            outs = [_angle_sum(eqn, total, *map(read, total.invars))]
        else:
            outs = _rule(eqn, [read(v) for v in eqn.invars])
        for v, o in zip(eqn.outvars, outs):
            if not isinstance(v, jcore.DropVar):
                assert o.shape == tuple(v.aval.shape), (eqn.primitive, o.shape, v.aval.shape)
                env[v] = o
    return [read(v) for v in jaxpr.outvars]


# ---------------------------------------------------------------- transforms


def batch_last(fn: Callable, in_batched, n: int) -> Callable:
    """`fn` (a per-rollout function of array pytrees) for a batch of `n`, unrolled.

    The returned function takes the same arguments, those flagged in `in_batched`
    (a pytree prefix of the arguments, one bool per argument or per leaf) with a
    trailing batch axis of size `n`, and returns `fn`'s outputs, every leaf with a
    trailing batch axis. What `fn` closes over is never batched, and is a known
    constant where it is concrete."""

    def batched_fn(*args):
        leaves, treedef = jax.tree_util.tree_flatten(args)
        flags = jax.tree_util.tree_leaves(jax.tree_util.tree_broadcast(tuple(in_batched), args))
        avals = [
            jax.ShapeDtypeStruct(a.shape[:-1] if b else jnp.shape(a), jnp.result_type(a)) for a, b in zip(leaves, flags)
        ]
        flat_fn = lambda *xs: fn(*jax.tree_util.tree_unflatten(treedef, xs))  # noqa: E731
        closed, out_shape = jax.make_jaxpr(flat_fn, return_shape=True)(*avals)
        consts = [to_rows(c, False) for c in closed.consts]
        ins = [to_rows(a, b) for a, b in zip(leaves, flags)]
        outs = evaluate(closed.jaxpr, consts, ins)
        flat = [from_rows(o, v.aval.dtype, n) for o, v in zip(outs, closed.jaxpr.outvars)]
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(out_shape), flat)

    return batched_fn


def _is_float(x) -> bool:
    return jnp.issubdtype(jnp.result_type(x), jnp.inexact)


def batch_last_vjp(fn: Callable, in_batched, n: int) -> Callable:
    """`batch_last(fn, in_batched, n)` whose reverse mode is the unrolled batch-last form
    of `fn`'s own per-rollout VJP, so that both directions run as arithmetic on rows.

    (`jax.grad` straight through `batch_last` would transpose the unrolled graph as
    XLA sees it, which compiles for many minutes.) The cotangent of an unbatched input
    is the sum over the batch of its per-rollout cotangents; integer and boolean
    inputs get none."""
    forward = batch_last(fn, in_batched, n)

    @jax.custom_vjp
    def f(*args):
        return forward(*args)

    def fwd(*args):
        return forward(*args), args

    def bwd(args, ct):
        leaves, treedef = jax.tree_util.tree_flatten(args)
        flags = jax.tree_util.tree_leaves(jax.tree_util.tree_broadcast(tuple(in_batched), args))
        diff = [_is_float(x) for x in leaves]
        ct_leaves, ct_def = jax.tree_util.tree_flatten(ct)
        ct_float = [_is_float(c) and c.dtype != jax.dtypes.float0 for c in ct_leaves]

        def pullback(xs, cts):
            def g(*d):
                it = iter(d)
                return fn(*jax.tree_util.tree_unflatten(treedef, [next(it) if df else x for x, df in zip(xs, diff)]))

            out, vjp = jax.vjp(g, *[x for x, df in zip(xs, diff) if df])
            it = iter(cts)
            full = [
                next(it) if cf else np.zeros(jnp.shape(o), jax.dtypes.float0)
                for o, cf in zip(jax.tree_util.tree_leaves(out), ct_float)
            ]
            return vjp(jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(out), full))

        back = batch_last(pullback, (flags, True), n)
        grads = iter(back(leaves, [c for c, cf in zip(ct_leaves, ct_float) if cf]))
        out = []
        for x, b, df in zip(leaves, flags, diff):
            if not df:
                out.append(None)
                continue
            g = next(grads)
            out.append(g if b else jnp.sum(g, axis=-1))
        return (*jax.tree_util.tree_unflatten(treedef, out),)

    f.defvjp(fwd, bwd)
    return f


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


def is_concrete(x) -> bool:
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
        dynamic, constants = eqx.partition(fn, lambda x: not is_concrete(x))
        self.dynamic = dynamic
        self.constants = _Constants(constants)

    def __call__(self, *args):
        leaves, treedef = jax.tree_util.tree_flatten((self.dynamic, args))
        dynamic = [not is_concrete(x) for x in leaves]
        constants = self.constants.tree

        def per_rollout(*dyn):
            it = iter(dyn)
            fn, a = jax.tree_util.tree_unflatten(treedef, [next(it) if d else x for x, d in zip(leaves, dynamic)])
            return eqx.combine(fn, constants)(*a)

        return unrolled_vmap(per_rollout)(*[x for x, d in zip(leaves, dynamic) if d])
