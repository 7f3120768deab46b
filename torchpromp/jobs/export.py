"""Merging the shards: one MCAP recording and one LeRobot dataset, streamed shard by
shard (memory bounded by one shard)."""

from __future__ import annotations

from pathlib import Path

import torch

from ..io import Recorder, read_recording
from .model import Model


def export_lerobot_from_shards(paths: list[Path], root: Path, model: Model) -> int:
    """Stream the solved trajectories of the shard recordings, in order, into one LeRobot
    dataset at ``root`` (one episode each); memory is bounded by one shard.

    ``observation.environment_state`` is the exploration targets, the obstacle centres
    and their radii, flattened (``Recipe.env_names``)."""
    from ..io.lerobot import LeRobotWriter

    recipe = model.recipe
    names = model.kin.joint_names if model.kin is not None else None
    with LeRobotWriter(root, recipe.fps, recipe.state_dim, recipe.env_dim, task=recipe.task,
                       robot_type=recipe.robot, dof_names=names,
                       env_names=recipe.env_names()) as writer:
        for path in paths:
            for r in read_recording(path).trajectories:
                if not r.info.get("feasible", False):
                    continue
                parts = [r.context["targets"].reshape(-1)]
                if r.obstacles is not None:
                    parts += [r.obstacles.reshape(-1), r.obstacle_radii.reshape(-1)]
                if "xi" in r.context:  # per-trajectory confidences (Recipe.env_names)
                    parts.append(r.context["xi"].reshape(-1))
                writer.add_episode(r.t, r.q, r.qd, torch.cat(parts))
        return writer.num_episodes


def merge_recordings(paths: list[Path], out: Path, metadata: dict[str, str],
                     **recorder_options) -> int:
    """Concatenate shard recordings into one MCAP file, bit-exact; returns the count.
    ``recorder_options`` go to :class:`Recorder` (joint names, robot description)."""
    n = 0
    with Recorder(out, metadata, **recorder_options) as rec:
        for path in paths:
            shard = read_recording(path)
            ids = {pid: rec.add_primitive(p.promp(), p.name) for pid, p in shard.primitives.items()}
            for r in shard.trajectories:
                rec.write_trajectory(
                    r.t, r.q, r.qd, primitive=ids.get(r.primitive), context=r.context,
                    obstacles=r.obstacles, obstacle_radii=r.obstacle_radii, status=r.status,
                    ee_path=r.ee_path, tube=r.tube, weights=r.weights, mean=r.mean,
                    cov_factor=r.cov_factor, info=r.info)
                n += 1
    return n

