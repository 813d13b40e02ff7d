"""Gradient-based tuning of the design constants through the rollout (issue 4).

`params` (the parametrisations), `hurwitz` (the full-matrix G0 and A_m, Hurwitz
with a margin), `objective` (the robust cost), `config` (tune files), `train` (the
optax loop with checkpoints), `search` (random search and CMA-ES at equal budget),
`validate` (the held-out check), `cli` (`jaxadapt tune`). docs/tuning.md explains
the choices.
"""

from .config import Problem as Problem
from .config import load_problem as load_problem
from .hurwitz import HurwitzFactors as HurwitzFactors
from .objective import Batch as Batch
from .objective import Objective as Objective
from .objective import batch_loss as batch_loss
from .objective import make_batch as make_batch
from .params import Frame as Frame
from .params import Tunable as Tunable
from .params import filter_spec as filter_spec
from .params import tunable_from_scenario as tunable_from_scenario
