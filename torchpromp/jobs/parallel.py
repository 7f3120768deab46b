"""Running the shards of a generation in parallel: in the driver's own process, in
local worker processes, or as Ray tasks (a local instance or an existing cluster).

Every executor runs the same :func:`run_task` on a shard: :func:`run_shard` with
one intra-op torch thread, so a shard's bytes never depend on which process, how
many workers or how many cores ran it (torch's reductions round differently with
different thread counts). The model is built once by the driver and pickled to
the workers (measured: pickling a WAM model is 0.7 MB and 15 ms, rebuilding it
0.35 s per worker).

- :class:`InProcess`: shard after shard in the driver (``--workers 1``);
- :class:`LocalProcesses`: ``N`` spawned worker processes on this machine; each
  writes its shard's folder itself;
- :class:`RayTasks`: one Ray task per shard (``--ray local`` or ``--ray ADDRESS``).
  A task writes its shard in a temporary folder on its node and sends the folder's
  files back; the driver writes them into its own shards folder, ``done.json``
  last, so nodes need no shared file system.

Shards come back in completion order, as :class:`ShardRun` (the shard's result,
which worker ran it, its wall and CPU time and the worker's peak memory).

Local workers die with their driver, whatever kills it (SIGKILL included): the fork
server and every worker ask the kernel for a SIGKILL when their parent dies
(:func:`die_with_parent`, Linux' ``PR_SET_PDEATHSIG``), so no shard is written after
the driver is gone and no process holds the caller's pipes. A local Ray instance dies
with its driver as well (its agents through a reaper, :data:`_RAY_REAPER`); Ray tasks
never write in the shards folder (the driver does), so nothing is written there after
the driver is gone. Neither takes Ctrl-C: the
driver alone handles it (and stops the workers).

Seam for a per-worker export: every executor takes ``shard_export``, a picklable
module-level ``f(model, shard_dir)`` run in the worker right after the shard's
recording is written (e.g. the shard's own LeRobot episodes into
``shard_dir / "lerobot"``); whatever it writes in ``shard_dir`` reaches the
driver's shards folder with the recording (with Ray too), for the driver's merge.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import shutil
import signal
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from .._linalg import one_thread
from .model import Model
from .outdir import CHECKSUMS, write_checksums
from .shard import PROGRESS_DESC, SHARD_DONE, ShardResult, peak_rss_mb, run_shard

__all__ = ["MIN_TRAJECTORIES_FOR_WORKERS", "ONE_THREAD_ENV", "RAY_INSTALL", "InProcess",
           "LocalProcesses", "RayTasks", "ShardRun", "ShardTask", "auto_workers",
           "check_executor", "default_workers", "die_with_parent", "make_executor",
           "one_thread", "prestart_workers", "ray_available", "run_task", "worker_stats"]

RAY_INSTALL = "--ray needs Ray, an optional extra: pip install 'torchpromp[ray]'"

ShardExport = Callable[[Model, Path], None]

# thread pools of the libraries under torch, Clarabel and numpy: one thread per worker
# (read when a library loads, so set in the environment a worker starts with)
ONE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


@dataclass(frozen=True)
class ShardTask:
    """Shard ``index``: ``n`` trajectories from ``seed``, into the driver's ``shard_dir``."""

    index: int
    n: int
    seed: int
    shard_dir: Path


@dataclass
class ShardRun:
    """A finished shard and what running it cost its worker."""

    result: ShardResult
    worker: str  # "host:pid"
    wall_s: float
    cpu_s: float
    peak_rss_mb: float  # the worker process's peak so far


def default_workers() -> int:
    """The number of cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


@contextlib.contextmanager
def _environ(values: dict[str, str]):
    """``os.environ`` updated with ``values`` inside the block (processes started there
    inherit it), restored afterwards."""
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


# Below this many trajectories to generate, local workers do not pay for themselves
# (the fork server's start, each worker's first shard, the merge's threads): ``workers
# = None`` then runs the shards in the driver. Measured on the cheapest recipe per
# trajectory (planar_2dof; a WAM trajectory costs more, so its crossover is lower):
# see auto_workers.
MIN_TRAJECTORIES_FOR_WORKERS = 800


def auto_workers(n_trajectories: int, n_shards: int, cores: int | None = None) -> int:
    """The number of local workers ``workers=None`` uses for ``n_trajectories`` still
    to generate in ``n_shards`` shards: one per core (at most one per shard), or 1 (in
    the driver) where the job is too small for workers to pay for their start."""
    cores = default_workers() if cores is None else cores
    if n_trajectories < MIN_TRAJECTORIES_FOR_WORKERS:
        return 1
    return max(1, min(cores, n_shards))


def check_executor(workers: int | None, ray: str | None) -> None:
    """Refuse bad ``workers`` / ``ray`` arguments (before any work is done); ``workers``
    None is :func:`auto_workers`' choice."""
    if workers is not None and (not isinstance(workers, int) or isinstance(workers, bool)
                                or workers < 1):
        raise ValueError(f"workers must be a positive int or None, got {workers!r}")
    if ray is not None and (not isinstance(ray, str) or not ray):
        raise ValueError(f"ray must be 'local' or a cluster address, got {ray!r}")


def run_task(model: Model, task: ShardTask, shard_dir: Path | None = None,
             progress: tqdm | None = None, shard_export: ShardExport | None = None) -> ShardRun:
    """Run one shard with one torch thread into ``shard_dir`` (default ``task.shard_dir``);
    its last write is the checksum of every file it wrote (:func:`write_checksums`)."""
    shard_dir = task.shard_dir if shard_dir is None else shard_dir
    wall, cpu = time.perf_counter(), time.process_time()
    with one_thread():
        result = run_shard(model, task.index, task.n, task.seed, shard_dir, progress)
        if shard_export is not None:
            if progress is not None:
                progress.set_description_str(f"shard {task.index}: exporting")
            shard_export(model, shard_dir)
            if progress is not None:
                progress.set_description_str(PROGRESS_DESC)
        write_checksums(shard_dir)
    return ShardRun(result, f"{socket.gethostname()}:{os.getpid()}", time.perf_counter() - wall,
                    time.process_time() - cpu, peak_rss_mb())


# -------------------------------------------------------------------- executors
class InProcess:
    """Shards one after another in the driver; the bar advances per trajectory."""

    name = "in-process"

    def __init__(self, model: Model, shard_export: ShardExport | None = None):
        self.model, self.shard_export, self.workers = model, shard_export, 1

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        return None

    def imap(self, tasks: Iterable[ShardTask], progress: tqdm | None = None
             ) -> Iterator[ShardRun]:
        for task in tasks:
            yield run_task(self.model, task, progress=progress, shard_export=self.shard_export)


# What a worker imports on its first shard beyond this module, imported once by the fork
# server instead (its children share them): lerobot's dataset side, for the shard's own
# LeRobot export (2.1 s a worker, measured), and torch's symbolic shapes, which
# torch.broadcast_shapes imports on its first call. A module that is not installed is
# skipped (the fork server ignores an ImportError).
WORKER_PRELOAD = ("lerobot.datasets.lerobot_dataset", "torch.fx.experimental.symbolic_shapes")

# the model and export hook of a local worker process, set once by _init_worker
_WORKER: dict = {}

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
# the fork server's parent (the driver that started it), in the fork server's environment
_DRIVER_PID_ENV = "TORCHPROMP_FORKSERVER_PARENT"


def die_with_parent(parent: int) -> bool:
    """Have the kernel SIGKILL this process when its parent dies (Linux'
    ``prctl(PR_SET_PDEATHSIG)``); if the parent ``parent`` (a PID) is already gone, exit
    now. Returns False where the platform has no such signal (nothing is done)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) != 0:
            return False
    except (OSError, AttributeError):
        return False
    if os.getppid() != parent:  # it died before the prctl: no signal will come
        os._exit(1)
    return True


# In the fork server (started by prestart_workers / LocalProcesses, which put the driver's
# PID in its environment), this module is a preload: the server dies with its driver.
# The server's PID is kept for its forked workers, which die with the server.
_SERVER_PID: int | None = None
if os.environ.get(_DRIVER_PID_ENV) == str(os.getppid()):
    if die_with_parent(os.getppid()):
        _SERVER_PID = os.getpid()


def _init_worker(model: Model, shard_export: ShardExport | None) -> None:
    # Ctrl-C reaches the whole process group: the driver alone handles it (and
    # terminates the workers), so a worker never dies half-way through a reply
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if _SERVER_PID is not None:  # forked by our fork server: die with it (and so the driver)
        die_with_parent(_SERVER_PID)
    torch.set_num_threads(1)
    _WORKER.update(model=model, shard_export=shard_export)


def _work(task: ShardTask) -> ShardRun:
    return run_task(_WORKER["model"], task, shard_export=_WORKER["shard_export"])


def _context():
    """Workers forked from a fork server that has imported torch and torchpromp once
    (no torch threads started there), else spawned; never forked from the driver,
    whose torch threads may hold locks."""
    if "forkserver" not in multiprocessing.get_all_start_methods():  # Windows
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload([__name__, *WORKER_PRELOAD])
    return ctx


def _start_fork_server() -> None:
    """Start the fork server (a no-op if this process runs one): with the one-thread
    environment its children inherit, and, started from the main thread, this process's
    PID (so that it dies with it: the kernel's parent-death signal follows the thread that
    started it, which for the main thread is the process) and Ctrl-C ignored from its
    first instruction (a signal ignored at exec stays ignored), so that a Ctrl-C while it
    imports its preloads prints no traceback of its own."""
    from multiprocessing import forkserver

    if threading.current_thread() is not threading.main_thread():
        with _environ(ONE_THREAD_ENV):
            forkserver.ensure_running()
        return
    # ignored for the server's sake, and blocked meanwhile for this process's: a Ctrl-C
    # in that window stays pending (Linux keeps a blocked signal even while it is
    # ignored) and is taken once the handler and the mask are back; ignored alone, it
    # was lost and the job ran on
    mask = hasattr(signal, "pthread_sigmask")
    old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT}) if mask else None
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with _environ({**ONE_THREAD_ENV, _DRIVER_PID_ENV: str(os.getpid())}):
            forkserver.ensure_running()
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler if old is None else old)
        if mask:
            signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)


def prestart_workers() -> None:
    """Start the fork server of :class:`LocalProcesses` now (it imports torch and
    torchpromp, ~1.8 s), so that it is ready when the shards are: call it before
    building the model. A no-op where workers are spawned, or it already runs."""
    if _context().get_start_method() == "forkserver":
        _start_fork_server()


class LocalProcesses:
    """``workers`` local worker processes (see :func:`_context`).

    A shard that raises re-raises its exception in the driver; a worker that dies
    (killed, out of memory) raises ``BrokenProcessPool``; either way, and on Ctrl-C,
    the remaining workers are terminated."""

    name = "processes"

    def __init__(self, model: Model, workers: int, shard_export: ShardExport | None = None,
                 fn: Callable = _work):
        if not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be a positive int, got {workers!r}")
        self.model, self.workers, self.shard_export, self.fn = model, workers, shard_export, fn
        self.pool: ProcessPoolExecutor | None = None

    def __enter__(self):
        ctx = _context()
        # workers (and the fork server) start with one-thread BLAS/OpenMP pools; the pool
        # starts its processes on the first submit, so the environment stays set until exit
        self._env = _environ(ONE_THREAD_ENV)
        self._env.__enter__()
        if ctx.get_start_method() == "forkserver":
            _start_fork_server()  # no-op if this process already runs one
        self.pool = ProcessPoolExecutor(self.workers, ctx, initializer=_init_worker,
                                        initargs=(self.model, self.shard_export))
        return self

    def __exit__(self, exc_type, *exc) -> None:
        pool, self.pool = self.pool, None
        if pool is None:
            return
        self._env.__exit__(None, None, None)
        if exc_type is not None:  # an error or Ctrl-C: stop the workers now, not after their shards
            # ProcessPoolExecutor has no public way to kill running workers before 3.14
            procs = list((getattr(pool, "_processes", None) or {}).values())
            for p in procs:
                p.terminate()
            pool.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                p.join(5)
        else:
            pool.shutdown(wait=True)

    def imap(self, tasks: Iterable[ShardTask], progress: tqdm | None = None
             ) -> Iterator[ShardRun]:
        if self.pool is None:
            raise RuntimeError("use LocalProcesses as a context manager")
        pending = {self.pool.submit(self.fn, task) for task in tasks}
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                run = fut.result()  # re-raises the worker's exception
                if progress is not None:
                    progress.update(run.result.n)
                yield run


def ray_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("ray") is not None


def _ray_shard(model: Model, task: ShardTask, shard_export: ShardExport | None,
               folder: str | None = None) -> tuple[ShardRun, dict[str, bytes]]:
    """A Ray task: the shard in a temporary folder of its node (in ``folder``, that of a
    local instance), returned as its files."""
    with tempfile.TemporaryDirectory(prefix="torchpromp-shard-", dir=folder) as tmp:
        shard_dir = Path(tmp) / task.shard_dir.name
        run = run_task(model, task, shard_dir, shard_export=shard_export)
        files = {p.relative_to(shard_dir).as_posix(): p.read_bytes()
                 for p in sorted(shard_dir.rglob("*")) if p.is_file()}
    return run, files


def _write_shard_files(shard_dir: Path, files: dict[str, bytes]) -> None:
    """A Ray shard's files into the driver's shard folder; ``done.json`` and then the
    checksums last, so an interrupted copy is redone on --resume."""
    if shard_dir.exists():
        shutil.rmtree(shard_dir)
    for rel in sorted(files, key=lambda r: (r == CHECKSUMS, r == SHARD_DONE)):
        path = shard_dir / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(files[rel])


# A local Ray instance dies with its driver too. Ray's head processes (GCS, raylet) ask
# for a parent-death signal and its workers exit with the raylet, but the raylet's agents
# (dashboard, runtime env) outlived a SIGKILLed driver (measured with Ray 2.61: alive 90 s
# after the kill, holding pipes; they try to report the raylet's death to the GCS, which
# is gone). So the instance's processes start with a mark in their environment, and a
# reaper started with them keeps a list of them and of their descendants (the agents
# carry no mark: the raylet gives them their own environment) until the end of a pipe
# only the driver holds is closed (by the kernel, whatever ends the driver), then
# SIGKILLs those still alive (the same process: the same start time).
_RAY_MARK = "TORCHPROMP_RAY_INSTANCE"
_RAY_REAPER = """
import os, select, signal, sys
signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the driver's
mark, driver, me = sys.argv[1].encode(), os.getppid(), os.getpid()
ours = {}  # pid -> start time: the instance's processes and their descendants

def scan():
    procs = {}
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/stat", "rb") as f:
                fields = f.read().rsplit(b")", 1)[1].split()
            procs[int(pid)] = (int(fields[1]), fields[19])  # parent, start time
        except (OSError, IndexError):
            pass
    for pid, (parent, start) in procs.items():
        if parent == driver and pid != me and pid not in ours:
            try:
                with open(f"/proc/{pid}/environ", "rb") as f:
                    if mark in f.read().split(b"\\0"):
                        ours[pid] = start
            except OSError:
                pass
    grew = True
    while grew:
        grew = False
        for pid, (parent, start) in procs.items():
            if parent in ours and pid not in ours:
                ours[pid] = start
                grew = True
    return procs

while not select.select([sys.stdin], [], [], 1.0)[0]:
    scan()
while sys.stdin.buffer.read1(65536):  # EOF: the driver is gone or done
    pass
procs = scan()
for pid, start in ours.items():
    if procs.get(pid, (0, None))[1] == start:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
if len(sys.argv) > 2:  # the tasks' folders (a killed task leaves its own)
    import shutil
    shutil.rmtree(sys.argv[2], ignore_errors=True)
"""


def _start_reaper(mark: str, folder: str | None = None):
    """A reaper (see :data:`_RAY_REAPER`) of this process's children whose environment
    holds ``_RAY_MARK=mark``, and of their descendants; it also removes ``folder``. None
    where there is no /proc to find them in. Close its ``stdin`` to have it reap now."""
    import subprocess

    if not os.path.isdir("/proc"):
        return None
    return subprocess.Popen([sys.executable, "-c", _RAY_REAPER, f"{_RAY_MARK}={mark}",
                             *([folder] if folder else [])],
                            stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


def _ray_init_local(num_cpus: int, folder: str):
    """Start a private local Ray instance; returns its reaper (:func:`_start_reaper`),
    which also removes ``folder`` (the tasks' temporary folders)."""
    import ray

    mark = f"{os.getpid()}-{os.urandom(8).hex()}"
    with _environ({_RAY_MARK: mark}):  # inherited by the instance's processes only
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False,
                 configure_logging=False)
    return _start_reaper(mark, folder)


class RayTasks:
    """One Ray task per shard. ``address="local"`` starts a private local instance with
    ``workers`` CPUs (shut down afterwards); any other address connects to a running
    cluster (``ray start --head`` on one machine, ``ray start --address HEAD:6379`` on
    the others; every node needs the same torchpromp and torch). At most two tasks per
    CPU are in flight, so results wait in the object store only briefly."""

    name = "ray"

    def __init__(self, model: Model, address: str = "local", workers: int | None = None,
                 shard_export: ShardExport | None = None):
        if not ray_available():
            raise ImportError(RAY_INSTALL)
        if workers is not None and (not isinstance(workers, int) or workers < 1):
            raise ValueError(f"workers must be a positive int, got {workers!r}")
        self.model, self.address, self.shard_export = model, address, shard_export
        self.workers = workers
        self._started = False
        self._refs: list = []

    def __enter__(self):
        import ray

        self._owned = not ray.is_initialized()  # else: the caller's own connection
        self._reaper, self._tmp = None, None
        if self._owned and self.address == "local":  # its tasks' folders in one of ours
            self._tmp = tempfile.mkdtemp(prefix="torchpromp-ray-")
            self._reaper = _ray_init_local(self.workers or default_workers(), self._tmp)
        elif self._owned:
            ray.init(address=self.address, log_to_driver=False, configure_logging=False)
        self._started = True
        if self.address != "local" or self.workers is None:
            self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        self._model_ref = ray.put(self.model)  # one copy per node, not one per task
        self._remote = ray.remote(num_cpus=1, max_retries=0,
                                  runtime_env={"env_vars": ONE_THREAD_ENV})(_ray_shard)
        return self

    def __exit__(self, exc_type, *exc) -> None:
        import ray

        if not self._started:
            return
        if exc_type is not None:
            for ref in self._refs:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
        self._refs = []
        if self._owned:
            ray.shutdown()  # stops a local instance; only disconnects from a cluster
        if self._reaper is not None:  # and what of the instance outlives its shutdown
            self._reaper.stdin.close()
            with contextlib.suppress(Exception):
                self._reaper.wait(10)
            self._reaper = None
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None
        self._started = False

    def imap(self, tasks: Iterable[ShardTask], progress: tqdm | None = None
             ) -> Iterator[ShardRun]:
        import ray

        todo = list(tasks)[::-1]
        window = 2 * self.workers
        shard_dirs: dict = {}
        while todo or self._refs:
            while todo and len(self._refs) < window:
                task = todo.pop()
                ref = self._remote.remote(self._model_ref, task, self.shard_export, self._tmp)
                shard_dirs[ref] = task.shard_dir
                self._refs.append(ref)
            done, self._refs = ray.wait(self._refs, num_returns=1)
            for ref in done:
                run, files = ray.get(ref)  # re-raises the task's exception (RayTaskError)
                _write_shard_files(shard_dirs.pop(ref), files)
                if progress is not None:
                    progress.update(run.result.n)
                yield run


def make_executor(model: Model, workers: int = 1, ray: str | None = None,
                  shard_export: ShardExport | None = None):
    """The executor for ``--workers N`` / ``--ray local|ADDRESS`` (a context manager
    with ``imap(tasks, progress)``)."""
    check_executor(workers, ray)
    if ray is not None:
        return RayTasks(model, ray, workers, shard_export)
    if workers == 1:
        return InProcess(model, shard_export)
    return LocalProcesses(model, workers, shard_export)


def worker_stats(runs: list[ShardRun]) -> dict[str, dict]:
    """Per worker: shards, trajectories, busy wall/CPU seconds, throughput while busy,
    peak RSS, and seconds and peak RSS per stage (summed / max over its shards)."""
    out: dict[str, dict] = {}
    for r in sorted(runs, key=lambda r: r.result.index):
        w = out.setdefault(r.worker, {"shards": 0, "trajectories": 0, "solved": 0,
                                      "wall_s": 0.0, "cpu_s": 0.0, "peak_rss_mb": 0.0,
                                      "seconds": {}, "stage_peak_rss_mb": {}})
        w["shards"] += 1
        w["trajectories"] += r.result.n
        w["solved"] += r.result.feasible
        w["wall_s"] += r.wall_s
        w["cpu_s"] += r.cpu_s
        w["peak_rss_mb"] = max(w["peak_rss_mb"], r.peak_rss_mb)
        for k, v in r.result.seconds.items():
            w["seconds"][k] = w["seconds"].get(k, 0.0) + v
        for k, v in r.result.peak_rss_mb.items():
            w["stage_peak_rss_mb"][k] = max(w["stage_peak_rss_mb"].get(k, 0.0), v)
    for w in out.values():
        w["trajectories_per_s"] = w["trajectories"] / w["wall_s"] if w["wall_s"] else 0.0
    return out
