"""torchpromp: Probabilistic Movement Primitives in PyTorch.

Demonstration-free contextual ProMPs with obstacle avoidance, after Colomé &
Torras, "Demonstration-free contextualized probabilistic movement primitives,
further enhanced with obstacle avoidance".

The maths (``basis``, ``promp``, ``conditioning``, ``init``, ``contextual``,
``avoidance``) is imported here; the robot, recording, dataset and generation
layers are submodules that import the maths, never the reverse:
``torchpromp.robots``, ``torchpromp.kinematics``, ``torchpromp.taskspace``,
``torchpromp.recording``, ``torchpromp.lerobot_io``, ``torchpromp.recipe``,
``torchpromp.generate``.
"""

from . import robots
from .avoidance import AvoidResult, AvoidStatus, avoid
from .basis import GaussianBasis
from .contextual import ContextualProMP, SyntheticData, synthesize
from .init import from_endpoints, min_jerk
from .promp import ProMP, product

__version__ = "0.1.0"

__all__ = [
    "AvoidResult",
    "AvoidStatus",
    "ContextualProMP",
    "GaussianBasis",
    "ProMP",
    "SyntheticData",
    "__version__",
    "avoid",
    "from_endpoints",
    "min_jerk",
    "product",
    "robots",
    "synthesize",
]
