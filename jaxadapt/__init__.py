"""jaxadapt: multivariable adaptive output-feedback regulation with an adaptive observer,
as a differentiable JAX simulator (method.md restates the paper's equations)."""

import importlib

# Each public name and the module that defines it, imported on first use: `import jaxadapt`
# and the command line then start without jax, so that the command reports a bad `JAX_*`
# value, or a bad argument, in one line before jax is ever imported.
_EXPORTS = {
    "Design": "assemble",
    "Initial": "assemble",
    "initial_state": "assemble",
    "make_loop": "assemble",
    "perturb_estimates": "assemble",
    "ClosedLoop": "closed_loop",
    "ClosedLoopState": "closed_loop",
    "Multisine": "closed_loop",
    "arm_reference_model": "design",
    "certificate_margin": "design",
    "matching_gain": "design",
    "nominal_initialisation": "design",
    "place_observer_poles": "design",
    "plant_truth": "design",
    "solve_lyapunov": "design",
    "spr_pair": "design",
    "to_observer_form": "design",
    "ConfigError": "errors",
    "FilterBank": "filters",
    "faddeev_leverrier": "filters",
    "summarise": "metrics",
    "AdaptiveObserver": "observer",
    "ObserverState": "observer",
    "AbstractArm": "plants",
    "AbstractPlant": "plants",
    "LinearPlant": "plants",
    "ThreeLinkArm": "plants",
    "TwoLinkArm": "plants",
    "AdaptiveRegulator": "regulator",
    "RegulatorState": "regulator",
    "Scenario": "scenario",
    "ScenarioError": "scenario",
    "from_dict": "scenario",
    "load": "scenario",
    "Integrator": "integrate",
    "Rollout": "integrate",
    "Status": "integrate",
    "simulate": "integrate",
}
__all__ = list(_EXPORTS)
__version__ = "0.1.0"


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'jaxadapt' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
