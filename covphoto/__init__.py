"""covphoto: second-order coverage control for multi-UAV photogrammetry.

The pure core (no I/O): :class:`Region` (Q), :class:`GaussianMixture` (phi),
:class:`Coverage` (H_h, H_g, centroids, the controller), :func:`plan` (kinematic
simulation to an imaging configuration) and the grid / random baselines.

The names below are imported on first use (PEP 562), as scipy does its submodules: the maths pulls in
scipy.spatial, shapely and numba (1.2 s here), which ``covphoto --version``, ``covphoto sim`` and a
command's bad-input message do not need.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from covphoto.errors import InputError

if TYPE_CHECKING:  # what static tools see; at run time, __getattr__ below
    from covphoto.baselines import grid_configuration, random_configuration
    from covphoto.coverage import Coverage, Evaluation
    from covphoto.density import GaussianMixture
    from covphoto.plan import PlanResult, plan
    from covphoto.region import Region

#: Each public name and the module that defines it.
_LAZY = {
    "Coverage": "covphoto.coverage",
    "Evaluation": "covphoto.coverage",
    "GaussianMixture": "covphoto.density",
    "PlanResult": "covphoto.plan",
    "Region": "covphoto.region",
    "grid_configuration": "covphoto.baselines",
    "plan": "covphoto.plan",
    "random_configuration": "covphoto.baselines",
}

__all__ = [
    "Coverage",
    "Evaluation",
    "GaussianMixture",
    "InputError",
    "PlanResult",
    "Region",
    "grid_configuration",
    "plan",
    "random_configuration",
]
__version__ = "0.1.0"


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'covphoto' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
