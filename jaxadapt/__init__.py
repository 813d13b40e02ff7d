"""jaxadapt: multivariable adaptive output-feedback regulation with an adaptive observer,
as a differentiable JAX simulator (method.md restates the paper's equations)."""

from .closed_loop import ClosedLoop as ClosedLoop, ClosedLoopState as ClosedLoopState, Multisine as Multisine
from .design import (
    arm_reference_model as arm_reference_model,
    arm_truth as arm_truth,
    certificate_margin as certificate_margin,
    matching_gain as matching_gain,
    place_observer_poles as place_observer_poles,
    solve_lyapunov as solve_lyapunov,
    spr_pair as spr_pair,
    to_observer_form as to_observer_form,
)
from .filters import FilterBank as FilterBank, faddeev_leverrier as faddeev_leverrier
from .metrics import summarise as summarise
from .observer import AdaptiveObserver as AdaptiveObserver
from .plants import AbstractPlant as AbstractPlant, LinearPlant as LinearPlant, TwoLinkArm as TwoLinkArm
from .regulator import AdaptiveRegulator as AdaptiveRegulator
from .scenario import Scenario as Scenario, ScenarioError as ScenarioError, from_dict as from_dict, load as load
from .setup import (
    Design as Design,
    Initial as Initial,
    initial_state as initial_state,
    make_loop as make_loop,
    perturb_estimates as perturb_estimates,
)
from .simulate import Integrator as Integrator, Rollout as Rollout, simulate as simulate

__version__ = "0.1.0"
