"""Merging the shards: one MCAP recording and one LeRobot dataset, streamed shard by
shard (memory bounded by one shard)."""

from __future__ import annotations

import itertools
import json
import threading
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

import torch

from ..io import Recorder, read_recording
from .model import Model
from .outdir import atomic_write_text, read_json, remove_path

#: Marker a shard's own LeRobot export leaves when it is complete: {"episodes": n}.
LEROBOT_DONE = "lerobot_done.json"


def recorder_options(model: Model) -> dict:
    """The :class:`~torchpromp.io.Recorder` options of a run's recordings (every shard's
    and the merged file's: the merge copies chunks only between equal layouts). WAM
    recipes: joint names and URDF for Foxglove's URDF layer, ``/tf`` from the arm's
    kinematics, everything in the arm's base frame; the obstacles as the recipe states
    them (vertical cylinders from ``bottom`` to ``top`` about the plane's height)."""
    recipe = model.recipe
    o = recipe.obstacles
    opts: dict = {}
    if o.count and o.shape == "cylinder":
        opts.update(obstacle_shape="cylinder", obstacle_extent=(o.bottom, o.top))
    if recipe.lifted:
        opts["obstacle_height"] = recipe.task_space.height
    if model.kin is None:
        return opts
    from ..robots import wam7_urdf

    return {**opts, "robot_joint_names": model.kin.joint_names,
            "robot_description": wam7_urdf(), "kinematics": model.kin,
            "frame_id": model.kin.frame_names[0]}


def _env(context: dict, obstacles, radii) -> torch.Tensor:
    """``observation.environment_state`` of one trajectory: the exploration targets,
    the obstacle centres and their radii, the confidences ``xi`` (``Recipe.env_names``)."""
    parts = [context["targets"].reshape(-1)]
    if obstacles is not None:
        parts += [obstacles.reshape(-1), radii.reshape(-1)]
    if "xi" in context:  # per-trajectory confidences
        parts.append(context["xi"].reshape(-1))
    return torch.cat(parts)


def _lerobot_writer(model: Model, root: Path, extras: dict):
    from ..io.lerobot import LeRobotWriter

    recipe = model.recipe
    names = model.kin.joint_names if model.kin is not None else None
    return LeRobotWriter(root, recipe.fps, recipe.state_dim, recipe.env_dim, task=recipe.task,
                         robot_type=recipe.robot, dof_names=names,
                         env_names=recipe.env_names(), **extras)


def _extras(context: dict) -> dict:
    """The lift's per-episode features where the trajectory has them: the elbow branch
    and the swivel angle (``LeRobotWriter``'s ``branch`` / ``swivel``)."""
    return {k: True for k in ("branch", "swivel") if k in context}


def export_lerobot_from_shards(paths: list[Path], root: Path, model: Model) -> int:
    """Stream the solved trajectories of the shard recordings, in order, into one LeRobot
    dataset at ``root`` (one episode each); memory is bounded by one shard.

    ``observation.environment_state`` is the exploration targets, the obstacle centres
    and their radii, flattened (``Recipe.env_names``)."""
    writer = None
    try:
        for path in paths:
            for r in read_recording(path).trajectories:
                if not r.info.get("feasible", False):
                    continue
                if writer is None:
                    writer = _lerobot_writer(model, root, _extras(r.context))
                writer.add_episode(r.t, r.q, r.qd, _env(r.context, r.obstacles,
                                                        r.obstacle_radii),
                                   **_episode_extras(r.context))
    finally:
        if writer is not None:
            writer.close()
    return 0 if writer is None else writer.num_episodes


def _episode_extras(context: dict) -> dict:
    return {k: context[k] for k in ("branch", "swivel") if k in context}


def export_shard_episodes(model: Model, shard_dir: Path, t: torch.Tensor,
                          episodes: list[tuple]) -> int:
    """The shard's solved trajectories, from the tensors just recorded, into the shard's
    own LeRobot dataset ``shard_dir/lerobot`` (none when nothing was solved: a dataset
    without episodes cannot be loaded), then the :data:`LEROBOT_DONE` marker. Each of
    ``episodes`` is ``(q (T, d), qd (T, d), context, {"obstacles", "obstacle_radii"} or
    {})``: what :meth:`Recorder.write_trajectory` was given, so the dataset is the one
    :func:`export_shard_lerobot` reads back from the recording."""
    root = shard_dir / "lerobot"
    remove_path(root)
    if episodes:
        with _lerobot_writer(model, root, _extras(episodes[0][2])) as writer:
            for q, qd, context, obs in episodes:
                writer.add_episode(t, q, qd, _env(context, obs.get("obstacles"),
                                                  obs.get("obstacle_radii")),
                                   **_episode_extras(context))
    atomic_write_text(shard_dir / LEROBOT_DONE, json.dumps({"episodes": len(episodes)}))
    return len(episodes)


def merge_recordings(paths: Iterable[Path], out: Path, metadata: dict[str, str],
                     **recorder_options) -> int:
    """Concatenate shard recordings into one MCAP file, bit-exact; returns the count.
    ``recorder_options`` go to :class:`Recorder` (joint names, robot description, ...).
    Shards written with the same options and their first index (as ``run_shard`` writes
    them) are copied chunk by chunk as bytes; others are decoded and written again."""
    n = 0
    with Recorder(out, metadata, **recorder_options) as rec:
        for path in paths:
            n += rec.append_recording(path)
    return n


def export_shard_lerobot(model: Model, shard_dir: Path) -> int:
    """The solved trajectories of one shard's recording into its own LeRobot dataset
    ``shard_dir/lerobot``, then the :data:`LEROBOT_DONE` marker; nothing when the shard
    already exported them from its tensors (``run_shard`` does). Runs in the worker
    that recorded the shard, so the export is as parallel as the shards."""
    done = read_json(shard_dir / LEROBOT_DONE)
    if done is not None and isinstance(done.get("episodes"), int) and (
            not done["episodes"] or (shard_dir / "lerobot" / "meta" / "info.json").is_file()):
        return done["episodes"]
    root = shard_dir / "lerobot"
    remove_path(root)
    recording = shard_dir / "trajectories.mcap"
    n = export_lerobot_from_shards([recording], root, model)
    atomic_write_text(shard_dir / LEROBOT_DONE, json.dumps({"episodes": n}))
    return n


def shard_episodes(model: Model, shard_dir: Path) -> int:
    """Episodes of a shard's own LeRobot dataset, exporting it here first where its
    worker did not finish that (an older or interrupted shard)."""
    done = read_json(shard_dir / LEROBOT_DONE)
    if done is None or not isinstance(done.get("episodes"), int) or (
            done["episodes"] and not (shard_dir / "lerobot").is_dir()):
        from .outdir import CHECKSUMS, write_checksums

        # the shard changes: unfinished (not damaged, if this is interrupted) until its
        # checksums are written again
        remove_path(shard_dir / CHECKSUMS)
        n = export_shard_lerobot(model, shard_dir)
        write_checksums(shard_dir)  # still the shard's last write: it checks as whole
        return n
    return done["episodes"]


class _Aborted(Exception):
    """The run stopped before every shard was done: the merges stop too."""


class OrderedMerge:
    """The driver's two merges (the shards' MCAP recordings into ``mcap_out``, their
    LeRobot datasets into ``lerobot_out``), fed shard by shard in shard order: shard
    ``i`` is merged once shards ``0..i`` are all done, so the output is the same as
    merging after the last shard. With :meth:`start` both run in threads while the
    shards are still being generated (their time hides behind the workers'; nothing
    waits at the end but the last shards' merge); without it :meth:`finish` runs them
    in the calling thread.

    After :meth:`finish`: ``n_trajectories``, ``n_episodes`` (0: no LeRobot dataset
    was written) and ``seconds`` (each merge's CPU time, waits excluded); where one
    failed, ``failed`` names it (``"merge"`` or ``"lerobot"``)."""

    def __init__(self, model: Model, shard_dirs: list[Path], mcap_out: Path,
                 lerobot_out: Path, metadata: dict[str, str], recorder_options: dict):
        self.model, self.dirs = model, list(shard_dirs)
        self.mcap_out, self.lerobot_out = mcap_out, lerobot_out
        self.metadata, self.recorder_options = metadata, recorder_options
        self.n_trajectories = self.n_episodes = 0
        self.seconds = {"merge": 0.0, "lerobot": 0.0}
        self._done = [False] * len(self.dirs)
        self._aborted = False
        self._cond = threading.Condition()
        self._threads: list[threading.Thread] = []
        self._error: BaseException | None = None  # a thread's, for finish() to raise
        self.failed: str | None = None
        self._merges = (("merge", self._merge_mcap), ("lerobot", self._merge_lerobot))

    def shard_done(self, index: int) -> None:
        with self._cond:
            self._done[index] = True
            self._cond.notify_all()

    def start(self) -> None:
        for name, fn in self._merges:
            th = threading.Thread(target=self._guarded, args=(name, fn), daemon=True,
                                  name=f"torchpromp-{name}")
            th.start()
            self._threads.append(th)

    def finish(self) -> None:
        """Wait for both merges (or run them here); re-raise the first one's error."""
        if not self._threads:
            for name, fn in self._merges:
                self._timed(name, fn)
            return
        for th in self._threads:
            th.join()
        if self._error is not None:
            raise self._error

    def abort(self) -> None:
        """Stop the merges at the next shard (the partial outputs stay partial)."""
        with self._cond:
            self._aborted = True
            self._cond.notify_all()
        for th in self._threads:
            th.join()

    # -------------------------------------------------------------- internals
    def _in_order(self) -> Iterator[Path]:
        for i, shard_dir in enumerate(self.dirs):
            with self._cond:
                while not (self._done[i] or self._aborted):
                    self._cond.wait()
                if self._aborted:
                    raise _Aborted
            yield shard_dir

    def _timed(self, name: str, fn) -> None:
        t0 = time.thread_time()
        try:
            fn()
        except _Aborted:
            raise
        except BaseException:
            self.failed = self.failed or name
            raise
        finally:
            self.seconds[name] += time.thread_time() - t0

    def _guarded(self, name: str, fn) -> None:
        try:
            self._timed(name, fn)
        except _Aborted:
            pass
        except BaseException as exc:  # re-raised by finish() in the driver's thread
            self._error = self._error or exc

    def _merge_mcap(self) -> None:
        self.n_trajectories = merge_recordings(
            (d / "trajectories.mcap" for d in self._in_order()), self.mcap_out,
            self.metadata, **self.recorder_options)

    def _merge_lerobot(self) -> None:
        if self._threads:  # pyarrow's import (0.3 s) while the workers start, not later
            import pyarrow.parquet  # noqa: F401
        roots = (d / "lerobot" for d in self._in_order() if shard_episodes(self.model, d))
        first = next(roots, None)
        if first is None:  # a dataset without episodes cannot be loaded: write none
            return
        from ..io.lerobot_merge import merge_lerobot  # lerobot is heavy: load on use

        # streams the shards' datasets, one row group at a time: byte-identical to one
        # export of all episodes, memory flat in n
        self.n_episodes = merge_lerobot(itertools.chain([first], roots), self.lerobot_out)
