"""Obstacle avoidance for ProMPs (paper Section IV, Eqs. 16-18), and the
whole-trajectory, whole-arm version: :func:`avoid`, its :class:`AvoidResult` and
:class:`AvoidStatus`.

``api`` holds the entry point and its input checks, ``paper`` the paper's exact
reduction, ``scp`` the trajectory mode.
"""

from .api import avoid
from .result import AvoidResult, AvoidStatus, PointsFn

__all__ = ["AvoidResult", "AvoidStatus", "PointsFn", "avoid"]
