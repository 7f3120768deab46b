"""The output folder of a generation run: what it holds, who uses it, how it is written.

A run folder is claimed by a manifest, ``torchpromp-run.json``, written (atomically)
before anything else. It records the recipe's content, seed, trajectory count and
shard size, and the entries the run writes (:data:`RUN_ENTRIES`). Everything else in
the folder belongs to someone else and is never touched:

- a fresh run needs a new or empty folder;
- ``overwrite`` removes only the entries the manifest lists, and refuses a non-empty
  folder without a manifest (it is not a torchpromp output);
- ``resume`` continues only the run the manifest describes (same recipe content, seed,
  count and shard size), and refuses anything else in one line.

While a run works in a folder it holds an exclusive lock on ``.torchpromp.lock``
(``fcntl.flock``, released by the kernel when the process dies, so a stale lock of a
killed run is simply taken over); the file holds the owner's PID, which a refused
second run names. Markers and summaries are written with :func:`atomic_write_text`
(a temporary file, fsynced, then renamed): a reader sees the old or the new file,
never a torn one.

A finished shard's folder holds :data:`CHECKSUMS`, the SHA-256 of each of its files,
written when the shard (recording and export) is complete (:func:`write_checksums`); a
shard is merged only when every file still matches (:func:`verify_checksums`), else it
is run again from its seed: a damaged shard never reaches the merged outputs.

Errors are :class:`OutDirError`; their messages name the caller's arguments through a
:class:`Names` table (``overwrite=True`` from Python, ``--overwrite`` from the CLI).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

try:  # POSIX; elsewhere the lock only records the PID (no mutual exclusion)
    import fcntl
except ImportError:  # pragma: no cover - not on Linux
    fcntl = None

if TYPE_CHECKING:
    from .recipe import Recipe

__all__ = [
    "API_NAMES",
    "CHECKSUMS",
    "CLI_NAMES",
    "LOCK",
    "MANIFEST",
    "RUN_ENTRIES",
    "Names",
    "OutDirBusy",
    "OutDirError",
    "OutDirNotEmpty",
    "ResumeMismatch",
    "RunFolder",
    "atomic_write_json",
    "atomic_write_text",
    "check_out",
    "completed_shards",
    "existing_ancestor",
    "read_json",
    "remove_path",
    "verify_checksums",
    "write_checksums",
]

MANIFEST = "torchpromp-run.json"
#: A finished shard's checksums: {"format": ..., "sha256": {relative path: hex digest}}.
CHECKSUMS = "checksums.json"
_CHECKSUMS_FORMAT = "torchpromp-checksums/1"
LOCK = ".torchpromp.lock"
FORMAT = "torchpromp-run/1"
#: Top-level entries a run writes (``*.partial``: outputs being written, renamed into
#: place when complete). Overwrite removes these and nothing else.
RUN_ENTRIES = ("shards", "trajectories.mcap", "trajectories.mcap.partial", "lerobot",
               "lerobot.partial", "summary.json", "plots/trajectories.png")
# folders a run writes into (and deletes in): a symbolic link there would take its
# writes and deletions out of the run folder, so the run refuses to start
_WRITTEN_INTO = ("shards", "plots")
# recipe fields compared one by one (with their own message) rather than as content
_RUN_FIELDS = ("n_trajectories", "seed", "shard_size")


# ------------------------------------------------------------------------ errors
class OutDirError(Exception):
    """The output folder cannot be used as asked; the message is one line."""


class OutDirNotEmpty(OutDirError, FileExistsError):
    """The folder holds something a fresh run must not write over."""


class OutDirBusy(OutDirError, BlockingIOError):
    """Another live process holds the folder's lock."""


class ResumeMismatch(OutDirError, ValueError):
    """``resume`` was asked for a run other than the one the folder holds."""


@dataclass(frozen=True)
class Names:
    """How the caller spells the job's arguments in messages."""

    out: str
    overwrite: str
    resume: str
    n: str
    seed: str
    shard_size: str

    def value(self, key: str, v: Any) -> str:
        """``seed=5`` / ``--seed 5``."""
        name = getattr(self, key)
        return f"{name} {v}" if name.startswith("--") else f"{name}={v!r}"


API_NAMES = Names("out", "overwrite=True", "resume=True", "n", "seed", "shard_size")
CLI_NAMES = Names("--out", "--overwrite", "--resume", "--n", "--seed", "output.shard_size")


# ------------------------------------------------------------------ atomic files
def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` so that readers see the old file or the new one:
    a temporary file in the same folder, flushed and fsynced, then renamed."""
    _atomic_write(path, lambda f: f.write(text))


def atomic_write_json(path: str | os.PathLike, data: Any, indent: int | None = 2) -> None:
    """:func:`atomic_write_text` of ``json.dumps(data, indent=indent)``, encoded into the
    file piece by piece: a summary listing 10^6 trajectories' margins would otherwise
    hold its whole text (and ~100 MB of pieces, with ``indent``) in memory at once."""
    _atomic_write(path, lambda f: json.dump(data, f, indent=indent))


def _atomic_write(path: str | os.PathLike, write: Callable[[TextIO], object]) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    _fsync_dir(path.parent)


def _fsync_dir(folder: Path) -> None:
    """Make a rename durable (best effort: not every platform can open a folder)."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def read_json(path: str | os.PathLike) -> dict | None:
    """A JSON object from ``path``; None when it is missing or damaged (torn, not
    UTF-8, not an object)."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        return None
    return data if isinstance(data, dict) else None


# ------------------------------------------------------------------- checksums
def _folder_files(folder: Path) -> list[str]:
    """The files a checksum covers: every regular file under ``folder`` but the checksum
    file itself and temporary files being written (``.*.tmp``), as sorted relative paths.
    A symbolic link counts as a file (so that a link put in place since is a mismatch)."""
    out = []
    for p in folder.rglob("*"):
        rel = p.relative_to(folder).as_posix()
        if rel == CHECKSUMS or (p.name.startswith(".") and p.name.endswith(".tmp")):
            continue
        if p.is_symlink() or p.is_file():
            out.append(rel)
    return sorted(out)


def _sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def write_checksums(folder: str | os.PathLike) -> None:
    """Write :data:`CHECKSUMS` in ``folder``: the SHA-256 of every file in it (see
    :func:`_folder_files`). Call it when the folder is complete: it is the folder's last
    write, and :func:`verify_checksums` then tells a later reader whether it is intact."""
    folder = Path(folder)
    sums = {rel: _sha256(folder / rel) for rel in _folder_files(folder)}
    atomic_write_text(folder / CHECKSUMS, json.dumps({"format": _CHECKSUMS_FORMAT,
                                                      "sha256": sums}, indent=1))


def verify_checksums(folder: str | os.PathLike) -> str | None:
    """None when ``folder`` holds exactly the files its :data:`CHECKSUMS` lists, each with
    its digest; else one phrase saying what is wrong (the checksums missing or damaged,
    a file missing, added, a link or changed, naming the file)."""
    folder = Path(folder)
    data = read_json(folder / CHECKSUMS)
    sums = data.get("sha256") if data is not None else None
    if data is None or data.get("format") != _CHECKSUMS_FORMAT or not isinstance(sums, dict):
        return f"{CHECKSUMS} is missing or damaged"
    files = _folder_files(folder)
    for rel in sorted(set(sums) - set(files)):
        return f"{rel} is missing"
    for rel in files:
        if rel not in sums:
            return f"{rel} was added since the shard finished"
        path = folder / rel
        if path.is_symlink():
            return f"{rel} is a symbolic link"
        try:
            digest = _sha256(path)
        except OSError as exc:
            return f"{rel} cannot be read ({exc.strerror})"
        if digest != sums[rel]:
            return f"{rel} does not match its checksum"
    return None


# ---------------------------------------------------------------------- manifest
def _content(recipe: Recipe) -> dict:
    """The recipe's content as plain JSON data, without the run fields."""
    d = recipe.to_dict()
    for k in _RUN_FIELDS:
        d.pop(k)
    return json.loads(json.dumps(d))


def _manifest(recipe: Recipe, state: str) -> dict:
    from .. import __version__

    return {"format": FORMAT, "state": state, "torchpromp": __version__,
            "recipe_name": recipe.name,
            **{k: getattr(recipe, k) for k in _RUN_FIELDS},
            "n_shards": recipe.n_shards, "writes": list(RUN_ENTRIES),
            "recipe": _content(recipe), "recipe_source": recipe.source}


# the manifest's fields a resume reads, and their types
_MANIFEST_TYPES = {"recipe_source": str, "recipe": dict, "seed": int, "n_trajectories": int,
                   "shard_size": int}


def _damaged_fields(manifest: dict) -> str | None:
    """The first manifest field a resume reads that is of the wrong type (a missing one is
    a mismatch, or for ``recipe_source``, the recipe's own text)."""
    for key, kind in _MANIFEST_TYPES.items():
        value = manifest.get(key, kind())
        if not isinstance(value, kind) or isinstance(value, bool):
            return f"{key}: expected {kind.__name__}, got {type(value).__name__}"
    return None


def _written(manifest: dict) -> list[str]:
    """The entries ``manifest`` says its run wrote, among :data:`RUN_ENTRIES` (the only
    ones ever removed); all of them where its list is damaged."""
    writes = manifest.get("writes")
    if not isinstance(writes, list):
        return list(RUN_ENTRIES)
    return [e for e in writes if isinstance(e, str) and e in RUN_ENTRIES]


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}.{k}" if prefix else k))
    return out


def _mismatches(manifest: dict, recipe: Recipe, names: Names) -> list[str]:
    """What differs between the run the folder holds and ``recipe``, one phrase each."""
    wrong = []
    for key, name in (("seed", "seed"), ("n_trajectories", "n"), ("shard_size", "shard_size")):
        if manifest.get(key) != getattr(recipe, key):
            wrong.append(f"it was started with {names.value(name, manifest.get(key))}, "
                         f"not {getattr(recipe, key)}")
    old, new = _flat(manifest.get("recipe")), _flat(_content(recipe))
    changed = sorted(k for k in old.keys() | new.keys() if old.get(k) != new.get(k))
    if changed:
        k = changed[0]
        more = f" and {len(changed) - 1} more" if len(changed) > 1 else ""
        wrong.append(f"the recipe differs ({k}: {old.get(k, 'absent')!r} then, "
                     f"{new.get(k, 'absent')!r} now{more})")
    return wrong


# ----------------------------------------------------------------------- checks
def existing_ancestor(path: Path) -> Path:
    """``path`` itself or its nearest ancestor that exists."""
    for p in (path, *path.parents):
        if p.exists() or p.is_symlink():
            return p
    return Path(".")


def _entries(out: Path) -> list[str]:
    """What ``out`` holds, apart from the lock and temporary files being written."""
    return sorted(p.name for p in out.iterdir()
                  if p.name != LOCK and not (p.name.startswith(".") and p.name.endswith(".tmp")))


def check_out(out: Path, recipe: Recipe, overwrite: bool, resume: bool,
              names: Names = API_NAMES, *, locked: bool = False) -> dict | None:
    """Decide, without writing anything, whether a run may use ``out``: returns the
    manifest of the run it holds (None: new or empty folder); raises
    :class:`OutDirError` (or :class:`NotADirectoryError`) in one line otherwise."""
    if overwrite and resume:
        raise OutDirError(f"{names.overwrite} and {names.resume} exclude each other")
    base = existing_ancestor(out)
    if not base.is_dir():
        where = "" if base == out else f" ({base} is a file)"
        raise NotADirectoryError(f"{names.value('out', str(out))}: not a folder{where}")
    if base != out or not _entries(out):
        return None
    manifest = read_json(out / MANIFEST)
    if manifest is None or manifest.get("format") != FORMAT:
        why = "its torchpromp-run.json is damaged" if (out / MANIFEST).exists() else \
            f"it has no {MANIFEST}"
        raise OutDirNotEmpty(f"{names.value('out', str(out))} is not empty and is not a torchpromp "
                             f"output folder ({why}); nothing in it was changed: choose a "
                             "new or empty folder")
    if not locked:
        _probe_lock(out, names)
    for name in _WRITTEN_INTO:
        if (out / name).is_symlink():
            raise OutDirError(f"{out / name} is a symbolic link (to {os.readlink(out / name)}): "
                              "a run never deletes or writes through one; nothing was changed: "
                              "remove the link or choose another folder")
    if resume:
        damaged = _damaged_fields(manifest)
        if damaged:
            raise ResumeMismatch(f"cannot resume {out}: its {MANIFEST} is damaged ({damaged}); "
                                 f"pass {names.overwrite} to start again")
        wrong = _mismatches(manifest, recipe, names)
        if wrong:
            raise ResumeMismatch(f"cannot resume {out}: {'; '.join(wrong)} (pass the same "
                                 f"settings, or {names.overwrite} to start again)")
    elif not overwrite:
        state = "a finished" if manifest.get("state") == "finished" else "an unfinished"
        raise OutDirNotEmpty(f"{names.value('out', str(out))} holds {state} torchpromp run "
                             f"({manifest.get('recipe_name')!r}, seed "
                             f"{manifest.get('seed')}, n = {manifest.get('n_trajectories')}): "
                             f"pass {names.overwrite} to replace it or {names.resume} to "
                             "continue it")
    return manifest


# ------------------------------------------------------------------------- lock
def _holder(out: Path) -> str:
    try:
        pid = (out / LOCK).read_text(encoding="utf-8").split()[0]
    except (OSError, IndexError, UnicodeDecodeError):
        return "another process"
    return f"another torchpromp run (PID {pid})"


def _busy(out: Path, names: Names) -> OutDirBusy:
    return OutDirBusy(f"{names.value('out', str(out))} is in use by {_holder(out)}: wait for it to "
                      "finish or stop it")


def _probe_lock(out: Path, names: Names) -> None:
    """Refuse early if a live process holds the lock (takes and drops it)."""
    if fcntl is None or not (out / LOCK).is_file():
        return
    try:
        fd = os.open(out / LOCK, os.O_RDONLY)
    except OSError:
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise _busy(out, names) from None
    finally:
        os.close(fd)


@contextlib.contextmanager
def _locked(out: Path, names: Names) -> Iterator[None]:
    """Hold ``out/.torchpromp.lock`` exclusively; the file holds our PID."""
    path = out / LOCK
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            if fcntl is not None:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise _busy(out, names) from None
        # the holder we waited for may have unlinked the file: lock the one on disk
        try:
            if os.stat(path).st_ino == os.fstat(fd).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield
    finally:
        with contextlib.suppress(OSError):
            path.unlink()  # before unlocking: a waiting run then locks a new file
        os.close(fd)


# ------------------------------------------------------------------- run folder
def remove_path(path: Path) -> None:
    """Remove a file, a link (not its target) or a folder tree; nothing if absent."""
    if path.is_symlink() or path.is_file():
        path.unlink()
    elif path.is_dir():
        shutil.rmtree(path)


class RunFolder:
    """The folder of one run, used as a context manager around the run's writes.

    On entry: create the folder, take the lock, check the folder again under it
    (:func:`check_out`), remove the previous run's entries when overwriting, and write
    the manifest. On exit: drop the lock; if the run failed before writing anything
    but its manifest, remove what it created (no empty folder is left behind)."""

    def __init__(self, out: Path, recipe: Recipe, overwrite: bool, resume: bool,
                 names: Names = API_NAMES) -> None:
        self.out, self.recipe, self.names = Path(out), recipe, names
        self.overwrite, self.resume = overwrite, resume
        self.manifest: dict | None = None
        self._created = False
        self._lock: contextlib.AbstractContextManager | None = None

    def __enter__(self) -> RunFolder:
        self._created = not self.out.exists()
        self.out.mkdir(parents=True, exist_ok=True)
        self._lock = _locked(self.out, self.names)
        try:
            self._lock.__enter__()
            old = check_out(self.out, self.recipe, self.overwrite, self.resume, self.names,
                            locked=True)
            for tmp in self.out.glob(".*.tmp"):  # left by a run killed mid-write
                if tmp.name.startswith((f".{MANIFEST}.", ".summary.json.")):
                    tmp.unlink()
            if old is not None and self.overwrite:
                for entry in _written(old):  # never a path a damaged manifest names
                    remove_path(self.out / entry)
                with contextlib.suppress(OSError):
                    (self.out / "plots").rmdir()  # only if nothing else is in it
            if old is not None and self.resume:
                self.manifest = {**old, "state": "running"}
            else:
                self.manifest = _manifest(self.recipe, "running")
            atomic_write_text(self.out / MANIFEST, json.dumps(self.manifest, indent=1))
        except BaseException:
            self.__exit__(*sys.exc_info())
            raise
        return self

    @property
    def recorded_source(self) -> str:
        """The recipe text the run started with (kept on resume: a comment changed in
        the recipe file does not change the output's bytes)."""
        return (self.manifest or {}).get("recipe_source", self.recipe.source)

    def finish(self) -> None:
        """Mark the run finished in its manifest."""
        assert self.manifest is not None
        self.manifest = {**self.manifest, "state": "finished"}
        atomic_write_text(self.out / MANIFEST, json.dumps(self.manifest, indent=1))

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._lock is not None:
            lock, self._lock = self._lock, None
            lock.__exit__(None, None, None)
        if exc_type is not None and self._created:
            left = set(_entries(self.out)) if self.out.is_dir() else set()
            if left <= {MANIFEST}:
                with contextlib.suppress(OSError):
                    remove_path(self.out / MANIFEST)
                    self.out.rmdir()


def completed_shards(out: Path) -> int:
    """How many shards of the run in ``out`` have their done marker."""
    return sum(1 for _ in (Path(out) / "shards").glob("shard_*/done.json"))
