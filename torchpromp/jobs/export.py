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


def merge_recordings(paths: Iterable[Path], out: Path, metadata: dict[str, str],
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


def export_shard_lerobot(model: Model, shard_dir: Path) -> int:
    """The solved trajectories of one shard's recording into its own LeRobot dataset
    ``shard_dir/lerobot`` (none when nothing was solved: a dataset without episodes
    cannot be loaded), then the :data:`LEROBOT_DONE` marker. Runs in the worker that
    recorded the shard, so the export is as parallel as the shards."""
    root = shard_dir / "lerobot"
    remove_path(root)
    recording = shard_dir / "trajectories.mcap"
    solved = sum(bool(r.info.get("feasible", False))
                 for r in read_recording(recording).trajectories)
    n = export_lerobot_from_shards([recording], root, model) if solved else 0
    atomic_write_text(shard_dir / LEROBOT_DONE, json.dumps({"episodes": n}))
    return n


def shard_episodes(model: Model, shard_dir: Path) -> int:
    """Episodes of a shard's own LeRobot dataset, exporting it here first where its
    worker did not finish that (an older or interrupted shard)."""
    done = read_json(shard_dir / LEROBOT_DONE)
    if done is None or not isinstance(done.get("episodes"), int) or (
            done["episodes"] and not (shard_dir / "lerobot").is_dir()):
        return export_shard_lerobot(model, shard_dir)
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
        if self._threads:  # lerobot's import (2 s: torchvision, datasets) while the
            from ..io.lerobot_export import _lerobot_utils  # workers start, not later

            _lerobot_utils()
        roots = (d / "lerobot" for d in self._in_order() if shard_episodes(self.model, d))
        first = next(roots, None)
        if first is None:  # a dataset without episodes cannot be loaded: write none
            return
        from ..io.lerobot_merge import merge_lerobot  # lerobot is heavy: load on use

        # streams the shards' datasets, one row group at a time: byte-identical to one
        # export of all episodes, memory flat in n
        self.n_episodes = merge_lerobot(itertools.chain([first], roots), self.lerobot_out)
