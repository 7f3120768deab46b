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
from ._linalg import get_validate_args, set_validate_args
from .avoid import AvoidResult, AvoidStatus, avoid
from .basis import GaussianBasis
from .blending import product
from .contextual import ContextualProMP, SyntheticData, synthesize
from .control import FeedbackController
from .distributions import TrajectoryDistribution
from .divergence import kl_divergence
from .policy_search import ContextualREPS
from .prior import from_endpoints, min_jerk
from .promp import ProMP, ViaPointShapeWarning

if TYPE_CHECKING:
    from . import io, jobs, robots
    from .jobs.generate import generate
    from .jobs.recipe import Recipe, RecipeError, load_recipe

__version__ = "0.1.0"

# Wings whose import loads a heavy dependency, loaded on first attribute access.
_LAZY_MODULES = ("robots", "io", "jobs", "plotting")
# The main job from Python: name -> module, loaded on first access.
_LAZY_NAMES = {
    "generate": "torchpromp.jobs.generate",
    "load_recipe": "torchpromp.jobs.recipe",
    "Recipe": "torchpromp.jobs.recipe",
    "RecipeError": "torchpromp.jobs.recipe",
}

__all__ = [
    "AvoidResult",
    "AvoidStatus",
    "ContextualProMP",
    "ContextualREPS",
    "FeedbackController",
    "GaussianBasis",
    "ProMP",
    "Recipe",
    "RecipeError",
    "SyntheticData",
    "TrajectoryDistribution",
    "ViaPointShapeWarning",
    "__version__",
    "avoid",
    "control",
    "from_endpoints",
    "generate",
    "get_validate_args",
    "io",
    "jobs",
    "kl_divergence",
    "load_recipe",
    "min_jerk",
    "policy_search",
    "product",
    "robots",
    "set_validate_args",
    "synthesize",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY_MODULES:
        return importlib.import_module(f".{name}", __name__)
    if name in _LAZY_NAMES:
        return getattr(importlib.import_module(_LAZY_NAMES[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY_MODULES) | set(_LAZY_NAMES))
