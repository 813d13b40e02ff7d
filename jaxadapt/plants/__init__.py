"""Plants. Each module here holds one plant (an `AbstractPlant` with a `kind`) and is
imported, and so registered, when the package is: a new plant is one new file."""

import importlib
import pkgutil

from .arm import AbstractArm as AbstractArm
from .base import PLANTS as PLANTS
from .base import AbstractPlant as AbstractPlant
from .base import Field as Field
from .linear import LinearPlant as LinearPlant
from .three_link_arm import ThreeLinkArm as ThreeLinkArm
from .two_link_arm import TwoLinkArm as TwoLinkArm

for _module in pkgutil.iter_modules(__path__):
    importlib.import_module(f"{__name__}.{_module.name}")
