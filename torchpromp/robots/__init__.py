"""Robots: the Barrett WAM model (URDF packaged as data), batched kinematics, task-space
marginals, conditioning and avoidance, and inverse kinematics."""

from .ik import solve_ik
from .kinematics import Kinematics, LinkPoints
from .wam import (
    WAM7_ACCELERATION_LIMITS,
    WAM7_D7_LIBBARRETT,
    WAM7_D7_MANUAL,
    WAM7_DH,
    WAM7_JOINT_LIMITS,
    WAM7_LINK_RADII,
    WAM7_VELOCITY_LIMITS,
    WAM_PEDESTAL_HEIGHT,
    load_serial_chain,
    wam7,
    wam7_arm_points,
    wam7_chain,
    wam7_link_points,
    wam7_mirror_posture,
    wam7_urdf,
)

__all__ = [
    "WAM7_ACCELERATION_LIMITS",
    "WAM7_D7_LIBBARRETT",
    "WAM7_D7_MANUAL",
    "WAM7_DH",
    "WAM7_JOINT_LIMITS",
    "WAM7_LINK_RADII",
    "WAM7_VELOCITY_LIMITS",
    "WAM_PEDESTAL_HEIGHT",
    "Kinematics",
    "LinkPoints",
    "load_serial_chain",
    "solve_ik",
    "wam7",
    "wam7_arm_points",
    "wam7_chain",
    "wam7_link_points",
    "wam7_mirror_posture",
    "wam7_urdf",
]
