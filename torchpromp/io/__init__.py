"""Input and output: MCAP recordings of generated trajectories and
LeRobot datasets.

MCAP (``schemas``, ``mcap_writer``, ``mcap_reader``, ``mcap_recovery``):

One MCAP file per generation run; every trajectory becomes one chunk, with messages on

- ``/joint_states``: ``sensor_msgs/msg/JointState`` (ROS 2 ``ros2msg`` schema, CDR), one
  message per time step: what Foxglove's URDF layer and ROS tools play;
- ``/tf``: ``tf2_msgs/msg/TFMessage`` (CDR), every link in its parent's frame, each
  step (with a robot's kinematics), so Foxglove moves the URDF on ``/robot_description``;
- ``/ee_path``: ``foxglove.PosesInFrame`` (protobuf, Foxglove's own schema), the
  end-effector path;
- ``/scene``: ``foxglove.SceneUpdate`` (protobuf), obstacles as spheres or vertical
  cylinders and the mean +/- 2 sigma tube as a line with ellipsoids;
- ``/torchpromp/primitive``: ``torchpromp.Primitive`` (JSON Schema), each distinct
  primitive once (weight mean and covariance, basis, duration, noise), in the chunk of
  the first trajectory that follows it;
- ``/torchpromp/trajectory``: ``torchpromp.Trajectory`` (JSON Schema), the exact tensors
  of the trajectory and its context; written last, so its presence commits the chunk.

Exact tensors are JSON objects ``{"dtype": "float64", "shape": [T, d], "data": <base64>}``
whose data is the tensor's little-endian bytes, so float64 (and float32) values come
back bit-identical. Two metadata records describe the run: ``torchpromp.run`` (the
caller's strings: recipe, seed, ...) and ``torchpromp.format`` (library and format
versions, compression). Nothing wall-clock enters the file: log times are derived from
the trajectory index and the trajectory's own times (trajectories are laid end to end on
one timeline with a fixed gap), so the same content gives a byte-identical file.

Crash safety: each :meth:`Recorder.write_trajectory` ends its chunk and flushes the file,
so a killed writer loses at most the trajectory in progress. Such a file has no footer;
:func:`read_recording` refuses it and :func:`recover_recording` scans it in file order,
keeps every trajectory whose commit record arrived intact (chunk CRCs checked), and can
rewrite it as a valid, indexed file (byte-identical to what a clean run that stopped
there would have written).
LeRobot datasets: :mod:`torchpromp.io.lerobot` reads them through lerobot (an optional
dependency, imported on use) and fits ProMPs from them;
:mod:`torchpromp.io.lerobot_export` writes them (``LeRobotWriter``, ``export_lerobot``)
and :mod:`torchpromp.io.lerobot_merge` merges per-shard datasets by streaming
(``merge_lerobot``), both with pyarrow alone (:mod:`torchpromp.io.lerobot_format` and
:mod:`torchpromp.io.lerobot_stats` restate the pieces of lerobot's format and
statistics they need).
"""

from .mcap_reader import iter_joint_states, read_recording, summarize
from .mcap_recovery import recover_recording
from .mcap_writer import Recorder
from .schemas import PrimitiveRecord, Recording, RecordingError, TrajectoryRecord

__all__ = [
    "PrimitiveRecord",
    "Recorder",
    "Recording",
    "RecordingError",
    "TrajectoryRecord",
    "iter_joint_states",
    "read_recording",
    "recover_recording",
    "summarize",
]
