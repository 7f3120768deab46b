"""The 7-DoF Barrett WAM: shipped URDF, joint limits and link points.

The URDF (``wam7.urdf`` beside this file) is written from Barrett's published
standard DH table (``T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``, base frame
at the shoulder); :data:`WAM7_DH` is that table. At ``q = 0`` the flange is at
``(0, 0, 0.91)`` in the shoulder frame with identity rotation (``d7 = 0.06``, the
manual's value; libbarrett uses 0.0609, see :func:`wam7`).

pytorch-kinematics 0.10 parses URDF origins in float32 and keeps them in float32
even after ``chain.to(torch.float64)``, so its float64 forward kinematics is off
the DH product by ~2e-8. :func:`load_serial_chain` rebuilds every static offset in
float64 from the URDF's own numbers, so float64 kinematics matches the DH product
to round-off (and float32 chains get correctly rounded offsets); the joint axes are
rebuilt the same way.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from importlib import resources

import pytorch_kinematics as pk
import pytorch_kinematics.transforms as pk_tf
import torch
from pytorch_kinematics.urdf_parser_py.urdf import URDF
from torch import Tensor

from .kinematics import Kinematics, LinkPoints

__all__ = [
    "WAM7_ACCELERATION_LIMITS",
    "WAM7_D7_LIBBARRETT",
    "WAM7_D7_MANUAL",
    "WAM7_DH",
    "WAM7_JOINT_LIMITS",
    "WAM7_LINK_RADII",
    "WAM7_VELOCITY_LIMITS",
    "WAM_PEDESTAL_HEIGHT",
    "load_serial_chain",
    "wam7",
    "wam7_arm_points",
    "wam7_chain",
    "wam7_link_points",
    "wam7_mirror_posture",
    "wam7_urdf",
]

_PI_2 = math.pi / 2

#: Barrett's standard DH table, one row per joint: ``(a, alpha, d, theta_offset)``.
WAM7_DH: tuple[tuple[float, float, float, float], ...] = (
    (0.0, -_PI_2, 0.0, 0.0),
    (0.0, _PI_2, 0.0, 0.0),
    (0.045, -_PI_2, 0.55, 0.0),
    (-0.045, _PI_2, 0.0, 0.0),
    (0.0, -_PI_2, 0.3, 0.0),
    (0.0, _PI_2, 0.0, 0.0),
    (0.0, 0.0, 0.06, 0.0),
)

#: Joint limits in radians, ``(lower, upper)`` per joint (Barrett's table).
WAM7_JOINT_LIMITS: tuple[tuple[float, float], ...] = (
    (-2.6, 2.6),
    (-2.0, 2.0),
    (-2.8, 2.8),
    (-0.9, 3.1),
    (-4.76, 1.24),
    (-1.6, 1.6),
    (-3.0, 3.0),
)

#: Joint speed limits (rad/s), joints 1-7: the OWD driver's defaults for real WAMs, as
#: the Personal Robotics Lab's HERB description records them (herb_description,
#: config/wam_params.urdf.xacro, "the default values used in OWD as of 7/15/2013").
#: Barrett publishes no per-joint speed limit (its manual gives position limits; its
#: safety module limits Cartesian speed, 1 m/s at the elbow and end point by default),
#: so these are software operating defaults, not hardware ratings.
WAM7_VELOCITY_LIMITS: tuple[float, ...] = (0.75, 0.75, 2.0, 2.0, 2.5, 2.5, 2.5)
#: Joint acceleration limits (rad/s^2), joints 1-7. Nobody publishes per-joint
#: acceleration limits for the WAM (the only ones around are planners' defaults, e.g.
#: MoveIt's 1 rad/s^2 for every joint of its WAM configuration, which a plain 8 s reach
#: round two bottles already meets on joint 1). These are ours, by a stated rule: each
#: joint reaches its speed limit (:data:`WAM7_VELOCITY_LIMITS`) from rest in 0.5 s.
WAM7_ACCELERATION_LIMITS: tuple[float, ...] = tuple(v / 0.5 for v in WAM7_VELOCITY_LIMITS)

#: Radii (m) of the cylinders that enclose the WAM's links around the skeleton of
#: :func:`wam7_link_points`: upper arm (shoulder -> elbow), forearm (elbow -> wrist
#: centre), hand (wrist -> flange). Rounded up from the outer diameters on Barrett's
#: WAM outline drawings: the upper arm's ~11 cm (its elbow housing is the widest
#: part), the forearm's ~9 cm tube and wrist housing, the ~9 cm wrist differential.
#: Conservative envelopes, not a mesh.
WAM7_LINK_RADII: tuple[float, float, float] = (0.06, 0.045, 0.045)

WAM7_D7_MANUAL = 0.06  # Barrett's manual (used by the shipped URDF)
WAM7_D7_LIBBARRETT = 0.0609  # libbarrett's configuration files
WAM_PEDESTAL_HEIGHT = 0.346  # shoulder above the mounting base on the usual pedestal

_URDF_FILE = "wam7.urdf"
_BASE_JOINT_CHILD = "wam_shoulder"
_FLANGE = "wam_flange"


def wam7_urdf() -> str:
    """The shipped WAM URDF as a string."""
    return resources.files(__package__).joinpath(_URDF_FILE).read_text(encoding="utf-8")


def _rpy_matrix(xyz: Sequence[float], rpy: Sequence[float]) -> Tensor:
    """URDF origin -> float64 homogeneous ``(4, 4)``: translate(xyz) Rz(y) Ry(p) Rx(r)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), \
        math.cos(y), math.sin(y)
    m = torch.eye(4, dtype=torch.float64)
    m[:3, :3] = torch.tensor([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ], dtype=torch.float64)
    m[:3, 3] = torch.tensor([float(v) for v in xyz], dtype=torch.float64)
    return m


def _origin_matrix(origin) -> Tensor:
    if origin is None:
        return torch.eye(4, dtype=torch.float64)
    return _rpy_matrix(origin.xyz or (0.0, 0.0, 0.0), origin.rpy or (0.0, 0.0, 0.0))


def load_serial_chain(
    urdf: str,
    end_link: str,
    root_link: str = "",
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
    overrides: dict[str, Tensor] | None = None,
) -> pk.SerialChain:
    """Build a pytorch-kinematics ``SerialChain`` whose static offsets are exact.

    The chain is built (in float32, as the parser does), moved to ``dtype`` and
    ``device``, and then every frame's static offset (link origin times joint
    origin) and every joint axis (normalised) is recomputed in float64 from the
    URDF text and rounded once to ``dtype``.

    Parameters
    ----------
    urdf: URDF XML text.
    end_link, root_link: the serial chain's end and (optional) root link names.
    overrides: ``{child link name: (4, 4) transform}`` replacing the origin of the
        joint that ends in that link (e.g. a base mount or a tool offset).
    """
    if not isinstance(urdf, str):
        raise TypeError(f"urdf must be the URDF text (str), got {type(urdf).__name__}")
    robot = URDF.from_xml_string(urdf)
    if end_link not in robot.link_map:
        raise ValueError(f"end_link {end_link!r} is not a link of the URDF; "
                         f"links are {sorted(robot.link_map)}")
    if root_link and root_link not in robot.link_map:
        raise ValueError(f"root_link {root_link!r} is not a link of the URDF")
    joint_origin = {j.child: _origin_matrix(j.origin) for j in robot.joints}
    for name, mat in (overrides or {}).items():
        if name not in joint_origin:
            raise ValueError(f"override {name!r} is not the child link of any joint")
        mat = torch.as_tensor(mat, dtype=torch.float64).cpu()
        if mat.shape != (4, 4):
            raise ValueError(f"override {name!r} must be a (4, 4) transform, got "
                             f"{tuple(mat.shape)}")
        joint_origin[name] = mat
    link_origin = {name: _origin_matrix(link.origin) for name, link in robot.link_map.items()}

    chain = pk.build_serial_chain_from_urdf(urdf, end_link, root_link)
    chain = chain.to(dtype=dtype, device=device)  # SerialChain must exist before .to()
    offsets = []
    for i in range(chain._num_frames):
        name = chain.idx_to_frame[i]
        if i == 0:  # SerialChain makes its root the origin of the chain
            offsets.append(torch.eye(4, dtype=torch.float64))
        else:
            offsets.append(link_origin[name] @ joint_origin[name])
    exact = torch.stack(offsets).to(dtype=chain.dtype, device=chain.device)
    # pytorch-kinematics' FK kernel reads _static_offsets; the per-frame objects
    # are kept consistent for its other code paths.
    chain._static_offsets = exact
    for i, frame in enumerate(chain._serial_frames):
        if i == 0:
            continue
        frame.link.offset = None
        frame.joint.offset = pk_tf.Transform3d(matrix=exact[i].clone(), dtype=chain.dtype,
                                               device=chain.device)
        chain.link_offsets[i] = None
        chain.joint_offsets[i] = exact[i].unsqueeze(0)
    # the joint axes too: parsed in float32 and normalised there, so (0.6, 0, 0.8) is
    # off the unit axis by ~1e-8; normalised in float64 from the URDF's own numbers
    axis = {j.name: _unit_axis(j) for j in robot.joints}
    names = chain.get_joint_parameter_names()
    chain.axes = torch.stack([axis[n] for n in names]).to(dtype=chain.dtype,
                                                          device=chain.device)
    moving = [f for f in chain._serial_frames if f.joint.joint_type != "fixed"]
    for f in moving:
        f.joint.axis = axis[f.joint.name].to(dtype=chain.dtype, device=chain.device)
    if moving:
        chain._serial_dof_axes = torch.stack([f.joint.axis for f in moving])
    return chain


def _unit_axis(joint) -> Tensor:
    a = torch.tensor([float(v) for v in (joint.axis or (0.0, 0.0, 1.0))], dtype=torch.float64)
    return a / a.norm()


def _base_matrix(base_offset) -> Tensor:
    if base_offset is None:
        return torch.eye(4, dtype=torch.float64)
    b = torch.as_tensor(base_offset, dtype=torch.float64).detach().cpu()
    if b.shape == (3,):
        m = torch.eye(4, dtype=torch.float64)
        m[:3, 3] = b
        return m
    if b.shape == (4, 4):
        if not torch.allclose(b[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)):
            raise ValueError("base_offset as a (4, 4) matrix must be homogeneous "
                             "(last row 0 0 0 1)")
        rot = b[:3, :3]
        if not torch.allclose(rot.mT @ rot, torch.eye(3, dtype=torch.float64), atol=1e-9):
            raise ValueError("base_offset's rotation block must be orthonormal")
        return b
    raise ValueError(f"base_offset must be a translation (3,) or a homogeneous (4, 4) "
                     f"transform, got shape {tuple(b.shape)}")


def wam7(
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
    base_offset: Sequence[float] | Tensor | None = None,
    d7: float = WAM7_D7_MANUAL,
) -> Kinematics:
    """The 7-DoF Barrett WAM as a :class:`~torchpromp.robots.Kinematics`, ready for every
    task-space function (``tp.robots.task_mean(promp, tp.robots.wam7(), t)``); its
    pytorch-kinematics chain is :attr:`Kinematics.chain` (or :func:`wam7_chain`).
    ``Kinematics(wam7(), enforce_limits=True)`` rewraps it with other settings.
    Parameters as :func:`wam7_chain`."""
    return Kinematics(wam7_chain(dtype, device, base_offset, d7))


def wam7_chain(
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
    base_offset: Sequence[float] | Tensor | None = None,
    d7: float = WAM7_D7_MANUAL,
) -> pk.SerialChain:
    """The 7-DoF Barrett WAM as a pytorch-kinematics ``SerialChain``.

    The chain's root is the mounting base ``wam_base``, its end frame the tool
    flange ``wam_flange`` (DH frame 7), with Barrett's joint limits
    (``chain.get_joint_limits()``). Offsets are exact in float64 (see
    :func:`load_serial_chain`).

    Parameters
    ----------
    dtype, device: of the chain; inputs to it must match (``Kinematics`` converts).
    base_offset: pose of the shoulder (DH frame 0) in the base frame, a translation
        ``(3,)`` or a homogeneous ``(4, 4)``; None (default) puts the base at the
        shoulder. On the usual pedestal use ``(0, 0, WAM_PEDESTAL_HEIGHT)``.
    d7: flange distance from the wrist, 0.06 (manual, default) or
        :data:`WAM7_D7_LIBBARRETT`.
    """
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise TypeError(f"dtype must be a floating torch.dtype, got {dtype!r}")
    if not (isinstance(d7, int | float) and math.isfinite(d7)):
        raise ValueError(f"d7 must be a finite number (metres), got {d7!r}")
    flange = torch.eye(4, dtype=torch.float64)
    flange[2, 3] = float(d7)
    overrides = {_BASE_JOINT_CHILD: _base_matrix(base_offset), _FLANGE: flange}
    return load_serial_chain(wam7_urdf(), _FLANGE, dtype=dtype, device=device,
                             overrides=overrides)


def wam7_link_points(n_upper_arm: int = 5, n_forearm: int = 5, n_hand: int = 2,
                     d7: float = WAM7_D7_MANUAL) -> LinkPoints:
    """Points along the WAM's kinematic skeleton, for link-obstacle clearance.

    Evenly spaced points on the three segments shoulder -> elbow (on
    ``wam_link3``), elbow -> wrist centre (on ``wam_link4``) and wrist centre ->
    flange (on ``wam_link7``), end points included once. The segments are the
    skeleton of the DH model, not the arm's surface: add the link radius to the
    clearance. ``d7`` must match the chain's (see :func:`wam7`).

    Returns :class:`~torchpromp.robots.kinematics.LinkPoints` with
    ``n_upper_arm + n_forearm + n_hand + 1`` points: each segment contributes its
    start and ``n - 1`` interior points, and the flange closes the last one.
    """
    for name, n in (("n_upper_arm", n_upper_arm), ("n_forearm", n_forearm), ("n_hand", n_hand)):
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"{name} must be an int >= 1, got {n!r}")
    a3, d3 = WAM7_DH[2][0], WAM7_DH[2][2]
    a4, d5 = WAM7_DH[3][0], WAM7_DH[4][2]
    # Elbow = DH frame 3 origin, at (a3, 0, d3) in wam_link3. Wrist centre = DH
    # frame 5 origin, at (a4, -d5, 0) in wam_link4 (Rx(+pi/2) maps z to -y).
    # The hand runs from the wrist centre (origin of wam_link7) along its z axis.
    segments = (
        ("wam_link3", (0.0, 0.0, 0.0), (a3, 0.0, d3), n_upper_arm, False),
        ("wam_link4", (0.0, 0.0, 0.0), (a4, -d5, 0.0), n_forearm, False),
        ("wam_link7", (0.0, 0.0, 0.0), (0.0, 0.0, d7), n_hand, True),
    )
    links: list[str] = []
    offsets: list[Tensor] = []
    for link, start, end, n, closed in segments:
        s = torch.arange(n + int(closed), dtype=torch.float64) / n
        a = torch.tensor(start, dtype=torch.float64)
        b = torch.tensor(end, dtype=torch.float64)
        offsets.append(a + s[:, None] * (b - a))
        links += [link] * s.numel()
    return LinkPoints(tuple(links), torch.cat(offsets))



def wam7_arm_points(link_radii: Sequence[float] = WAM7_LINK_RADII, tool_length: float = 0.0,
                    spacing: float = 0.05, d7: float = WAM7_D7_MANUAL
                    ) -> tuple[LinkPoints, Tensor]:
    """Points along the whole arm, each with the radius it must keep from obstacles.

    The skeleton of :func:`wam7_link_points` with points no more than ``spacing``
    apart on each segment (upper arm, forearm, hand), each carrying its link's
    radius from ``link_radii``, and, with ``tool_length > 0``, a tool along the
    flange's z axis sampled the same way with the hand's radius. Spheres of radius
    ``R`` at points ``s`` apart cover a cylinder of radius ``sqrt(R^2 - (s/2)^2)``
    around their segment, so each point's radius is ``sqrt(r^2 + (s/2)^2)``: a
    clearance held at the points holds for the link's whole cylinder.

    Returns ``(points, radii)``: :class:`LinkPoints` ``P`` and ``(P,)`` float64.
    """
    radii = tuple(float(r) for r in link_radii)
    if len(radii) != 3 or not all(math.isfinite(r) and r >= 0 for r in radii):
        raise ValueError(f"link_radii must be 3 radii >= 0 (upper arm, forearm, hand), "
                         f"got {link_radii!r}")
    if not (isinstance(tool_length, int | float) and 0 <= tool_length < math.inf):
        raise ValueError(f"tool_length must be a length >= 0 (m), got {tool_length!r}")
    if not (isinstance(spacing, int | float) and spacing > 0):
        raise ValueError(f"spacing must be a positive length (m), got {spacing!r}")
    a3, d3 = WAM7_DH[2][0], WAM7_DH[2][2]
    a4, d5 = WAM7_DH[3][0], WAM7_DH[4][2]
    n_up = max(1, math.ceil(math.hypot(a3, d3) / spacing))
    n_fore = max(1, math.ceil(math.hypot(a4, d5) / spacing))
    n_hand = max(1, math.ceil((d7 + tool_length) / spacing))
    pts = wam7_link_points(n_up, n_fore, n_hand, d7 + tool_length)
    r = torch.tensor([radii[0]] * n_up + [radii[1]] * n_fore + [radii[2]] * (n_hand + 1),
                     dtype=torch.float64)
    # the spheres at the samples cover the link's cylinder between them
    step = torch.tensor([math.hypot(a3, d3) / n_up] * n_up + [math.hypot(a4, d5) / n_fore]
                        * n_fore + [(d7 + tool_length) / n_hand] * (n_hand + 1),
                        dtype=torch.float64)
    return pts, (r.square() + (step / 2).square()).sqrt()


def wam7_mirror_posture(q: Tensor) -> Tensor:
    """The WAM posture mirrored through the shoulder's x-z plane, ``q (*B, 7)``.

    Joints about vertical-in-the-zero-pose axes (1, 3, 5, 7) change sign, the others
    keep theirs: the mirrored arm reaches the mirrored flange position with the
    mirrored orientation. Joint 5's limits are not symmetric, so where ``-q5`` falls
    outside them the wrist takes its other branch (``q5 -/+ pi``, ``q6 -> -q6``),
    which points the tool along the same axis with the flange rolled by ``pi`` about
    it (free for a symmetric tool). Used to put the elbow on the other side.
    """
    sign = torch.tensor([-1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0], dtype=q.dtype,
                        device=q.device)
    m = q * sign
    lo5, hi5 = WAM7_JOINT_LIMITS[4]
    out = (m[..., 4] < lo5) | (m[..., 4] > hi5)
    q5 = torch.where(m[..., 4] > hi5, m[..., 4] - math.pi, m[..., 4] + math.pi)
    m = m.clone()
    m[..., 4] = torch.where(out, q5, m[..., 4])
    m[..., 5] = torch.where(out, -m[..., 5], m[..., 5])
    return m
