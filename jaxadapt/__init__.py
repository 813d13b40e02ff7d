"""jaxadapt: multivariable adaptive output-feedback regulation with an adaptive observer,
as a differentiable JAX simulator (method.md restates the paper's equations)."""

import lazy_loader

# The public names are those `__init__.pyi` imports, each imported on first use: `import
# jaxadapt` and the command line then start without jax, so that the command reports a bad
# `JAX_*` value, or a bad argument, in one line before jax is ever imported. Type checkers
# read the stub.
__getattr__, _public, __all__ = lazy_loader.attach_stub(__name__, __file__)
__version__ = "0.1.0"


def __dir__() -> list[str]:
    return [*_public(), "__version__"]
