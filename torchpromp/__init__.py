"""torchpromp: Probabilistic Movement Primitives in PyTorch.

Demonstration-free contextual ProMPs with obstacle avoidance, after Colomé &
Torras, "Demonstration-free contextualized probabilistic movement primitives,
further enhanced with obstacle avoidance".

The package is layered; each layer imports only the ones above it:

- the maths: ``basis``, ``promp``, ``conditioning``, ``prior``, ``contextual``
  (and ``_linalg``), and on top of them ``control`` (the ProMP feedback controller) and
  ``policy_search`` (contextual REPS), imported here;
- ``avoid``: obstacle avoidance (paper mode and trajectory mode), imported here;
- ``robots``: the Barrett WAM, kinematics, task space, inverse kinematics
  (loads pytorch-kinematics: imported on first use of ``tp.robots``);
- ``io``: MCAP recordings and LeRobot datasets (imported on first use);
- ``jobs``: the recipe-driven main job and the command line (imported on first use).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from . import control, policy_search
from .avoid import AvoidResult, AvoidStatus, avoid
from .basis import GaussianBasis
from .contextual import ContextualProMP, SyntheticData, synthesize
from .control import FeedbackController
from .policy_search import ContextualREPS
from .prior import from_endpoints, min_jerk
from .promp import ProMP, product

if TYPE_CHECKING:
    from . import io, jobs, robots

__version__ = "0.1.0"

# Wings whose import loads a heavy dependency, loaded on first attribute access.
_LAZY_MODULES = ("robots", "io", "jobs", "plotting")

__all__ = [
    "AvoidResult",
    "AvoidStatus",
    "ContextualProMP",
    "ContextualREPS",
    "FeedbackController",
    "GaussianBasis",
    "ProMP",
    "SyntheticData",
    "__version__",
    "avoid",
    "control",
    "from_endpoints",
    "io",
    "jobs",
    "min_jerk",
    "policy_search",
    "product",
    "robots",
    "synthesize",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY_MODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY_MODULES))
