"""covphoto: second-order coverage control for multi-UAV photogrammetry.

The pure core (no I/O): :class:`Region` (Q), :class:`GaussianMixture` (phi),
:class:`Coverage` (H_h, H_g, centroids, the controller), :func:`plan` (kinematic
simulation to an imaging configuration) and the grid / random baselines.
"""

from covphoto.baselines import grid_configuration, random_configuration
from covphoto.coverage import Coverage, Evaluation
from covphoto.density import GaussianMixture
from covphoto.errors import InputError
from covphoto.plan import PlanResult, plan
from covphoto.region import Region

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
