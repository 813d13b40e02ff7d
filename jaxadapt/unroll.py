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

4. `simulate_batch`: a whole batch integrated as one batch-last state, every solver
   step (stages, error norm, step-size rule, divergence test) unrolled the same way,
   with per-rollout steps and lanes refilled from a queue. This is the fast path for
   final-state batches; `jax.vmap(simulate)` stays the general one.

Exact up to rounding order: 0 * x is dropped (so a non-finite x times a known zero
gives 0, not NaN); everything else is the same arithmetic, summed in index order.

**Supported primitives:** elementwise arithmetic and comparisons, `dot_general`,
`reduce_sum/max/min`, broadcasts, reshapes, slices (static), transposes, `rev`,
`concatenate`, `stack`, `split`, `iota`, `optimization_barrier` (a fusion boundary:
the rows are materialised), and nested `jit` / `custom_jvp_call` /
`custom_vjp_call` / `checkpoint` (evaluated through their bodies). Anything else
(control flow, gathers) raises `NotImplementedError` naming the primitive: use the
plain vmapped function there.
"""

from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend import core as jcore

from ._types import Array, Float, Int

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
    if name == "optimization_barrier":
        return _barrier(ins)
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
    if name in _REDUCTIONS:
        return [_reduce(x, tuple(p["axes"]), _combine_with(_REDUCTIONS[name]), dtype)]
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


# ---------------------------------------------------------------- a batch-last integrator


#: iterations between refills of finished lanes in `simulate_batch`
REFILL = 8


class BatchRollout(eqx.Module):
    """Final states of a batch (leading batch axis), as `simulate`'s `final`,
    `t_final`, `status` and `num_steps` (attempted steps)."""

    final: Any
    t_final: Float[Array, " N"]
    status: Int[Array, " N"]
    num_steps: Int[Array, " N"]


def _rms(tree):
    leaves = jax.tree_util.tree_leaves(tree)
    size = sum(x.size for x in leaves)
    return jnp.sqrt(sum(jnp.sum(x**2) for x in leaves) / size)


def _combine(y, h, coeffs, ks):
    """y + h sum_j coeffs_j k_j over pytrees, skipping zero coefficients."""
    terms = [(float(a), k) for a, k in zip(coeffs, ks) if float(a) != 0.0]
    if not terms:
        return y
    return jax.tree_util.tree_map(lambda y_, *k_: y_ + h * sum(a * kk for (a, _), kk in zip(terms, k_)), y, *[k for _, k in terms])


def _rk_step(f, tableau, t, h, y, k1):
    """One explicit Runge-Kutta step of the tableau (diffrax's own Butcher tableaux)."""
    # fusion boundaries around every stage (its input and its output): without them
    # XLA inlines each stage's arithmetic into every consumer and splits the rest
    # into hundreds of small loops
    barrier = lax.optimization_barrier
    ks = [k1]
    for a, c in zip(tableau.a_lower, tableau.c):
        ks.append(barrier(f(t + float(c) * h, barrier(_combine(y, h, a, ks)))))
    y1 = _combine(y, h, tableau.b_sol, ks)
    err = _combine(jax.tree_util.tree_map(jnp.zeros_like, y), h, tableau.b_error, ks)
    return y1, err, ks[-1]


def simulate_batch(loop, state0, t1: float, integrator=None, *, t0: float = 0.0, loop_axes=0, lanes: int | None = None):
    """Integrate a batch of closed loops from t0 to t1 in the unrolled batch-last layout.

    Up to `lanes` rollouts are integrated at once, as one state of shape `(..., lanes)`
    per leaf; every step of the solver (the stages of `loop.vector_field`, the error
    norm, the step-size update, the divergence test) is unrolled into arithmetic on
    `(lanes,)` rows. Steps are per rollout: each has its own t and h and stops on its
    own, and a lane whose rollout has finished takes the next waiting rollout, so a
    slow rollout does not hold up the others (no slowest-member penalty) and a
    rollout's result does not depend on the batch it is in.

    The solver tableaux (`jaxadapt.simulate.SOLVERS`), the step-size rule (diffrax's
    `PIDController` defaults: I-control, safety 0.9, factors 0.2-10, RMS norm), the
    initial step (Hairer's rule, as diffrax) and the divergence test
    (`jaxadapt.simulate.diverged`) are those of `simulate`, so the results agree with
    `jax.vmap(simulate)` to the integrator's tolerance (fixed steps: to rounding).

    **Arguments:**
    - `loop`, `state0`: a batch, as `jax.vmap(simulate)` would take them (leading
      batch axis); `loop_axes` (0 or None per leaf, a prefix of `loop`) says which
      loop leaves are batched. Unbatched leaves that are concrete (built outside
      `jit`) become known constants of the unrolled step: their zeros are skipped.
    - `t1`, `t0`: the interval (static floats); `integrator`: a `jaxadapt.Integrator`.
    - `lanes`: how many rollouts run at once (default all); a few hundred to a
      thousand keeps a step's working set in the cache.

    **Returns:** a `BatchRollout` (leading batch axis).
    """
    from .simulate import DIVERGED, MAX_STEPS, OK, SOLVERS, Integrator, diverged

    integrator = Integrator() if integrator is None else integrator
    leaves0 = jax.tree_util.tree_leaves(state0)
    n = leaves0[0].shape[0]
    L = n if lanes is None else min(int(lanes), n)
    is_none = lambda x: x is None  # noqa: E731
    loop_leaves, loop_def = jax.tree_util.tree_flatten(loop)
    if loop_axes is None:
        batched = [False] * len(loop_leaves)
    else:
        axes = jax.tree_util.tree_broadcast(loop_axes, loop, is_leaf=is_none)
        batched = [a is not None for a in jax.tree_util.tree_leaves(axes, is_leaf=is_none)]
    concrete = [not b and _is_concrete(x) for x, b in zip(loop_leaves, batched)]
    shared = [x for x, b, c in zip(loop_leaves, batched, concrete) if not b and not c]
    per_rollout = [jnp.moveaxis(x, 0, -1) for x, b in zip(loop_leaves, batched) if b]

    def rebuild(shared_, per_):
        s_, p_ = iter(shared_), iter(per_)
        return jax.tree_util.tree_unflatten(
            loop_def, [next(p_) if b else (x if c else next(s_)) for x, b, c in zip(loop_leaves, batched, concrete)]
        )

    solver = SOLVERS[integrator.solver]
    tableau = solver.tableau
    order = solver().order(None)
    dtype = leaves0[0].dtype
    fsal = bool(tableau.fsal)
    rtol, atol = integrator.rtol, integrator.atol
    fixed = integrator.dt is not None

    def field(loop_, t, y):
        return loop_.vector_field(t, y, None)

    # ---- per-rollout pieces, unrolled below
    def first(shared_, per_, y):
        """f(t0, y0) and diffrax's initial step (Hairer's rule) for adaptive runs."""
        loop_ = rebuild(shared_, per_)
        f0 = field(loop_, t0, y)
        fallen = diverged(loop_, y, integrator)  # as diffrax's event: tested at t0 too
        if fixed:
            return f0, jnp.asarray(integrator.dt, dtype), fallen
        scale = jax.tree_util.tree_map(lambda x: atol + jnp.abs(x) * rtol, y)
        div = lambda a: jax.tree_util.tree_map(jnp.divide, a, scale)  # noqa: E731
        d0, d1 = _rms(div(y)), _rms(div(f0))
        small = (d0 < 1e-5) | (d1 < 1e-5)
        h0 = jnp.where(small, 1e-6, 0.01 * (d0 / jnp.where(small, 1.0, d1)))
        f1 = field(loop_, t0 + h0, _combine(y, h0, [1.0], [f0]))
        d2 = _rms(div(jax.tree_util.tree_map(jnp.subtract, f1, f0))) / h0
        max_d = jnp.maximum(d1, d2)
        h1 = jnp.where(max_d <= 1e-15, jnp.maximum(1e-6, h0 * 1e-3), (0.01 / max_d) ** (1 / order))
        return f0, jnp.minimum(100 * h0, h1), fallen

    def attempt(shared_, per_, tprev, tnext, y, k1, running):
        """One step attempt; members not `running` keep their values."""
        loop_ = rebuild(shared_, per_)
        h = tnext - tprev
        if not fsal:
            k1 = lax.optimization_barrier(field(loop_, tprev, y))
        y1, err, k_last = _rk_step(lambda t, x: field(loop_, t, x), tableau, tprev, h, y, k1)
        if fixed:
            keep = running
            dt_next = h
        else:
            nan = jnp.any(jnp.stack([jnp.any(jnp.isnan(x)) for x in jax.tree_util.tree_leaves(y1)]))
            y1c = jax.tree_util.tree_map(lambda a, b: jnp.where(nan, a, b), y, y1)
            scaled = _rms(jax.tree_util.tree_map(
                lambda e, a, b: e / (atol + jnp.maximum(jnp.abs(a), jnp.abs(b)) * rtol), err, y, y1c))
            keep = (scaled < 1) & running
            factor = jnp.clip(0.9 * (1 / scaled) ** (1 / order), jnp.where(keep, 1.0, 0.2), jnp.where(keep, 10.0, 0.9))
            dt_next = h * factor
        stop = keep & diverged(loop_, y1, integrator)
        sel = lambda a, b: jax.tree_util.tree_map(lambda u, v: jnp.where(keep, u, v), a, b)  # noqa: E731
        return sel(y1, y), (sel(k_last, k1) if fsal else k1), keep, stop, dt_next

    n_shared = [False] * len(shared)
    n_per = [True] * len(per_rollout)
    first_bl = batch_last(first, (n_shared, n_per, True), n)
    attempt_bl = batch_last(attempt, (n_shared, n_per, True, True, True, True, True), L)

    y_all = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, -1), state0)
    k1_all, h0_all, fallen_all = first_bl(shared, per_rollout, y_all)
    status_all = jnp.where(fallen_all, DIVERGED, -1).astype(jnp.int32)
    t1_floor = np.asarray(t1, dtype)
    for _ in range(100):
        t1_floor = np.nextafter(t1_floor, -np.inf)
    t1_floor = float(t1_floor)
    num = int(np.ceil((t1 - t0) / np.nextafter(np.asarray(integrator.dt, dtype), np.inf))) if fixed else 0
    tnext_all = jnp.minimum(t0 + h0_all, t1)
    sources = (per_rollout, y_all, k1_all, tnext_all, status_all)

    def take(idx):
        return jax.tree_util.tree_map(lambda x: x[..., idx], sources)

    def put(buffers, idx, values):
        return jax.tree_util.tree_map(lambda b, v: b.at[..., idx].set(v, mode="drop"), buffers, values)

    lane_per, lane_y, lane_k1, lane_tnext, lane_status = take(jnp.arange(L))
    zeros_i = jnp.zeros((L,), jnp.int32)
    outputs = (y_all, jnp.zeros((n,), dtype), jnp.zeros((n,), jnp.int32), jnp.zeros((n,), jnp.int32))
    carry = (jnp.asarray(0), jnp.arange(L), jnp.full((L,), t0, dtype), lane_tnext, lane_y, lane_k1, lane_per, lane_status, zeros_i,
             jnp.asarray(L), outputs)  # fmt: skip

    def cond(c):
        return jnp.any(c[1] >= 0)

    def body(c):
        it, idx, tprev, tnext, y, k1, per_, status, steps, next_src, outputs = c
        running = status < 0
        y, k1, keep, stop, dt_next = attempt_bl(shared, per_, tprev, tnext, y, k1, running)
        steps = steps + running
        if fixed:
            new_tprev = tnext
            new_tnext = t0 + (t1 - t0) * ((steps + 1).astype(dtype) / num)
            new_tnext = jnp.where(new_tnext > t1_floor, t1, new_tnext)
        else:
            new_tprev = jnp.minimum(jnp.where(keep, tnext, tprev), t1)
            new_tnext = new_tprev + dt_next
            new_tnext = jnp.where(new_tnext > t1_floor, jnp.where(keep, t1, new_tprev + 0.5 * (t1 - new_tprev)), new_tnext)
        tprev = jnp.where(running, new_tprev, tprev)
        tnext = jnp.where(running, new_tnext, tnext)
        status = jnp.where(stop, DIVERGED, jnp.where(running & (tprev >= t1), OK, status))
        status = jnp.where((status < 0) & (steps >= integrator.max_steps), MAX_STEPS, status)
        done = (status >= 0) & (idx >= 0)

        def refill(args):
            idx, tprev, tnext, y, k1, per_, status, steps, next_src, outputs = args
            outputs = put(outputs, jnp.where(done, idx, n), (y, tprev, status, steps))
            new = next_src + jnp.cumsum(done) - 1
            fresh = done & (new < n)
            src_per, src_y, src_k1, src_tnext, src_status = take(jnp.where(fresh, new, 0))
            pick = lambda a, b: jax.tree_util.tree_map(lambda u, v: jnp.where(fresh, u, v), a, b)  # noqa: E731
            return (jnp.where(done, jnp.where(fresh, new, -1), idx), jnp.where(fresh, t0, tprev),
                    jnp.where(fresh, src_tnext, tnext), pick(src_y, y), pick(src_k1, k1), pick(src_per, per_),
                    jnp.where(fresh, src_status, status), jnp.where(fresh, 0, steps), next_src + jnp.sum(done), outputs)  # fmt: skip

        args = (idx, tprev, tnext, y, k1, per_, status, steps, next_src, outputs)
        # refill every REFILL-th iteration: a finished lane idles a few attempts at most
        return it + 1, *lax.cond((it % REFILL == 0) & jnp.any(done), refill, lambda a: a, args)

    outputs = lax.while_loop(cond, body, carry)[-1]
    y_out, t_out, status_out, steps_out = outputs
    return BatchRollout(jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, -1, 0), y_out), t_out, status_out, steps_out)
