"""The public names of `jaxadapt`, for type checkers and for the lazy import in `__init__.py`."""

from .assemble import Design as Design
from .assemble import Initial as Initial
from .assemble import initial_state as initial_state
from .assemble import make_loop as make_loop
from .assemble import perturb_estimates as perturb_estimates
from .closed_loop import ClosedLoop as ClosedLoop
from .closed_loop import ClosedLoopState as ClosedLoopState
from .closed_loop import Multisine as Multisine
from .design import arm_reference_model as arm_reference_model
from .design import certificate_margin as certificate_margin
from .design import matching_gain as matching_gain
from .design import nominal_initialisation as nominal_initialisation
from .design import place_observer_poles as place_observer_poles
from .design import plant_truth as plant_truth
from .design import solve_lyapunov as solve_lyapunov
from .design import spr_pair as spr_pair
from .design import to_observer_form as to_observer_form
from .errors import ConfigError as ConfigError
from .filters import FilterBank as FilterBank
from .filters import faddeev_leverrier as faddeev_leverrier
from .integrate import Integrator as Integrator
from .integrate import Rollout as Rollout
from .integrate import Status as Status
from .integrate import simulate as simulate
from .metrics import summarise as summarise
from .observer import AdaptiveObserver as AdaptiveObserver
from .observer import ObserverState as ObserverState
from .plants import AbstractArm as AbstractArm
from .plants import AbstractPlant as AbstractPlant
from .plants import LinearPlant as LinearPlant
from .plants import ThreeLinkArm as ThreeLinkArm
from .plants import TwoLinkArm as TwoLinkArm
from .regulator import AdaptiveRegulator as AdaptiveRegulator
from .regulator import RegulatorState as RegulatorState
from .scenario import Scenario as Scenario
from .scenario import ScenarioError as ScenarioError
from .scenario import from_dict as from_dict
from .scenario import load as load

__version__: str
