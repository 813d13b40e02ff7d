"""Running a sweep's rollouts: one jitted program, sharded over devices.

Each rollout is reduced to its row of numbers inside the program, so no
trajectory is ever stored. Two engines compute the same row:

- `"unrolled"` (the default): `jaxadapt.engine.simulate_batch` with the
  `SummaryReducer`, which folds every saved time into the row during the
  integration. The design is a compile-time constant of the program (its zeros
  are skipped), except the adaptation's gains, in which the controllers differ:
  they are arguments, so the adaptive and frozen controllers of a design share
  one program, traced and compiled once. A call's samples
  (consecutive chunks of a unit, joined into calls of at most `Runner.capacity`,
  as even as the chunks allow: `_groups`) are split
  evenly over the devices, each device's block padded to a fixed size
  (padding costs nothing), and `lanes` rollouts per device run at once.
- `"diffrax"`: `jax.vmap(simulate)` with `saveat_fn=trace_fn(loop, design)` and
  `summarise_trace`, the reference path, called on blocks of `lanes` rollouts
  per device (a short block padded with copies of its last sample).

The sample axis is split over the devices with `jax.shard_map` on a one-axis
`Mesh` (inputs placed with `NamedSharding`). Because XLA's CPU code for a batch
depends on the batch's size, fixing the compiled per-device shape (the engine's
queue of `QUEUE_LANES` x `lanes`, the diffrax path's block of `lanes`) is what
makes a sample's row bitwise the same for any chunk size and device count.
"""

import concurrent.futures
import functools
import importlib
import os
from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ..assemble import Design, Initial, initial_state, make_loop, vmap_calls_lapack
from ..cache import cacheable_checks, lowered_program
from ..design import plant_truth
from ..engine import reduce_batch
from ..files import finite_rows
from ..integrate import Integrator, save_times, simulate
from ..metrics import summarise_trace, summary_reducer, trace_fn
from ..scenario import Scenario
from ..unroll import _Constants
from .samplers import draw_batch
from .spec import CONTROLLERS, Case, SweepSpec, check_engine, controller_design
from .store import DEVIATIONS

AXIS = "samples"
#: engine rollouts queued per device and call, in lanes (unused places are padding, never
#: integrated); a longer queue idles less of its lanes at a call's end, and reports less often
QUEUE_LANES = 32
#: samples of one case whose draws are kept for its other controllers (about 0.5 KB each for the arm)
KEEP_DRAWN = 200_000
#: what a trajectory file keeps of the trace
TRAJECTORY_KEYS = ("y", "u", "e1", "K_norm", "margin")


class Drawn(NamedTuple):
    """A block of drawn samples: what the program needs and what the table records."""

    plant: object
    initial: Initial
    truth: tuple
    values: dict


def _relative(x, x0):
    return jnp.linalg.norm(x - x0) / jnp.maximum(jnp.linalg.norm(x0), 1e-300)


@functools.partial(jax.jit, static_argnames=("seed", "at_rest"))
def _draw(sampler, plant, initial, nominal, A, C, indices, *, seed: int, at_rest: bool) -> Drawn:
    """Samples `indices` around a base arm and its initial estimates, with the
    plants' linearised truth and the estimates' relative deviations. Everything
    is an argument, so one compiled draw serves every case of the same shapes
    (and the base arm's parameters are traced, never staged constants)."""
    base = Scenario(
        config={"observer": {"x_hat_init": "at_rest" if at_rest else None}},
        plant=plant,
        design=None,
        initial=initial,
        integrator=None,
        ts=None,
        nominal=nominal,
    )
    s = draw_batch(sampler, base, seed, indices)
    truth = jax.vmap(lambda p: plant_truth(p, A, C)[:2])(s.plant)
    dev = jax.vmap(
        lambda i: (_relative(i.B_hat, initial.B_hat), _relative(i.G_hat, initial.G_hat), _relative(i.K, initial.K))
    )(s.initial)
    return Drawn(s.plant, s.initial, truth, {**s.values, **dict(zip(DEVIATIONS, dev))})


def rollout_row(plant, initial: Initial, truth, design: Design, ts, integrator: Integrator) -> dict:
    """One rollout reduced to its numbers (`summarise_trace`), never storing the trajectory."""
    loop = make_loop(plant, design)
    r = simulate(loop, initial_state(loop, initial), ts, integrator, saveat_fn=trace_fn(loop, design))
    return summarise_trace(r.ts, r.states, r.valid, r.final, r.status, r.t_final, r.num_steps, truth)._asdict()


@functools.cache
def _program(integrator: Integrator, mesh: Mesh):
    local = jax.vmap(lambda p, i, t, d, ts: rollout_row(p, i, t, d, ts, integrator), in_axes=(0, 0, 0, None, None))
    batch, rep = PartitionSpec(AXIS), PartitionSpec()
    # check_vma=False: diffrax's while loops start from unvarying carries, which the
    # varying-manual-axes check rejects although every member is independent
    sharded = jax.shard_map(
        local, mesh=mesh, in_specs=(batch, batch, batch, rep, rep), out_specs=batch, check_vma=False
    )
    return jax.jit(sharded)


@eqx.filter_jit
def _templates(plant, design: Design, ts):
    """A controller's loop and reducer, the engine program's template, built as one
    program: op by op they are some fifty small ones, a second or two of compiling
    on an empty cache. (Bitwise the same leaves on the shipped sweeps.)"""
    return make_loop(plant, design), summary_reducer(design, ts)


@functools.cache
def _engine_program(integrator: Integrator, mesh: Mesh, lanes: int, ts: tuple, constants: _Constants, varying: tuple):
    """The engine's sweep program. `constants` holds the template loop and reducer;
    their leaves at the positions `varying` are the program's last argument instead
    (replicated), so that controllers differing only there share one program."""
    leaves, treedef = jax.tree_util.tree_flatten(constants.tree)

    def local(plants, initials, truth, count, values):
        tree = dict(enumerate(leaves)) | dict(zip(varying, values, strict=True))
        template, reducer = jax.tree_util.tree_unflatten(treedef, [tree[i] for i in range(len(leaves))])
        loop = eqx.tree_at(lambda lp: lp.plant, template, plants)
        state0 = jax.vmap(lambda i: initial_state(template, i))(initials)
        return reduce_batch(loop, state0, ts, integrator, reducer, lanes=lanes, truth=truth, count=count[0])._asdict()

    batch = PartitionSpec(AXIS)
    in_specs = (batch,) * 4 + (PartitionSpec(),)
    sharded = jax.shard_map(local, mesh=mesh, in_specs=in_specs, out_specs=batch, check_vma=False)
    return jax.jit(sharded)


@functools.cache
def _trajectory_program(integrator: Integrator):
    def one(plant, initial, design, ts):
        loop = make_loop(plant, design)
        r = simulate(loop, initial_state(loop, initial), ts, integrator, saveat_fn=trace_fn(loop, design))
        return {**{k: getattr(r.states, k) for k in TRAJECTORY_KEYS}, "valid": r.valid, "status": r.status}

    return jax.jit(jax.vmap(one, in_axes=(0, 0, None, None)))


def _to_host(tree):
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        tree = multihost_utils.process_allgather(tree, tiled=True)
    return jax.tree_util.tree_map(np.asarray, tree)


def sweep_devices(spec: SweepSpec, devices=None) -> list:
    """The devices a sweep runs on: `devices` (default: all), or only the first where
    `--engine diffrax` vmaps a plant whose vector field calls LAPACK: such programs
    side by side can hang XLA's CPU client (`jaxadapt.assemble.vmap_calls_lapack`).
    The rows are the same on any device count."""
    devices = list(jax.devices() if devices is None else devices)
    if spec.engine == "diffrax" and len(devices) > 1:
        for case in spec.cases:
            sc = case.scenario
            if vmap_calls_lapack(sc.plant, np.shape(sc.initial.plant), sc.design.C.shape[0]):
                return devices[:1]
    return devices


class Runner:
    """Runs chunks of a sweep on `devices` (default: all, `jax.devices()`; one for
    `sweep_devices`' reason)."""

    def __init__(self, spec: SweepSpec, devices=None):
        self.spec = spec
        self.devices = sweep_devices(spec, devices)
        self.mesh = Mesh(np.array(self.devices), (AXIS,))
        self.block = spec.lanes * len(self.devices)
        # the engine's per-device queue, fixed (not sized to the chunk or the device
        # count) so that every chunk runs the same compiled program, bit for bit
        self.device_block = spec.lanes * QUEUE_LANES
        rep = NamedSharding(self.mesh, PartitionSpec())
        self._compiled = {}
        self._engines = {}
        self._replicated = {}
        self._drawn_case, self._drawn = None, {}
        self._draw_programs = {}
        for case in spec.cases:
            for controller in spec.controllers:
                design = controller_design(case.scenario.design, controller)
                self._replicated[case.name, controller] = jax.device_put((design, jnp.asarray(case.scenario.ts)), rep)

    def _draw_args(self, case: Case) -> tuple[tuple, dict]:
        sc = case.scenario
        at_rest = isinstance(sc.config["observer"]["x_hat_init"], str)
        return (case.sampler, sc.plant, sc.initial, sc.nominal, sc.design.A, sc.design.C), {
            "seed": self.spec.seed,
            "at_rest": at_rest,
        }

    @property
    def _index_block(self) -> jax.ShapeDtypeStruct:
        """A block of `lanes` sample indices, as the sampler's program takes them."""
        return jax.ShapeDtypeStruct((self.spec.lanes,), np.asarray(0).dtype)

    def _draw_key(self, case: Case) -> tuple:
        """What the compiled sampler of `case` depends on: cases with equal keys share one."""
        args, static = self._draw_args(case)
        return (
            jax.tree_util.tree_structure(args),
            *[jax.typeof(x) for x in jax.tree_util.tree_leaves(args)],
            *static.items(),
        )

    def _draw_program(self, case: Case) -> Callable:
        """`_draw` for `case` compiled ahead of time for a block of `lanes`, one program
        for every case of the same shapes (`_draw_key`), so that it can compile in a
        pool thread."""
        args, static = self._draw_args(case)
        if (key := self._draw_key(case)) not in self._draw_programs:
            self._draw_programs[key] = _draw.lower(*args, self._index_block, **static).compile()
        compiled = self._draw_programs[key]
        return lambda idx: compiled(*args, idx)

    def draw(self, case: Case, indices) -> Drawn:
        """Samples `indices` of `case`, drawn `lanes` at a time (a fixed compiled batch).
        The current case's draws are kept, read-only (up to `KEEP_DRAWN` samples): its
        next controller runs the same samples in the same calls."""
        indices = np.asarray(indices)
        if self._drawn_case != case.name:
            self._drawn_case, self._drawn = case.name, {}
        if (key := indices.tobytes()) in self._drawn:
            return self._drawn[key]
        fn, lanes = self._draw_program(case), self.spec.lanes
        padded = np.concatenate([indices, np.repeat(indices[-1:], (-len(indices)) % lanes)])
        parts = [jax.device_get(fn(jnp.asarray(padded[i : i + lanes]))) for i in range(0, len(padded), lanes)]
        drawn = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs)[: len(indices)], *parts)
        if sum(len(k) for k in self._drawn) + len(key) <= KEEP_DRAWN * indices.itemsize:
            jax.tree_util.tree_map(lambda x: x.setflags(write=False), drawn)
            self._drawn[key] = drawn
        return drawn

    @property
    def capacity(self) -> int:
        """Rollouts one call runs at full speed: the engine's queues on every device
        (more lanes finish together, so fewer idle at a call's end), else one block."""
        return self.device_block * len(self.devices) if self.spec.engine == "unrolled" else self.block

    def _padded(self, indices):
        indices = np.asarray(indices)
        pad = (-len(indices)) % self.block
        return np.concatenate([indices, np.repeat(indices[-1:], pad)]) if pad else indices

    def _place(self, arrays):
        sharding = NamedSharding(self.mesh, PartitionSpec(AXIS))

        def put(x):
            x = np.asarray(x)
            return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

        return jax.tree_util.tree_map(put, arrays)

    def chunk(self, case: Case, controller: str, indices, on_block: Callable[[int], None] | None = None) -> dict:
        """Rows (dict of arrays, one entry per index) of samples `indices` of `case`."""
        if self.spec.engine == "unrolled":
            return self._engine_chunk(case, controller, indices, on_block)
        indices = np.asarray(indices)
        padded = self._padded(indices)
        drawn = self.draw(case, padded)
        design, ts = self._replicated[case.name, controller]
        program = _program(case.scenario.integrator, self.mesh)
        blocks = []
        for start in range(0, len(padded), self.block):
            part = jax.tree_util.tree_map(lambda x: x[start : start + self.block], drawn)
            # dispatched, not waited on; traced cacheable (the sweep's save grid is validated)
            with cacheable_checks():
                blocks.append(program(*self._place((part.plant, part.initial, part.truth)), design, ts))
        results = []
        for b, out in enumerate(blocks):
            results.append(_to_host(out))
            if on_block is not None:
                on_block(min(self.block, len(indices) - b * self.block))
        rows = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs)[: len(indices)], *results)
        values = jax.tree_util.tree_map(lambda x: x[: len(indices)], drawn.values)
        return {"index": indices, **values, **rows}

    def engine_program(self, case: Case, controller: str):
        """The engine program of a case and controller, what it is built from, and its
        controller's arguments. It puts each lane's plant in the template's place, so
        only the plant's structure is compiled in: cases that differ in their base arm
        alone share one program. The controllers' templates differ in the adaptation's
        gains only (`controller_design`); those leaves are arguments, so the
        controllers of a case share one program too (it traces and compiles once)."""
        if case.name not in self._engines:
            sc = case.scenario
            ts = np.asarray(sc.ts)
            ones = jax.tree_util.tree_map(np.ones_like, sc.plant)
            trees = {}
            for c in CONTROLLERS:  # all of them, whichever the spec runs: the same program
                design = controller_design(sc.design, c)
                trees[c] = _templates(ones, design, ts)
            flat = {c: jax.tree_util.tree_flatten(t) for c, t in trees.items()}
            (leaves, treedef), *others = flat.values()
            if any(td != treedef for _, td in others):  # pragma: no cover - controllers of other structures
                raise ValueError("the controllers' loops differ in structure")
            varying = tuple(i for i, x in enumerate(leaves) if any(not np.array_equal(x, ls[i]) for ls, _ in others))
            constants = _Constants(next(iter(trees.values())))
            parts = (sc.integrator, self.mesh, self.spec.lanes, tuple(ts.tolist()), constants, varying)
            key = ("engine", sc.integrator, len(self.devices), self.devices[0].platform, *parts[2:4], constants.tree)
            values = {c: tuple(ls[i] for i in varying) for c, (ls, _) in flat.items()}
            self._engines[case.name] = (_engine_program(*parts), (*key, varying), values)
        program, key, values = self._engines[case.name]
        return program, key, values[controller]

    def engine_lowered(self, case: Case, controller: str) -> jax.stages.Lowered:
        """The engine program of a case and controller lowered for a call (every
        device's queue), or loaded (`jaxadapt.cache.lowered_program`)."""
        program, key, values = self.engine_program(case, controller)
        d, q = len(self.devices), self.device_block
        batch, rep = NamedSharding(self.mesh, PartitionSpec(AXIS)), NamedSharding(self.mesh, PartitionSpec())
        args, static = self._draw_args(case)
        one = _draw.eval_shape(*args, self._index_block, **static)  # shapes only
        shapes = jax.tree_util.tree_map(
            lambda x: jax.ShapeDtypeStruct((d * q, *x.shape[1:]), x.dtype, sharding=batch),
            (one.plant, one.initial, one.truth),
        )
        values = tuple(jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=rep) for v in map(jnp.asarray, values))
        return lowered_program(program, (*shapes, jax.ShapeDtypeStruct((d,), np.int32, sharding=batch), values), key)

    def prepare(self, units, draws=(), idle: Callable[[], None] | None = None) -> None:
        """Compile the engine programs of `units` ((case, controller) pairs) before the
        first chunk: each is lowered (or loaded, `engine_lowered`) while the one before
        compiles, and the compiles run side by side, so that on a cold cache they share
        the machine's cores. The samplers compile first, and `draws` ((case, indices)
        pairs, kept for the chunks: `draw`) are drawn meanwhile, in this thread, for
        as long as a compile runs; then `idle` is called, in this thread, if one still
        runs (the sweep imports its plotting there)."""
        futures = {}
        firsts = {}  # a case per distinct sampler program: cases of the same shapes share one
        for case, _ in units:
            firsts.setdefault(self._draw_key(case), case)
        workers = max(1, min(len(units), os.cpu_count() or 1)) + len(firsts)
        pool = concurrent.futures.ThreadPoolExecutor(max_workers=workers)
        try:
            # the samplers compile first, beside the engine programs' traces (compiling
            # runs no program, so it is safe in a pool thread)
            samplers = [pool.submit(self._draw_program, case) for case in firsts.values()]
            for case, controller in units:
                program = self.engine_program(case, controller)[0]
                if program not in self._compiled and program not in futures:
                    futures[program] = pool.submit(self.engine_lowered(case, controller).compile)
            # the draws run here, one at a time, never beside another program: they solve
            # batches of matrices, and two such programs at once can hang XLA's CPU
            # client (benchmarks/repro_thread_deadlock.py)
            for f in samplers:
                f.result()
            for case, indices in draws:
                if all(f.done() for f in futures.values()):
                    break  # the rest are drawn when their calls come
                self.draw(case, indices)
            if idle is not None and not all(f.done() for f in futures.values()):
                idle()
            self._compiled.update({program: f.result() for program, f in futures.items()})
        finally:  # interrupted: do not wait for the compiles
            pool.shutdown(wait=False, cancel_futures=True)

    def _engine_chunk(self, case: Case, controller: str, indices, on_block) -> dict:
        indices = np.asarray(indices)
        drawn = self.draw(case, indices)
        program, _, values = self.engine_program(case, controller)
        if program not in self._compiled:
            self.prepare([(case, controller)])
        compiled = self._compiled[program]
        values = jax.device_put(tuple(map(jnp.asarray, values)), NamedSharding(self.mesh, PartitionSpec()))
        d, q = len(self.devices), self.device_block
        rows = []
        for start in range(0, len(indices), d * q):
            part = np.arange(start, min(start + d * q, len(indices)))
            pieces = np.array_split(part, d)  # even over the devices
            counts = np.array([len(p) for p in pieces], np.int32)
            take = np.concatenate(
                [np.concatenate([p, np.repeat(p[-1:] if len(p) else part[-1:], q - len(p))]) for p in pieces]
            )
            block = jax.tree_util.tree_map(lambda x: x[take], (drawn.plant, drawn.initial, drawn.truth))
            out = _to_host(compiled(*jax.tree_util.tree_leaves((self._place((*block, counts)), values))))
            keep = np.concatenate([d_ * q + np.arange(c) for d_, c in enumerate(counts)])
            rows.append(jax.tree_util.tree_map(lambda x: x[keep], out))
            if on_block is not None:
                on_block(len(part))
        rows = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *rows)
        return {"index": indices, **drawn.values, **rows}

    def trajectories(self, case: Case, controller: str, count: int) -> dict:
        """Downsampled traces (every `trajectory_dt`) of the first `count` samples."""
        indices = np.arange(min(count, case.n))
        drawn = self.draw(case, indices)
        ts = save_times(float(case.scenario.ts[-1]), self.spec.trajectory_dt)
        design = controller_design(case.scenario.design, controller)
        out = _trajectory_program(case.scenario.integrator)(drawn.plant, drawn.initial, design, jnp.asarray(ts))
        out = jax.device_get(out)  # computed whole on every process (not sharded): no gather
        out["valid"] = out["valid"] & finite_rows([out[k] for k in TRAJECTORY_KEYS], lead=2)
        return {"t": ts, "index": indices, **out, **jax.device_get(drawn.values)}


def _groups(todo, capacity: int):
    """Consecutive chunks of one case and controller, joined into calls of at most
    `capacity` rollouts (a larger chunk runs alone), as even in size as the chunks
    allow: the lanes of a call idle while its last rollouts finish, so two calls of
    5,000 waste less than one of 8,000 and one of 2,000. A row depends only on its
    sample, so this changes how fast the rows come, never what they are."""
    run = []
    for item in todo:
        case, controller, _, start, _ = item
        if run and ((run[0][0].name, run[0][1]) != (case.name, controller) or run[-1][4] != start):
            yield from _even(run, capacity)
            run = []
        run.append(item)
    if run:
        yield from _even(run, capacity)


def _even(run, capacity: int):
    """`run` (consecutive chunks) cut into the fewest contiguous calls of at most
    `capacity` rollouts (or single chunks), each cut at the chunk boundary nearest
    an even share."""
    cum = np.cumsum([stop - start for *_, start, stop in run])
    for calls in range(max(1, -(-int(cum[-1]) // capacity)), len(run) + 1):
        cuts = [int(np.argmin(np.abs(cum - cum[-1] * k / calls))) + 1 for k in range(1, calls)]
        parts = [run[i:j] for i, j in zip([0, *cuts], [*cuts, len(run)])]
        sizes = [sum(stop - start for *_, start, stop in p) for p in parts]
        if all(parts) and all(size <= capacity or len(p) == 1 for p, size in zip(parts, sizes)):
            return parts
    return [[item] for item in run]


def _first_draws(groups) -> list:
    """The first case's samples as its calls will ask for them (as many as `Runner.draw`
    keeps), to be drawn while the programs compile."""
    spans = {}
    for group in groups:
        case, begin, end = group[0][0], group[0][3], group[-1][4]
        if case.name == groups[0][0][0].name and sum(spans.values()) + end - begin <= KEEP_DRAWN:
            spans.setdefault((begin, end), end - begin)
    return [(groups[0][0][0], np.arange(begin, end)) for begin, end in spans]


def run_sweep(
    spec: SweepSpec, out, *, resume: bool = False, devices=None, progress: bool = True, plots: bool = True
) -> dict:
    """Run (or resume) a sweep into folder `out`: chunks, rollouts.csv, summary.json, plots.

    **Arguments:** `spec` from `load_spec`; `resume` continues a sweep already in
    `out` (refused if its sweep file changed); `devices` to shard over (default
    all); `progress` shows a tqdm bar (rollouts done, rate, ETA) on stderr;
    `plots` writes DIR/plots/*.png.

    **Returns:** the summary (as written to summary.json).
    """
    from tqdm import tqdm

    from . import report
    from .store import Store

    check_engine(spec)
    writer = jax.process_index() == 0
    store = Store(out, spec, resume=resume, writer=writer)
    runner = Runner(spec, devices)
    todo = [c for c in store.chunks() if not store.has_chunk(c[0].name, c[1], c[2])]
    done = spec.total - sum(stop - start for *_, start, stop in todo)
    bar = tqdm(
        total=spec.total,
        initial=done,
        unit="rollout",
        desc=spec.name,
        disable=not (progress and writer),
        dynamic_ncols=True,
        smoothing=0.1,
    )
    try:
        units = {(case.name, controller): (case, controller) for case, controller, *_ in todo}
        groups = list(_groups(todo, runner.capacity))
        if units and spec.engine == "unrolled":
            bar.set_postfix_str(f"compiling {len(units)} program(s), or loading them from the cache")
            # matplotlib's import (about 0.4 s) made while a cold compile runs, not after the rollouts
            idle = functools.partial(importlib.import_module, ".plots", __package__) if plots else None
            runner.prepare(units.values(), _first_draws(groups), idle)
            bar.unpause()  # the rate and the time left count the rollouts only
        for group in groups:
            case, controller, first, begin = group[0][:4]
            last, end = group[-1][2], group[-1][4]
            span = f"chunk {first}" if first == last else f"chunks {first}-{last}"
            bar.set_postfix_str(f"{case.name}/{controller} {span}", refresh=False)
            rows = runner.chunk(case, controller, np.arange(begin, end), on_block=bar.update)  # chunks are contiguous
            for _, _, k, start, stop in group:  # each chunk stored on its own, as computed alone
                part = slice(start - begin, stop - begin)
                store.write_chunk(case.name, controller, k, jax.tree_util.tree_map(lambda x: x[part], rows))
    finally:
        bar.close()
    if spec.trajectories:
        for case, controller in spec.units():
            if not store.trajectory_path(case.name, controller).exists():
                store.write_trajectories(
                    case.name, controller, runner.trajectories(case, controller, spec.trajectories)
                )
    if not writer:  # multi-host: process 0 holds every row (all-gathered) and writes the outputs
        return {}
    rows = store.rows()
    store.write_table(rows)
    summary = report.write_summary(out, spec, rows)
    if plots:
        from .plots import write_plots

        write_plots(out, spec, rows)
    return summary
