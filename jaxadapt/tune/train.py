"""The optax loop: one gradient of the batch objective per iteration, a
checkpoint after every iteration (atomic, so a kill never leaves half a file),
resume from the last checkpoint, `history.csv` and a loss curve.

Each checkpoint holds the sha256 of its contents; the one before it is kept as
`checkpoint.prev.npz`. A resume that finds the latest damaged (truncated,
zeroed, bit-flipped) says so on stderr and falls back to the previous one.

The expensive programs (a block's forward and reverse pass, `loss_and_grad`) and
the cheap optax update are jitted separately, at module level, with hashable
static arguments: a second step, a second `train` call on the same problem, or a
resumed run reuse the compiled programs (`tests/test_tune.py` counts the cache
entries).
"""

import concurrent.futures
import csv
import functools
import hashlib
import io
import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..errors import CheckpointError
from ..files import atomic_write, npz_bytes, rotate_write, set_aside
from .config import Problem
from .objective import CostParts, block_parts, loss_of_parts, make_batch, places, serial, split_blocks
from .params import Tunable

CHECKPOINT = "checkpoint.npz"
PREVIOUS = "checkpoint.prev.npz"
#: the baselines' checkpoints (search.py), refused here as these are there
SEARCH_CHECKPOINT = "search.pkl"
SEARCH_PREVIOUS = "search.prev.pkl"
HISTORY = "history.csv"


@eqx.filter_jit
def _block_parts(params, static, block, ts, integrator, objective):
    return block_parts(eqx.combine(params, static), block, ts, integrator, objective)


@eqx.filter_jit
def _loss_and_cotangent(parts, objective):
    return jax.value_and_grad(loss_of_parts, allow_int=True)(parts, objective)


@eqx.filter_jit
def _block_sum(grads):
    total = grads[0]
    for g in grads[1:]:
        total = jax.tree_util.tree_map(jnp.add, total, g)
    return total


def loss_and_grad(params, static, batch, ts, integrator, objective):
    """(loss, per-rollout parts, gradient w.r.t. the trained leaves) of `batch_loss`;
    `ts` a tuple (static).

    Bitwise the same on any number of devices: each block of the batch
    (`split_blocks`) is one call of one single-device program, its forward pass and
    then its reverse pass (`jax.vjp`), the blocks dealt in turn to a thread per
    device (`places`: on the CPU every thread calls the first device's program,
    compiled once); the parts, the loss and the sum of the blocks' gradients (in
    block order) are computed on the first device. (One program over all blocks,
    `jax.shard_map` over the devices, gave gradients that differed in the last bits
    between 1 and 2 devices: docs/tuning.md.) The outputs lie on the first device,
    as plain single-device arrays: keep the parameters there too, so that the
    first iteration and every later one, and any caller, run the same programs."""
    n = batch.K_factor.shape[0]
    blocks = split_blocks(batch)
    devices = places(len(blocks), serial(batch))
    size = blocks[0].K_factor.shape[0]

    def block_fn(p, b):
        return _block_parts(p, static, b, ts, integrator, objective)

    def forward(i):
        return jax.vjp(block_fn, *jax.device_put((params, blocks[i]), devices[i % len(devices)]))

    # a thread per device: each device's blocks are dispatched beside the other's
    with concurrent.futures.ThreadPoolExecutor(len(devices)) as pool:
        passes = list(pool.map(forward, range(len(blocks))))
    outs = jax.device_put([out for out, _ in passes], devices[0])
    parts = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x)[:n], *outs)
    loss, cotangent = _loss_and_cotangent(parts, objective)

    def block_cotangent(x, i):
        if x.dtype == jax.dtypes.float0:  # integer parts (status, steps)
            return np.zeros((size, *x.shape[1:]), x.dtype)
        x = jnp.concatenate([x, jnp.zeros((len(blocks) * size - n, *x.shape[1:]), x.dtype)])
        return jax.device_put(x[i * size : (i + 1) * size], devices[i % len(devices)])

    def reverse(i):
        return passes[i][1](jax.tree_util.tree_map(lambda x: block_cotangent(x, i), cotangent))[0]

    with concurrent.futures.ThreadPoolExecutor(len(devices)) as pool:
        grads = list(pool.map(reverse, range(len(blocks))))
    grads = _block_sum(jax.device_put(grads, devices[0]))
    return loss, parts, grads


@eqx.filter_jit
def apply_update(params, grads, opt_state, optimizer):
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return eqx.apply_updates(params, updates), opt_state, optax.tree.norm(grads)


@functools.lru_cache(maxsize=16)
def make_optimizer(learning_rate: float, schedule: str, warmup: int, iterations: int, clip_norm: float):
    """clip_by_global_norm then Adam on a (warmup +) constant or cosine schedule; an
    update whose gradient is not finite is skipped. Cached, so that equal settings
    give the same object (and the jitted update is not compiled again)."""
    if schedule == "cosine":
        lr = optax.warmup_cosine_decay_schedule(
            0.0 if warmup else learning_rate,
            learning_rate,
            max(warmup, 1) if warmup else 1,
            max(iterations, warmup + 1),
            end_value=0.05 * learning_rate,
        )
    else:
        lr = optax.linear_schedule(0.0, learning_rate, warmup) if warmup else learning_rate
    return optax.apply_if_finite(optax.chain(optax.clip_by_global_norm(clip_norm), optax.adam(lr)), 10), lr


def optimizer_for(problem: Problem):
    c = problem.config["optimizer"]
    return make_optimizer(c["learning_rate"], c["schedule"], c["warmup"], c["iterations"], c["clip_norm"])


def constants(tunable: Tunable) -> dict:
    """The valid constants of a tunable (host floats), for logs and reports: the poles,
    or with a full-matrix leaf the entries of G0 (row-major) or of Kp, Kd
    (q'' = -Kp q - Kd q') and the spectral abscissa of A0 or A_m."""
    d = tunable.design()
    if tunable.G0_full is None:
        out = {f"observer_pole_{i + 1}": float(p) for i, p in enumerate(tunable.observer_pole_values())}
    else:
        out = _entries("G0", d.G0)
        out["observer_abscissa"] = _abscissa(d.A + d.G0 @ d.C)
    if tunable.A_m_full is None:
        out.update({f"reference_pole_{i + 1}": float(p) for i, p in enumerate(tunable.reference_pole_values())})
    else:
        X1, X2 = tunable.A_m_full.matrices(tunable.frame.margin)
        out.update({**_entries("Kp", X1 @ X2), **_entries("Kd", -(X1 + X2)), "reference_abscissa": _abscissa(d.A_m)})
    out.update({k: float(v) for k, v in tunable.scalars().items()})
    out["mu"] = float(d.mu)
    out["K_init_norm"] = float(jnp.linalg.norm(tunable.initial_gain()))
    return out


def _entries(name: str, M) -> dict:
    M = np.asarray(M)
    return {f"{name}_{i + 1}{j + 1}": float(M[i, j]) for i in range(M.shape[0]) for j in range(M.shape[1])}


def _abscissa(M) -> float:
    """max Re eig(M): how far from the imaginary axis the slowest mode is."""
    return float(np.max(np.linalg.eigvals(np.asarray(M)).real))


def batch_summary(parts: CostParts) -> dict:
    """Batch means of the per-rollout parts (host arrays), for history.csv."""
    return {
        "mean_cost": float(np.mean(parts.cost)),
        "fallen": float(np.mean(parts.status != 0)),
        "near_zero": float(np.mean((parts.status == 0) & (parts.final_max_abs_y < 0.01))),
        "certificate": float(np.mean(parts.certificate)),
    }


class _Damaged(Exception):
    pass


def _digest(data: dict) -> str:
    """sha256 over every entry's name, dtype, shape and bytes, in name order."""
    h = hashlib.sha256()
    for key in sorted(data):
        a = np.ascontiguousarray(data[key])
        h.update(f"{key}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def check_fresh(out, resume: bool, method: str = "adam") -> None:
    """Refuse a folder holding a checkpoint unless resuming (it would be trained over),
    and a resume from the checkpoint of the other kind of method (gradient or search)."""
    from ..sweep.store import MANIFEST

    if (Path(out) / MANIFEST).exists():
        raise CheckpointError(f"{out} holds a sweep ({MANIFEST}); choose another --out")
    found = [name for name in (CHECKPOINT, PREVIOUS, SEARCH_CHECKPOINT, SEARCH_PREVIOUS) if (Path(out) / name).exists()]
    if found and not resume:
        raise CheckpointError(
            f"{out} already holds a tuning checkpoint ({found[0]}); pass --resume to continue it, "
            "or choose another --out"
        )
    theirs = (CHECKPOINT, PREVIOUS) if method != "adam" else (SEARCH_CHECKPOINT, SEARCH_PREVIOUS)
    clash = [name for name in found if name in theirs]
    if clash:
        raise CheckpointError(
            f"{out} holds {clash[0]}, the checkpoint of another [optimizer] method than "
            f"{method!r}; choose another --out"
        )
    if resume and not found:
        print(f"jaxadapt: nothing to resume in {out} (no checkpoint): starting the run", file=sys.stderr, flush=True)


def _save_checkpoint(out: Path, problem: Problem, iteration: int, params, opt_state, history: list[dict]):
    """checkpoint.npz, the one it replaces kept as checkpoint.prev.npz: at every
    moment at least one complete checkpoint exists."""
    leaves = jax.tree_util.tree_leaves((params, opt_state))
    data = {f"leaf_{i}": np.asarray(x) for i, x in enumerate(leaves)}
    data["iteration"] = np.array(iteration)
    data["fingerprint"] = np.array(problem.fingerprint)
    data["history"] = np.array(_csv_text(history))
    data["sha256"] = np.array(_digest(data))
    rotate_write(out / CHECKPOINT, out / PREVIOUS, npz_bytes(data))


def _read_checkpoint(path: Path) -> dict:
    try:
        with open(path, "rb") as fh, np.load(fh) as z:  # our handle: np.load leaks its own on a bad zip
            data = {key: z[key] for key in z.files}
        if str(data.pop("sha256")) != _digest(data):
            raise _Damaged("its contents do not match their sha256")
        return data
    except _Damaged:
        raise
    except Exception as e:  # truncated, zeroed, unreadable, missing entries
        raise _Damaged(f"unreadable ({type(e).__name__})") from None


def _load_latest(out: Path, problem: Problem, params, opt_state):
    """The newest usable checkpoint (the latest, else the previous one), or None."""
    damaged = False
    for name in (CHECKPOINT, PREVIOUS):
        path = out / name
        if not path.exists():
            continue
        try:
            data = _read_checkpoint(path)
        except _Damaged as e:
            damaged = True
            set_aside(path, str(e))
            continue
        if damaged:
            print(f"jaxadapt: resuming from the previous checkpoint, {path}", file=sys.stderr, flush=True)
        return _load_checkpoint(path, data, problem, params, opt_state)
    if damaged:
        print("jaxadapt: no usable checkpoint left; starting from iteration 0", file=sys.stderr, flush=True)
    return None


def _load_checkpoint(path: Path, z: dict, problem: Problem, params, opt_state):
    if not problem.owns(str(z["fingerprint"])):
        raise CheckpointError(f"{path}: checkpoint of a different tune problem (remove it or use another --out)")
    treedef = jax.tree_util.tree_structure((params, opt_state))
    old = jax.tree_util.tree_leaves((params, opt_state))
    try:
        leaves = [jnp.asarray(z[f"leaf_{i}"], dtype=jnp.result_type(x)) for i, x in enumerate(old)]
    except KeyError:
        raise CheckpointError(f"{path}: holds other parameters than this problem trains") from None
    history = list(csv.DictReader(io.StringIO(str(z["history"]))))
    iteration = int(z["iteration"])
    params, opt_state = jax.tree_util.tree_unflatten(treedef, leaves)
    history = [{k: _parse(v) for k, v in row.items()} for row in history]
    return iteration, params, opt_state, history


def _parse(v):
    try:
        return int(v)
    except ValueError:
        return float(v)


def _csv_text(history: list[dict]) -> str:
    if not history:
        return ""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(history[0]), lineterminator="\n")
    w.writeheader()
    w.writerows(history)
    return buf.getvalue()


class TrainResult(eqx.Module):
    tunable: Tunable
    history: list
    resumed_from: int


def train(problem: Problem, out, *, resume: bool = False, progress: bool = True, callback=None) -> TrainResult:
    """Run the optax loop of `problem`, writing `out/checkpoint.npz` after every
    iteration and `out/history.csv`. With `resume`, continue from the checkpoint.
    `callback(iteration, row)` runs after each checkpoint (tests use it to stop).
    A folder holding a checkpoint is refused unless `resume`."""
    out = Path(out)
    check_fresh(out, resume)
    out.mkdir(parents=True, exist_ok=True)
    params, static = eqx.partition(problem.tunable, problem.spec)
    optimizer, lr = optimizer_for(problem)
    opt_state = optimizer.init(params)
    start, history = 0, []
    loaded = _load_latest(out, problem, params, opt_state) if resume else None
    if loaded is not None:
        start, params, opt_state, history = loaded
    # where the gradient comes out (plain arrays on the first device): one compiled update for every iteration
    params, opt_state = jax.device_put((params, opt_state), jax.devices()[0])
    n_iter = problem.config["optimizer"]["iterations"]
    ts = tuple(problem.ts.tolist())  # static: the save grid is the step grid of the engine
    seed = problem.config["batch"]["seed"]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_iter, initial=start, desc="tune", unit="it", dynamic_ncols=True)
    try:
        for it in range(start, n_iter):
            t0 = time.perf_counter()
            # drawn eagerly: a plant's value check cannot run under jit
            batch = make_batch(problem.sampler_at(it), problem.base, seed, jnp.asarray(problem.batch_indices(it)))
            loss, parts, grads = loss_and_grad(params, static, batch, ts, problem.integrator, problem.objective)
            new_params, opt_state, gnorm = apply_update(params, grads, opt_state, optimizer)
            loss = float(loss)
            parts = jax.device_get(parts)
            row = {
                "iteration": it,
                "loss": loss,
                **batch_summary(parts),
                "grad_norm": float(gnorm),
                "finite": int(np.isfinite(float(gnorm))),
                "learning_rate": float(lr(it) if callable(lr) else lr),
                "seconds": 0.0,
                **constants(eqx.combine(params, static)),
            }
            params = new_params
            row["seconds"] = time.perf_counter() - t0
            history.append(row)
            _save_checkpoint(out, problem, it + 1, params, opt_state, history)
            atomic_write(out / HISTORY, lambda tmp: Path(tmp).write_text(_csv_text(history)))
            if bar is not None:
                bar.set_postfix(loss=f"{loss:.4g}", fallen=f"{row['fallen']:.2f}")
                bar.update(1)
            if callback is not None:
                callback(it, row)
    finally:
        if bar is not None:
            bar.close()
    return TrainResult(eqx.combine(params, static), history, start)


def plot_history(history: list[dict], path, title="tuning") -> None:
    """Loss and fraction of fallen training rollouts per iteration (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = [r["iteration"] for r in history]
    fig, ax = plt.subplots(2, 1, figsize=(6, 5), sharex=True)
    ax[0].plot(it, [r["loss"] for r in history], label="loss (training batch)")
    ax[0].set_ylabel("loss")
    ax[0].legend()
    ax[1].plot(it, [r["fallen"] for r in history], label="fallen", color="C3")
    ax[1].plot(it, [r["near_zero"] for r in history], label="|y(T)| < 0.01", color="C2")
    ax[1].set_ylabel("fraction of batch")
    ax[1].set_xlabel("iteration")
    ax[1].legend()
    ax[0].set_title(title)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
