"""torchpromp: Probabilistic Movement Primitives in PyTorch.

Demonstration-free contextual ProMPs with obstacle avoidance, after Colomé &
Torras, "Demonstration-free contextualized probabilistic movement primitives,
further enhanced with obstacle avoidance".
"""

from .basis import GaussianBasis
from .contextual import ContextualProMP, SyntheticData, synthesize
from .init import from_endpoints, min_jerk
from .promp import ProMP, product

__version__ = "0.1.0"

__all__ = [
    "ContextualProMP",
    "GaussianBasis",
    "ProMP",
    "SyntheticData",
    "__version__",
    "from_endpoints",
    "min_jerk",
    "product",
    "synthesize",
]
