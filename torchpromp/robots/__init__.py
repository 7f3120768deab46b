"""Robot models shipped with torchpromp (URDFs packaged as data)."""

from .wam import (
    WAM7_D7_LIBBARRETT,
    WAM7_D7_MANUAL,
    WAM7_DH,
    WAM7_JOINT_LIMITS,
    WAM_PEDESTAL_HEIGHT,
    load_serial_chain,
    wam7,
    wam7_link_points,
    wam7_urdf,
)

__all__ = [
    "WAM7_D7_LIBBARRETT",
    "WAM7_D7_MANUAL",
    "WAM7_DH",
    "WAM7_JOINT_LIMITS",
    "WAM_PEDESTAL_HEIGHT",
    "load_serial_chain",
    "wam7",
    "wam7_link_points",
    "wam7_urdf",
]
