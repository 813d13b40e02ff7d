"""Per-sample variation for sweeps and training batches.

Sample i of a sweep depends on the seed and on i alone
(`jax.random.fold_in(PRNGKey(seed), i)`), so results do not depend on chunk
sizes or device counts. Everything here is jittable and vmappable over `index`.
"""

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from .._types import Array, Float
from ..plants import TwoLinkArm
from ..scenario import Scenario
from ..setup import Initial, perturb_estimates

ARM_PARAMETERS = ("L1", "L2", "M1", "M2")


class Sampler(eqx.Module):
    """What varies from sample to sample around a base scenario.

    - `q0_grid` (G, 2): sample i takes grid point i (basin maps); or
    - `q0_low`, `q0_high` (2,): q(0) uniform in the box; or neither: the base q(0);
    - `perturb`: each of `perturb_keys` scaled by an independent U(1 - p, 1 + p)
      (MATLAB's `ureal(..., 'Percentage', 100 p)`);
    - `spread_*`: random initial estimates x -> x (1 + r N(0, 1)) around the base's.
    """

    q0_grid: Float[Array, "G 2"] | None = None
    q0_low: Float[Array, " 2"] | None = None
    q0_high: Float[Array, " 2"] | None = None
    perturb: float = eqx.field(static=True, default=0.0)
    perturb_keys: tuple[str, ...] = eqx.field(static=True, default=ARM_PARAMETERS)
    spread_B_hat: float = eqx.field(static=True, default=0.0)
    spread_G_hat: float = eqx.field(static=True, default=0.0)
    spread_K: float = eqx.field(static=True, default=0.0)


class Sample(NamedTuple):
    plant: TwoLinkArm
    initial: Initial
    values: dict  # the sampled numbers, for the results table


def draw(sampler: Sampler, base: Scenario, seed: int, index) -> Sample:
    """Sample `index` of the sweep `(sampler, base, seed)`."""
    if not isinstance(base.plant, TwoLinkArm):
        raise ValueError("sweep samplers vary the two-link arm; the base scenario must be one")
    key = jax.random.fold_in(jax.random.PRNGKey(seed), index)
    k_q0, k_par, k_est = jax.random.split(key, 3)
    init = base.initial
    q0 = init.plant[:2]
    if sampler.q0_grid is not None:
        q0 = sampler.q0_grid[index]
    elif sampler.q0_low is not None:
        q0 = jax.random.uniform(k_q0, (2,), init.plant.dtype, sampler.q0_low, sampler.q0_high)
    plant_state = init.plant.at[:2].set(q0)
    x_hat = init.x_hat
    if isinstance(base.config["observer"]["x_hat_init"], str):  # "at_rest"
        x_hat = base.nominal[2] @ jnp.concatenate([q0, jnp.zeros(2, q0.dtype)])
    params = {k: getattr(base.plant, k) for k in (*ARM_PARAMETERS, "g")}
    if sampler.perturb > 0:
        factors = jax.random.uniform(
            k_par, (len(sampler.perturb_keys),), init.plant.dtype, 1 - sampler.perturb, 1 + sampler.perturb
        )
        for name, f in zip(sampler.perturb_keys, factors):
            params[name] = params[name] * f
    initial = perturb_estimates(
        k_est,
        init._replace(plant=plant_state, x_hat=x_hat),
        sampler.spread_B_hat,
        sampler.spread_G_hat,
        sampler.spread_K,
    )
    values = {"q1_0": q0[0], "q2_0": q0[1], **{k: params[k] for k in ARM_PARAMETERS}}
    return Sample(TwoLinkArm(**params), initial, values)


def draw_batch(sampler: Sampler, base: Scenario, seed: int, indices) -> Sample:
    """`draw` for many indices at once (leading axis)."""
    return jax.vmap(lambda i: draw(sampler, base, seed, i))(jnp.asarray(indices))
