"""Gradient-based tuning of the design constants through the rollout (issue 4).

`params` (the parametrisations), `objective` (the robust cost), `train` (the optax
loop with checkpoints), `validate` (the held-out check), `cli` (`jaxadapt tune`).
"""

from .objective import Batch as Batch, Objective as Objective, batch_loss as batch_loss, make_batch as make_batch
from .params import Frame as Frame, Tunable as Tunable, filter_spec as filter_spec, tunable_from_scenario as tunable_from_scenario
