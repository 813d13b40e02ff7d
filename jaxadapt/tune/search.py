"""Equal-budget baselines for the gradient tuner (issue 11): random search and CMA-ES
over the same raw leaves and the same objective.

**Search space.** The trained leaves of `Tunable` (`eqx.partition(tunable, spec)`),
flattened with `jax.flatten_util.ravel_pytree` into x in R^d; x0 holds the defaults.
Every x is a valid design (params.py), so neither method needs bounds.

**Objective.** `batch_loss` (objective.py), forward only: lowered and compiled once
per run, then called once per candidate (one program of one batch's size, however
large the population).

**A step.** Step k draws a batch of `[search] batch_size` rollouts (default [batch]
size: then the very batch of gradient iteration k, `Problem.batch_indices`) and
evaluates on it the incumbent and `population` new candidates,

    random   x_j = x0 + sigma z_j,  z_j ~ N(0, I)  (a generator seeded with ([search] seed, k))
    cmaes    x_j from es.ask(), es = cma.CMAEvolutionStrategy(x0, sigma, popsize = population),
             then es.tell(x, J)

The incumbent (the default at step 0) is replaced by the best candidate when that one
beats it on this step's batch: a paired comparison on the same rollouts, so that a
candidate is never preferred for having met an easier batch. The result is the last
incumbent.

**Budget.** One rollout evaluation is one forward rollout of the training batch
(t1 at dt). A step costs (population + 1) x batch_size of them. With
`budget = "rollouts"` the search runs the largest whole number of steps within
`[search] rollouts` (default: the gradient path's [optimizer] iterations x
[batch] size, each of its rollouts, forward and reverse, counted as one); with
`budget = "seconds"` it starts steps until its evaluation time (the compile not
included, reported apart) reaches `[search] seconds`. Both counts are reported.

**Checkpoint.** After every step `search.pkl` (a pickle of the step, the incumbent,
the strategy with its random state, the history and the counts, behind the sha256
of its bytes), written atomically, the one before kept as `search.prev.pkl`. A resume
continues exactly where the run stopped (the same batches, the same draws).
"""

import hashlib
import os
import pickle
import time
from pathlib import Path

import cma
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ..files import atomic_write, rotate_write, set_aside
from .config import Problem
from .objective import batch_loss, make_batch
from .params import Tunable
from .train import (
    HISTORY,
    SEARCH_CHECKPOINT,
    SEARCH_PREVIOUS,
    CheckpointError,
    _csv_text,
    batch_summary,
    check_fresh,
    constants,
)


@eqx.filter_jit
def forward_loss(params, static, batch, ts, integrator, objective):
    """(loss, per-rollout parts) of one candidate on one batch; `ts` a tuple (static)."""
    return batch_loss(eqx.combine(params, static), batch, ts, integrator, objective)


class RandomSearch:
    """Gaussian samples around the defaults: x0 + sigma N(0, I), drawn afresh per step
    from a generator seeded with (seed, step), so a resumed run draws the same."""

    def __init__(self, x0: np.ndarray, sigma: float, population: int, seed: int):
        self.x0, self.sigma, self.population, self.seed = x0, sigma, population, seed

    def ask(self, step: int) -> np.ndarray:
        z = np.random.default_rng([self.seed, step]).standard_normal((self.population, len(self.x0)))
        return self.x0 + self.sigma * z

    def tell(self, candidates: np.ndarray, losses: np.ndarray) -> None:
        pass


class _Normal:
    """N(0, 1) numbers from the search's own generator, for cma's `randn` option. cma's
    `seed` option (NaN here: unused) would seed numpy's global generator instead, which
    neither pickles with the strategy nor leaves other code alone."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)

    def __call__(self, *shape):
        return self.rng.standard_normal(shape)


class CMAES:
    """`cma.CMAEvolutionStrategy` from x0 with step size sigma and `population`
    candidates per step; silent, no files, no stopping rule (the budget stops it)."""

    def __init__(self, x0: np.ndarray, sigma: float, population: int, seed: int):
        options = {
            "popsize": population,
            "randn": _Normal(seed),
            "seed": float("nan"),
            "verbose": -9,
            "verb_disp": 0,
            "verb_log": 0,
            "verb_filenameprefix": os.devnull,
        }
        self.es = cma.CMAEvolutionStrategy(x0, sigma, options)

    def ask(self, step: int) -> np.ndarray:
        return np.asarray(self.es.ask())

    def tell(self, candidates: np.ndarray, losses: np.ndarray) -> None:
        self.es.tell(list(candidates), losses.tolist())


STRATEGIES = {"random": RandomSearch, "cmaes": CMAES}


class SearchResult(eqx.Module):
    tunable: Tunable
    history: list
    resumed_from: int
    budget: dict  # what was spent (`budget_report`)


def _rank_value(losses):
    """Non-finite losses (an overflowing rollout) rank last."""
    return np.where(np.isfinite(losses), losses, np.finfo(float).max)


def _save(out: Path, state: dict) -> None:
    """search.pkl behind its sha256, the one it replaces kept as search.prev.pkl."""
    payload = pickle.dumps(state)
    blob = hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload
    rotate_write(out / SEARCH_CHECKPOINT, out / SEARCH_PREVIOUS, blob)


def _read(path: Path) -> dict | None:
    """The checkpoint's state, or None when it is damaged (said on stderr, and the file
    set aside as NAME.damaged, as train.py does)."""
    digest, _, payload = path.read_bytes().partition(b"\n")
    if hashlib.sha256(payload).hexdigest().encode() != digest:
        set_aside(path, "its contents do not match their sha256")
        return None
    return pickle.loads(payload)


def _load(out: Path, problem: Problem) -> dict | None:
    """The newest intact checkpoint of this problem (the latest, else the previous one)."""
    for name in (SEARCH_CHECKPOINT, SEARCH_PREVIOUS):
        path = out / name
        state = _read(path) if path.exists() else None
        if state is None:
            continue
        if not problem.owns(state["fingerprint"]):
            raise CheckpointError(f"{path}: checkpoint of a different tune problem (remove it or use another --out)")
        return state
    return None


def _fresh_state(problem: Problem, x0: np.ndarray) -> dict:
    sc = problem.config["search"]
    method = problem.config["optimizer"]["method"]
    strategy = STRATEGIES[method](x0, sc["sigma"], sc["population"], sc["seed"])
    return {
        "fingerprint": problem.fingerprint,
        "step": 0,
        "incumbent": x0,
        "strategy": strategy,
        "history": [],
        "rollouts": 0,
        "seconds": 0.0,
    }


def _steps(problem: Problem) -> int | None:
    """The number of steps of a rollout budget (None: a wall-time budget)."""
    sc = problem.config["search"]
    return sc["rollouts"] // ((sc["population"] + 1) * sc["batch_size"]) if sc["budget"] == "rollouts" else None


def _within_budget(problem: Problem, state: dict) -> bool:
    steps = _steps(problem)
    return state["step"] < steps if steps is not None else state["seconds"] < problem.config["search"]["seconds"]


class Evaluator:
    """The forward objective of raw vectors: `forward_loss` compiled once (for the
    shapes of one batch), then called once per candidate."""

    def __init__(self, problem: Problem, batch):
        params, self.static = eqx.partition(problem.tunable, problem.spec)
        flat, self.unravel = ravel_pytree(params)
        self.x0 = np.asarray(flat, dtype=float)
        self.ts = tuple(problem.ts.tolist())
        self.integrator, self.objective = problem.integrator, problem.objective
        t0 = time.perf_counter()
        self.compiled = forward_loss.lower(
            params, self.static, batch, self.ts, self.integrator, self.objective
        ).compile()
        self.compile_seconds = time.perf_counter() - t0

    def __call__(self, x: np.ndarray, batch) -> tuple[float, dict]:
        """(loss, per-rollout parts on the host) of x on `batch`."""
        loss, parts = self.compiled(self.unravel(x), self.static, batch, self.ts, self.integrator, self.objective)
        return float(loss), jax.device_get(parts)

    def tunable(self, x: np.ndarray) -> Tunable:
        return eqx.combine(self.unravel(x), self.static)


def _batch(problem: Problem, step: int):
    """The batch of step `step`: `Problem.batch_indices` with [search] batch_size in place
    of [batch] size (the gradient's batch of that iteration when they are equal); drawn
    eagerly, as in train.py."""
    b = problem.config["search"]["batch_size"]
    start = step * b if problem.config["batch"]["resample"] else 0
    return make_batch(problem.sampler, problem.base, problem.config["batch"]["seed"], jnp.arange(start, start + b))


def _step(state: dict, problem: Problem, evaluate: Evaluator) -> dict:
    """One step (module docstring): returns its history row; updates `state` in place."""
    k, n = state["step"], problem.config["search"]["batch_size"]
    t0 = time.perf_counter()
    batch = _batch(problem, k)
    candidates = state["strategy"].ask(k)
    held = evaluate(state["incumbent"], batch)
    results = [evaluate(x, batch) for x in candidates]
    losses = _rank_value(np.array([r[0] for r in results]))
    state["strategy"].tell(candidates, losses)
    j = int(np.argmin(losses))
    previous = held[0]
    replaced = bool(losses[j] < _rank_value(previous))
    if replaced:
        state["incumbent"], held = candidates[j], results[j]
    state["rollouts"] += (len(candidates) + 1) * n
    seconds = time.perf_counter() - t0
    state["seconds"] += seconds
    state["step"] = k + 1
    return {
        "iteration": k,
        "loss": held[0],
        **batch_summary(held[1]),
        "previous_loss": previous,
        "replaced": int(replaced),
        "best_candidate_loss": results[j][0],
        "median_candidate_loss": float(np.median(losses)),
        "rollouts": state["rollouts"],
        "seconds": seconds,
    }


def search(problem: Problem, out, *, resume: bool = False, progress: bool = True, callback=None) -> SearchResult:
    """Run the baseline `[optimizer] method` of `problem` (module docstring), writing
    `out/search.pkl` after every step and `out/history.csv`. With `resume`, continue
    from the checkpoint; a folder holding one is refused otherwise.
    `callback(step, row)` runs after each checkpoint (tests use it to stop)."""
    out = Path(out)
    method = problem.config["optimizer"]["method"]
    if method not in STRATEGIES:
        raise ValueError(f"search: [optimizer] method must be one of {list(STRATEGIES)}, got {method!r}")
    check_fresh(out, resume, method)
    out.mkdir(parents=True, exist_ok=True)
    state = _load(out, problem) if resume else None
    start = 0 if state is None else state["step"]
    evaluate = Evaluator(problem, _batch(problem, start))
    state = state or _fresh_state(problem, evaluate.x0)
    bar = _progress_bar(problem, state) if progress else None
    try:
        while _within_budget(problem, state):
            row = _step(state, problem, evaluate)
            row.update(constants(evaluate.tunable(state["incumbent"])))
            state["history"].append(row)
            _save(out, state)
            atomic_write(out / HISTORY, lambda tmp: Path(tmp).write_text(_csv_text(state["history"])))
            if bar is not None:
                bar.set_postfix(loss=f"{row['loss']:.4g}", fallen=f"{row['fallen']:.2f}")
                # the last step may overrun a time budget; tqdm drops a total that n passes
                bar.update(1 if _steps(problem) is not None else min(row["seconds"], bar.total - bar.n))
            if callback is not None:
                callback(row["iteration"], row)
    finally:
        if bar is not None:
            bar.close()
    if not state["history"]:
        raise ValueError("search: the budget allowed no step")
    budget = budget_report(problem, state, evaluate.compile_seconds, len(evaluate.x0))
    return SearchResult(evaluate.tunable(state["incumbent"]), state["history"], start, budget)


def _progress_bar(problem: Problem, state: dict):
    from tqdm import tqdm

    steps = _steps(problem)
    if steps is not None:
        return tqdm(total=steps, initial=state["step"], desc="search", unit="step", dynamic_ncols=True)
    return tqdm(
        total=problem.config["search"]["seconds"],
        initial=state["seconds"],
        desc="search",
        unit="s",
        dynamic_ncols=True,
        bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s of evaluation [{elapsed}<{remaining}{postfix}]",
    )


def budget_report(problem: Problem, state: dict, compile_seconds: float, dimension: int) -> dict:
    """What a baseline spent: rollout evaluations, evaluation wall time, its compile."""
    sc = problem.config["search"]
    return {
        "method": problem.config["optimizer"]["method"],
        "budget": sc["budget"],
        "rollouts": state["rollouts"],
        "rollouts_budget": sc["rollouts"] if sc["budget"] == "rollouts" else None,
        "seconds": state["seconds"],
        "seconds_budget": sc["seconds"],
        "compile_seconds": compile_seconds,
        "steps": state["step"],
        "population": sc["population"],
        "sigma": sc["sigma"],
        "seed": sc["seed"],
        "dimension": dimension,
        "batch_size": sc["batch_size"],
    }


def gradient_budget(problem: Problem, history: list[dict]) -> dict:
    """What the gradient path spent, in the same units: [batch] size rollouts per
    iteration (forward and reverse counted as one) and the wall time of its iterations
    (the first one includes compiling the gradient program)."""
    n = problem.config["batch"]["size"]
    return {
        "method": "adam",
        "budget": "rollouts",
        "rollouts": len(history) * n,
        "rollouts_budget": None,
        "seconds": float(sum(r["seconds"] for r in history)),
        "seconds_budget": None,
        "compile_seconds": None,
        "steps": len(history),
        "population": None,
        "sigma": None,
        "seed": None,
        "dimension": int(ravel_pytree(eqx.filter(problem.tunable, problem.spec))[0].size),
        "batch_size": n,
    }
