"""torchpromp: Probabilistic Movement Primitives in PyTorch.

Demonstration-free contextual ProMPs with obstacle avoidance, after Colomé &
Torras, "Demonstration-free contextualized probabilistic movement primitives,
further enhanced with obstacle avoidance".

The package is layered; each layer imports only the ones above it. Every name below
is loaded on first use (``import torchpromp`` itself loads nothing, not even torch):

- the maths: ``basis``, ``promp``, ``conditioning``, ``prior``, ``contextual``
  (and ``_linalg``), and on top of them ``control`` (the ProMP feedback controller) and
  ``policy_search`` (contextual REPS);
- ``avoid``: obstacle avoidance (paper mode and trajectory mode);
- ``robots``: the Barrett WAM, kinematics, task space, inverse kinematics
  (loads pytorch-kinematics: imported on first use of ``tp.robots``);
- ``io``: MCAP recordings and LeRobot datasets (imported on first use);
- ``jobs``: the recipe-driven main job and the command line (imported on first use).
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from . import control, io, jobs, policy_search, robots
    from ._linalg import get_validate_args, set_validate_args
    from .avoid import AvoidResult, AvoidStatus, avoid
    from .basis import GaussianBasis
    from .blending import product
    from .contextual import ContextualProMP, SyntheticData, synthesize
    from .control import FeedbackController
    from .distributions import TrajectoryDistribution
    from .divergence import kl_divergence
    from .jobs.generate import generate
    from .jobs.recipe import Recipe, RecipeError, load_recipe
    from .policy_search import ContextualREPS
    from .prior import from_endpoints, min_jerk
    from .promp import ProMP, ViaPointShapeWarning

__version__ = "0.1.0"

# Everything is loaded on first attribute access (PEP 562), so that ``import torchpromp``
# costs nothing until it is used: the command line answers --help, --version and a bad
# recipe without loading torch.
_LAZY_MODULES = ("control", "policy_search", "robots", "io", "jobs", "plotting")
# name -> the module that defines it
_LAZY_NAMES = {
    "get_validate_args": "torchpromp._linalg",
    "set_validate_args": "torchpromp._linalg",
    "AvoidResult": "torchpromp.avoid",
    "AvoidStatus": "torchpromp.avoid",
    "avoid": "torchpromp.avoid",
    "GaussianBasis": "torchpromp.basis",
    "product": "torchpromp.blending",
    "ContextualProMP": "torchpromp.contextual",
    "SyntheticData": "torchpromp.contextual",
    "synthesize": "torchpromp.contextual",
    "FeedbackController": "torchpromp.control",
    "TrajectoryDistribution": "torchpromp.distributions",
    "kl_divergence": "torchpromp.divergence",
    "ContextualREPS": "torchpromp.policy_search",
    "from_endpoints": "torchpromp.prior",
    "min_jerk": "torchpromp.prior",
    "ProMP": "torchpromp.promp",
    "ViaPointShapeWarning": "torchpromp.promp",
    "generate": "torchpromp.jobs.generate",
    "load_recipe": "torchpromp.jobs.recipe",
    "Recipe": "torchpromp.jobs.recipe",
    "RecipeError": "torchpromp.jobs.recipe",
}


class _Package(types.ModuleType):
    """``tp.avoid`` is the function, also once the import system has loaded the
    subpackage of the same name (it then binds the subpackage on its parent)."""

    def __setattr__(self, name: str, value: Any) -> None:
        if name == "avoid" and isinstance(value, types.ModuleType):
            value = value.avoid
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package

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
        value = getattr(importlib.import_module(_LAZY_NAMES[name]), name)
        globals()[name] = value  # found directly from now on
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY_MODULES) | set(_LAZY_NAMES))
