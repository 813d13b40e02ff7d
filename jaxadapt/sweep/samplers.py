"""Per-sample variation for sweeps and training batches, for any plant (what varies
is what the plant declares: its sampled start and its uncertain parameters).

Sample i of a sweep depends on the seed and on i alone
(`jax.random.fold_in(PRNGKey(seed), i)`), so results do not depend on chunk
sizes or device counts. Everything here is jittable and vmappable over `index`.
"""

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._types import Array, Float
from ..assemble import Initial, perturb_estimates
from ..plants import AbstractPlant
from ..scenario import Scenario


class Sampler(eqx.Module):
    """What varies from sample to sample around a base scenario.

    - `q0_grid` (G, d): sample i starts at grid point i (basin maps); or
    - `q0_low`, `q0_high` (d,): the start uniform in the box; or neither: the base's.
      The start is the plant's `start` (an arm's q(0), a linear plant's x(0));
    - `perturb`: every entry of the uncertain parameters `perturb_keys` scaled by an
      independent U(1 - p, 1 + p) (MATLAB's `ureal(..., 'Percentage', 100 p)`);
    - `spread_*`: random initial estimates x -> x (1 + r N(0, 1)) around the base's.
    """

    q0_grid: Float[Array, "G d"] | None = None
    q0_low: Float[Array, " d"] | None = None
    q0_high: Float[Array, " d"] | None = None
    perturb: float = eqx.field(static=True, default=0.0)
    perturb_keys: tuple[str, ...] | None = eqx.field(static=True, default=None)  # None: every uncertain one
    spread_B_hat: float = eqx.field(static=True, default=0.0)
    spread_G_hat: float = eqx.field(static=True, default=0.0)
    spread_K: float = eqx.field(static=True, default=0.0)


class Sample(NamedTuple):
    plant: AbstractPlant
    initial: Initial
    values: dict  # the sampled numbers, for the results table (the plant's `columns`)


def draw(sampler: Sampler, base: Scenario, seed: int, index) -> Sample:
    """Sample `index` of the sweep `(sampler, base, seed)`."""
    plant, init = base.plant, base.initial
    key = jax.random.fold_in(jax.random.PRNGKey(seed), index)
    k_q0, k_par, k_est = jax.random.split(key, 3)
    start = plant.start_of(init.plant)
    if sampler.q0_grid is not None:
        start = sampler.q0_grid[index]
    elif sampler.q0_low is not None:
        start = jax.random.uniform(k_q0, start.shape, init.plant.dtype, sampler.q0_low, sampler.q0_high)
    plant_state = plant.with_start(init.plant, start)
    x_hat = init.x_hat
    if isinstance(base.config["observer"]["x_hat_init"], str):  # "at_rest"
        x_hat = base.nominal[2] @ plant.at_rest(plant_state)
    if sampler.perturb > 0:
        names = tuple(plant.uncertain()) if sampler.perturb_keys is None else sampler.perturb_keys
        values = [jnp.asarray(getattr(plant, k)) for k in names]
        sizes = [v.size for v in values]
        factors = jax.random.uniform(k_par, (sum(sizes),), init.plant.dtype, 1 - sampler.perturb, 1 + sampler.perturb)
        parts = jnp.split(factors, np.cumsum(sizes)[:-1])
        scaled = tuple(v * f.reshape(v.shape) for v, f in zip(values, parts))
        plant = eqx.tree_at(lambda p: tuple(getattr(p, k) for k in names), plant, scaled)
    initial = perturb_estimates(
        k_est,
        init._replace(plant=plant_state, x_hat=x_hat),
        sampler.spread_B_hat,
        sampler.spread_G_hat,
        sampler.spread_K,
    )
    return Sample(plant, initial, plant.column_values(start))


def draw_batch(sampler: Sampler, base: Scenario, seed: int, indices) -> Sample:
    """`draw` for many indices at once (leading axis)."""
    return jax.vmap(lambda i: draw(sampler, base, seed, i))(jnp.asarray(indices))
