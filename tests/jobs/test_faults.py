"""Faults injected into ``torchpromp generate`` and ``replay`` as a user meets them:
overwrite and resume of the wrong folder, concurrent runs, torn markers, disk full,
permission denied, bad paths, nothing solved, bad recipes, Ctrl-C and SIGKILL at every
stage, damaged recordings. The CLI's promise is checked where the CLI is the subject:
exit 0 done, 2 bad input or environment (one line on stderr, no traceback), 3 nothing
solved, 130 interrupted.

Disk full and permission errors are injected in-process (OSError(ENOSPC) / EACCES at
the write layer): the tests run as root here, and root ignores file permissions."""

import contextlib
import errno
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from torchpromp.io import Recorder, RecordingError, read_recording, recover_recording
from torchpromp.jobs import export as export_mod
from torchpromp.jobs import generate as gen_mod
from torchpromp.jobs import outdir, parallel
from torchpromp.jobs.cli import main
from torchpromp.jobs.generate import JobInterrupted, generate
from torchpromp.jobs.outdir import (
    LOCK,
    MANIFEST,
    OutDirBusy,
    OutDirNotEmpty,
    ResumeMismatch,
    atomic_write_json,
    atomic_write_text,
)
from torchpromp.jobs.recipe import RecipeError

ROOT = Path(__file__).resolve().parents[2]
DATASETS = ROOT / "datasets"
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "HF_HUB_OFFLINE": "1", "MPLBACKEND": "Agg",
       "OMP_NUM_THREADS": "1"}


def _tiny(text: str) -> str:
    """The planar recipe, 4 trajectories in 2 shards and a small contextual fit."""
    for a, b in (("n_samples = 500", "n_samples = 50"), ("n_trajectories = 200",
                 "n_trajectories = 4"), ("shard_size = 100", "shard_size = 2")):
        assert a in text
        text = text.replace(a, b)
    return text


@pytest.fixture(scope="module")
def recipe_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("recipe") / "tiny.toml"
    path.write_text(_tiny((DATASETS / "planar_2dof.toml").read_text()))
    return path


@pytest.fixture(scope="module")
def reference(recipe_file, tmp_path_factory) -> Path:
    """A finished run: what every resumed or overwritten run must reproduce."""
    out = tmp_path_factory.mktemp("ref") / "run"
    generate(recipe_file, out, progress=False, plots=False)
    return out


def _copy(reference: Path, dst: Path) -> Path:
    shutil.copytree(reference, dst)
    return dst


def _drop_lerobot(out: Path) -> None:
    """Remove the LeRobot dataset and the shards' own exports, so that the driver's
    export stage writes episodes again."""
    shutil.rmtree(out / "lerobot")
    for shard in (out / "shards").iterdir():
        shutil.rmtree(shard / "lerobot", ignore_errors=True)
        (shard / "lerobot_done.json").unlink(missing_ok=True)
        outdir.write_checksums(shard)  # as a shard whose worker did not export it


def _same_outputs(out: Path, reference: Path) -> None:
    assert (out / "trajectories.mcap").read_bytes() == \
        (reference / "trajectories.mcap").read_bytes()
    for name in ("data/chunk-000/file-000.parquet", "meta/info.json"):
        assert (out / "lerobot" / name).read_bytes() == \
            (reference / "lerobot" / name).read_bytes()
    assert json.loads((out / MANIFEST).read_text())["state"] == "finished"
    assert not (out / LOCK).exists()
    assert not list(out.glob("*.partial"))


def _cli(capfd, *argv) -> tuple[int, list[str]]:
    """Run the CLI in-process: exit code, non-empty stderr lines (fd level). ``generate``
    runs its shards in this process (``--workers 1``), where faults are injected."""
    argv = [str(a) for a in argv]
    if argv[0] == "generate" and "--workers" not in argv:
        argv += ["--workers", "1"]
    code = main(argv)
    err = capfd.readouterr().err
    return code, [line for line in err.splitlines() if line.strip()]


def _cli_subprocess(*argv, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "torchpromp.jobs.cli", *map(str, argv)],
                          capture_output=True, text=True, env=ENV, cwd=cwd, timeout=300)


def _one_line(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr
    return lines[0]


# ------------------------------------------------------------ 1. overwrite
def test_overwrite_removes_only_what_the_run_wrote(reference, recipe_file, tmp_path):
    out = _copy(reference, tmp_path / "run")
    (out / "notes.txt").write_text("mine")
    (out / "plots").mkdir()
    (out / "plots" / "mine.png").write_bytes(b"png")
    (out / "shards" / "shard_0001" / "done.json").unlink()  # an unfinished run
    generate(recipe_file, out, overwrite=True, progress=False, plots=False)
    assert (out / "notes.txt").read_text() == "mine"
    assert (out / "plots" / "mine.png").read_bytes() == b"png"
    _same_outputs(out, reference)


def test_overwrite_refuses_a_folder_that_is_not_a_torchpromp_output(recipe_file, tmp_path):
    """``--out .`` in a user's folder: one line naming it, exit 2, nothing deleted."""
    (tmp_path / "thesis.tex").write_text("years of work")
    r = _cli_subprocess("generate", recipe_file, "--out", ".", "--overwrite", "--quiet",
                        cwd=tmp_path)
    assert r.returncode == 2
    line = _one_line(r.stderr)
    assert "--out ." in line and "not a torchpromp output" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["thesis.tex"]
    with pytest.raises(OutDirNotEmpty, match="not a torchpromp output"):
        generate(recipe_file, tmp_path, overwrite=True, progress=False)


def test_messages_name_python_arguments_from_python_and_flags_from_the_cli(
        reference, recipe_file, capfd):
    with pytest.raises(FileExistsError, match=r"overwrite=True .*resume=True"):
        generate(recipe_file, reference, progress=False)
    code, err = _cli(capfd, "generate", recipe_file, "--out", reference, "--quiet")
    assert code == 2 and len(err) == 1
    assert "--overwrite" in err[0] and "--resume" in err[0] and "=True" not in err[0]


# --------------------------------------------------------------- 2. resume
@pytest.mark.parametrize(("change", "message"), [
    ({"seed": 5}, "seed=0, not 5"),
    ({"n": 3}, "n=4, not 3"),
    ({"shard_size": 4}, "shard_size=2, not 4"),
    ({"prior_var": 0.3}, "recipe differs (prior_var: 0.2 then, 0.3 now)"),
])
def test_resume_refuses_a_run_with_other_settings(reference, recipe_file, change, message):
    from torchpromp.jobs.recipe import load_recipe

    n, seed = change.pop("n", None), change.pop("seed", None)
    recipe = load_recipe(recipe_file).with_overrides(**change)
    before = sorted(p.name for p in reference.rglob("*"))
    with pytest.raises(ResumeMismatch) as info:
        generate(recipe, reference, n=n, seed=seed, resume=True, progress=False)
    assert message in str(info.value) and "\n" not in str(info.value)
    assert sorted(p.name for p in reference.rglob("*")) == before


def test_resume_mismatch_from_the_cli_is_one_line_naming_the_flag(reference, recipe_file,
                                                                  capfd):
    code, err = _cli(capfd, "generate", recipe_file, "--out", reference, "--resume",
                     "--seed", "5", "--quiet")
    assert code == 2 and len(err) == 1 and "--seed 0, not 5" in err[0]


# ----------------------------------------------------------------- 3. lock
_HOLD = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from torchpromp.jobs.outdir import _locked, API_NAMES
    with _locked(Path(sys.argv[1]), API_NAMES):
        print("locked", flush=True)
        time.sleep(120)
""")


def test_a_folder_in_use_is_refused_naming_the_pid_and_a_stale_lock_is_taken_over(
        reference, recipe_file, tmp_path):
    out = _copy(reference, tmp_path / "run")
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(out)], env=ENV,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(OutDirBusy, match=f"in use by another torchpromp run \\(PID "
                                             f"{holder.pid}\\)"):
            generate(recipe_file, out, resume=True, progress=False, plots=False)
        with pytest.raises(OutDirBusy):
            generate(recipe_file, out, overwrite=True, progress=False, plots=False)
    finally:
        holder.kill()
        holder.wait()
    # the killed holder's lock file is still there, with its dead PID
    assert (out / LOCK).read_text().split() == [str(holder.pid)]
    generate(recipe_file, out, resume=True, progress=False, plots=False)
    _same_outputs(out, reference)


# ------------------------------------------------------ 4. atomic markers
@pytest.mark.parametrize("write", [lambda p, d: atomic_write_text(p, json.dumps(d)),
                                   atomic_write_json], ids=["text", "json"])
def test_atomic_write_leaves_the_old_file_when_the_write_fails(tmp_path, monkeypatch, write):
    path = tmp_path / "done.json"
    write(path, {"old": 1})

    def full(*args):
        raise OSError(errno.ENOSPC, "No space left on device")

    with monkeypatch.context() as m:
        m.setattr(outdir.os, "replace", full)
        with pytest.raises(OSError, match="No space"):
            write(path, {"new": 2})
    with pytest.raises(TypeError, match="not JSON serializable"):  # fails half-way through
        write(path, {"new": [2.0] * 1000 + [object()]})
    assert json.loads(path.read_text()) == {"old": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["done.json"]  # no temporary left


def test_atomic_write_json_writes_what_json_dumps_gives(tmp_path):
    data = {"b": [0.1 * k for k in range(2000)], "a": {"x": None, "y": "é"}, "c": [[]]}
    atomic_write_json(tmp_path / "s.json", data)
    assert (tmp_path / "s.json").read_text(encoding="utf-8") == json.dumps(data, indent=2)
    atomic_write_json(tmp_path / "s.json", data, indent=None)
    assert (tmp_path / "s.json").read_text(encoding="utf-8") == json.dumps(data)


@pytest.mark.parametrize("damage", ["torn", "empty", "not_json_object", "no_recording"])
def test_a_damaged_done_marker_means_the_shard_is_redone(reference, recipe_file, tmp_path,
                                                         damage):
    out = _copy(reference, tmp_path / "run")
    shard = out / "shards" / "shard_0001"
    done = shard / "done.json"
    if damage == "torn":
        done.write_bytes(done.read_bytes()[: len(done.read_bytes()) // 2])
    elif damage == "empty":
        done.write_bytes(b"")
    elif damage == "not_json_object":
        done.write_text("[1, 2]")
    else:
        (shard / "trajectories.mcap").unlink()
    generate(recipe_file, out, resume=True, progress=False, plots=False)
    _same_outputs(out, reference)
    assert json.loads(done.read_text())["index"] == 1


# ---------------------------------------------- 5. disk full, permissions, paths
def _fail_on_call(monkeypatch, owner, name: str, k: int, exc: OSError) -> None:
    """Make ``owner.name`` raise ``exc`` on its ``k``-th call (1-based)."""
    orig = getattr(owner, name)
    calls = [0]

    def wrapper(*args, **kwargs):
        calls[0] += 1
        if calls[0] == k:
            raise exc
        return orig(*args, **kwargs)

    monkeypatch.setattr(owner, name, wrapper)


def test_disk_full_in_a_shard_is_one_line_and_resume_completes(
        reference, recipe_file, tmp_path, capfd, monkeypatch):
    out = tmp_path / "run"
    with monkeypatch.context() as m:
        _fail_on_call(m, Recorder, "write_trajectory", 3,
                      OSError(errno.ENOSPC, "No space left on device"))
        code, err = _cli(capfd, "generate", recipe_file, "--out", out, "--quiet",
                         "--no-plots")
    assert code == 2 and len(err) == 1, err
    assert str(out) in err[0] and "No space left on device" in err[0]
    assert "generating the shards" in err[0] and "--resume" in err[0]
    assert not (out / "lerobot").exists()
    # space freed: resume completes to the same bytes
    code, err = _cli(capfd, "generate", recipe_file, "--out", out, "--quiet", "--no-plots",
                     "--resume")
    assert code == 0, err
    _same_outputs(out, reference)


def test_disk_full_in_the_lerobot_export_leaves_no_half_written_dataset(
        reference, recipe_file, tmp_path, capfd, monkeypatch):
    from torchpromp.io.lerobot import LeRobotWriter

    out = _copy(reference, tmp_path / "run")
    (out / "trajectories.mcap").unlink()
    _drop_lerobot(out)
    with monkeypatch.context() as m:
        _fail_on_call(m, LeRobotWriter, "add_episode", 2,
                      OSError(errno.ENOSPC, "No space left on device"))
        code, err = _cli(capfd, "generate", recipe_file, "--out", out, "--quiet",
                         "--no-plots", "--resume")
    assert code == 2 and len(err) == 1, err
    assert "No space left on device" in err[0] and "LeRobot" in err[0]
    assert not (out / "lerobot").exists()  # only lerobot.partial, which resume redoes
    code, err = _cli(capfd, "generate", recipe_file, "--out", out, "--quiet", "--no-plots",
                     "--resume")
    assert code == 0, err
    _same_outputs(out, reference)


def test_permission_denied_names_the_path(reference, recipe_file, tmp_path, capfd,
                                          monkeypatch):
    out = _copy(reference, tmp_path / "run")
    target = out / "trajectories.mcap.partial"

    def denied(*args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied", str(target))

    monkeypatch.setattr(export_mod, "merge_recordings", denied)
    code, err = _cli(capfd, "generate", recipe_file, "--out", out, "--quiet", "--resume")
    assert code == 2 and len(err) == 1
    assert err[0].startswith(f"torchpromp generate: error: {target}: Permission denied")


def test_out_under_a_regular_file_is_one_line(recipe_file, tmp_path, capfd):
    (tmp_path / "afile").write_text("x")
    code, err = _cli(capfd, "generate", recipe_file, "--out", tmp_path / "afile" / "run",
                     "--quiet")
    assert code == 2 and len(err) == 1
    assert f"{tmp_path / 'afile'} is a file" in err[0]
    assert (tmp_path / "afile").read_text() == "x"


def _flip(path: Path, where: float = 0.5) -> None:
    data = bytearray(path.read_bytes())
    data[int(len(data) * where)] ^= 0x10
    path.write_bytes(bytes(data))


def _cut(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


_PARQUET = Path("lerobot", "data", "chunk-000", "file-000.parquet")
_SHARD_DAMAGE = {
    "recording bit flip": lambda s: _flip(s / "trajectories.mcap"),
    "parquet truncated": lambda s: _cut(s / _PARQUET),
    "parquet bit flip": lambda s: _flip(s / _PARQUET, 0.3),
    "info.json edited": lambda s: (s / "lerobot" / "meta" / "info.json").write_text(
        (s / "lerobot" / "meta" / "info.json").read_text().replace('"fps": 100', '"fps": 50')),
    "episodes meta removed": lambda s: next((s / "lerobot" / "meta" / "episodes").rglob(
        "*.parquet")).unlink(),
    "file added": lambda s: (s / "lerobot" / "data" / "chunk-000" / "file-001.parquet").write_bytes(
        b"PAR1"),
    "checksums removed": lambda s: (s / "checksums.json").unlink(),
    "checksums torn": lambda s: (s / "checksums.json").write_text('{"format": '),
}


@pytest.mark.parametrize("damage", sorted(_SHARD_DAMAGE))
def test_a_finished_shard_damaged_since_is_run_again_with_one_warning_line(
        reference, recipe_file, tmp_path, capfd, damage):
    """Any change to a finished shard's files (its recording, its LeRobot export, its
    checksums) is found before the merge: the shard runs again, the outputs are those of
    a clean run, and one line says which shard and why."""
    out = _copy(reference, tmp_path / "run")
    _SHARD_DAMAGE[damage](out / "shards" / "shard_0001")
    code, err = _cli(capfd, "generate", recipe_file, "--out", out, "--quiet", "--resume",
                     "--no-plots")
    assert code == 0 and len(err) == 1, err
    assert err[0].startswith("torchpromp generate: warning: shard 1 ") and "shard_0001" in err[0]
    assert "running it again" in err[0]
    # without its checksums a shard cannot tell damage from an interruption before them
    said = "was interrupted before it finished" if damage == "checksums removed" else \
        "is damaged ("
    assert said in err[0], err
    _same_outputs(out, reference)
    assert outdir.verify_checksums(out / "shards" / "shard_0001") is None


def test_a_shard_interrupted_during_its_export_is_not_called_damaged(
        reference, recipe_file, tmp_path, capfd):
    """A shard stopped during its LeRobot export (done.json written, the export and its
    marker not finished, no checksums yet) is run again with a warning that says so."""
    out = _copy(reference, tmp_path / "run")
    shard = out / "shards" / "shard_0001"
    for name in ("checksums.json", "lerobot_done.json"):
        (shard / name).unlink()
    _cut(shard / _PARQUET)  # the export's data file half written
    code, err = _cli(capfd, "generate", recipe_file, "--out", out, "--quiet", "--resume",
                     "--no-plots")
    assert code == 0 and len(err) == 1, err
    assert err[0] == (f"torchpromp generate: warning: shard 1 in {shard} was interrupted "
                      "during its LeRobot export before it finished (it has no "
                      "checksums.json): running it again"), err
    _same_outputs(out, reference)


def test_checksums_name_what_changed(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "x.bin").write_bytes(b"123")
    (tmp_path / "y.txt").write_text("y")
    assert "missing or damaged" in outdir.verify_checksums(tmp_path)
    outdir.write_checksums(tmp_path)
    assert outdir.verify_checksums(tmp_path) is None
    (tmp_path / ".y.txt.1.tmp").write_text("being written")  # not part of the shard
    assert outdir.verify_checksums(tmp_path) is None
    (tmp_path / "a" / "x.bin").write_bytes(b"124")
    assert outdir.verify_checksums(tmp_path) == "a/x.bin does not match its checksum"
    (tmp_path / "a" / "x.bin").write_bytes(b"123")
    (tmp_path / "z").write_text("")
    assert outdir.verify_checksums(tmp_path) == "z was added since the shard finished"
    (tmp_path / "z").unlink()
    (tmp_path / "y.txt").unlink()
    assert outdir.verify_checksums(tmp_path) == "y.txt is missing"
    (tmp_path / "y.txt").symlink_to(tmp_path / "a" / "x.bin")
    assert outdir.verify_checksums(tmp_path) == "y.txt is a symbolic link"


# ---------------------------------------------------------- 6. nothing solved
def test_nothing_solved_exits_3_and_writes_no_lerobot_folder(recipe_file, tmp_path, capfd):
    text = recipe_file.read_text().replace("clearance = 0.15", "clearance = 5.0")
    bad = tmp_path / "unsolvable.toml"
    bad.write_text(text)
    out = tmp_path / "run"
    code, err = _cli(capfd, "generate", bad, "--out", out, "--quiet", "--no-plots")
    assert code == 3 and len(err) == 1 and "no trajectory was solved" in err[0]
    assert not (out / "lerobot").exists() and not (out / "lerobot.partial").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_feasible"] == 0 and summary["outputs"]["lerobot"] is None
    assert len(read_recording(out / "trajectories.mcap")) == 4  # the MCAP keeps them all


# --------------------------------------------------------- 7. model errors
_BUILD_ERRORS = {
    "n_samples_1": ("planar_2dof.toml", "n_samples = 500", "n_samples = 1", "n_samples"),
    "prior_var_tiny": ("planar_2dof.toml", "prior_var = 0.2", "prior_var = 1e-300",
                       "prior_var"),
    "prior_var_huge": ("planar_2dof.toml", "prior_var = 0.2", "prior_var = 1e300",
                       "prior_var"),
    "unreachable_goal": ("wam_reach.toml", "low = [0.67, -0.10]\nhigh = [0.77, 0.10]",
                         "low = [3.0, -0.10]\nhigh = [3.1, 0.10]", "goal"),
}


def _broken(tmp_path: Path, case: str) -> Path:
    name, a, b, _ = _BUILD_ERRORS[case]
    text = (DATASETS / name).read_text()
    assert a in text
    path = tmp_path / f"{case}.toml"
    path.write_text(text.replace(a, b))
    return path


@pytest.mark.parametrize("case", sorted(_BUILD_ERRORS))
def test_a_recipe_the_model_cannot_be_built_from_is_one_line_and_writes_nothing(
        tmp_path, capfd, case):
    out = tmp_path / "run"
    code, err = _cli(capfd, "generate", _broken(tmp_path, case), "--out", out, "--quiet")
    assert code == 2
    assert len(err) == 1 or case == "prior_var_tiny", err  # MKL prints its own line
    assert err[-1].startswith("torchpromp generate: error:")
    if case == "unreachable_goal":  # needs the robot's kinematics: checked before writing
        assert "error: goal: the plane point [3.0, -0.1]" in err[-1]
        assert "is not reachable" in err[-1]
    assert not out.exists()


# The model's limits live in the recipe's schema (one place for the validator and the
# model's limits): a recipe the model cannot be built from is refused when it is read.
@pytest.mark.parametrize("case", ["n_samples_1", "prior_var_huge", "prior_var_tiny"])
def test_a_model_limit_is_refused_when_the_recipe_is_read_naming_the_key(tmp_path, case):
    from torchpromp.jobs.recipe import load_recipe

    with pytest.raises(RecipeError, match=_BUILD_ERRORS[case][3]):
        load_recipe(_broken(tmp_path, case))


@pytest.mark.parametrize("n", [10**9, 10**20])
def test_an_absurd_n_is_refused_by_the_recipe(recipe_file, n):
    from torchpromp.jobs.recipe import load_recipe

    with pytest.raises(RecipeError, match="n_trajectories"):
        load_recipe(recipe_file).with_overrides(n_trajectories=n)


def test_an_absurd_n_is_refused_in_one_line(recipe_file, tmp_path, capfd):
    out = tmp_path / "run"
    code, err = _cli(capfd, "generate", recipe_file, "--out", out, "--n", 10**20, "--quiet")
    assert code == 2 and len(err) == 1 and not out.exists()


# --------------------------------------------------------------- 8. Ctrl-C
def _interrupt(*args, **kwargs):
    raise KeyboardInterrupt


@pytest.mark.parametrize("stage", ["building the model", "generating the shards",
                                   "merging the shards", "exporting the LeRobot dataset",
                                   "plotting"])
def test_ctrl_c_is_one_line_with_the_resume_hint_in_every_stage(
        reference, recipe_file, tmp_path, capfd, monkeypatch, stage):
    from torchpromp.io.lerobot import LeRobotWriter

    out = tmp_path / "run"
    if stage != "generating the shards":  # start from finished shards: faster
        _copy(reference, out)
        (out / "trajectories.mcap").unlink()
        _drop_lerobot(out)
    target = {"building the model": (gen_mod, "build_model"),
              "generating the shards": (Recorder, "write_trajectory"),
              "merging the shards": (export_mod, "merge_recordings"),
              "exporting the LeRobot dataset": (LeRobotWriter, "add_episode"),
              "plotting": (gen_mod, "plot_run")}[stage]
    monkeypatch.setattr(*target, _interrupt)
    code, err = _cli(capfd, "generate", recipe_file, "--out", out, "--quiet", "--resume")
    assert code == 130 and len(err) == 1, err
    assert f"interrupted while {stage}" in err[0] and err[0].endswith(f"--out {out} --resume")
    # the driver's export writes into the shards' folders: the shard it was interrupted
    # in no longer matches its checksums, and the resumed run generates it again
    again = "generating the shards" if stage == "exporting the LeRobot dataset" else stage
    with pytest.raises(JobInterrupted, match=f"while {again}.*resume=True"):
        generate(recipe_file, out, resume=True, progress=False)


def test_ctrl_c_before_anything_is_written_says_so(recipe_file, tmp_path, capfd, monkeypatch):
    monkeypatch.setattr(gen_mod, "build_model", _interrupt)
    out = tmp_path / "run"
    code, err = _cli(capfd, "generate", recipe_file, "--out", out, "--quiet")
    assert code == 130 and len(err) == 1 and "nothing was written" in err[0]
    assert not out.exists()


def test_a_real_sigint_during_the_lerobot_export_is_one_line_and_resumes(
        reference, recipe_file, tmp_path):
    out = _copy(reference, tmp_path / "run")
    (out / "trajectories.mcap").unlink()
    _drop_lerobot(out)
    code = textwrap.dedent(f"""
        import os, signal, sys
        from torchpromp.io.lerobot import LeRobotWriter
        from torchpromp.jobs.cli import main
        orig = LeRobotWriter.add_episode
        def add(self, *a, **k):
            os.kill(os.getpid(), signal.SIGINT)
            return orig(self, *a, **k)
        LeRobotWriter.add_episode = add
        sys.exit(main(["generate", {str(recipe_file)!r}, "--out", {str(out)!r}, "--quiet",
                       "--no-plots", "--resume"]))
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV,
                       timeout=300)
    assert r.returncode == 130
    assert "exporting the LeRobot dataset" in _one_line(r.stderr)
    with pytest.warns(gen_mod.ShardRedone) as said:  # the shard whose export was cut short
        generate(recipe_file, out, resume=True, progress=False, plots=False)
    assert [str(w.message).split(": ")[0].split(" was ")[1] for w in said] == [
        "interrupted during its LeRobot export before it finished (it has no "
        "checksums.json)"], [str(w.message) for w in said]
    _same_outputs(out, reference)


# ---------------------------------------------- kill/resume (holds today: kept)
_KILL = textwrap.dedent("""
    import os, signal, sys
    from torchpromp.io import Recorder
    from torchpromp.io.lerobot import LeRobotWriter
    from torchpromp.jobs import generate as g, outdir, shard
    stage, k = sys.argv[3], int(sys.argv[4])
    owner, name = {"record": (Recorder, "write_trajectory"),
                   "marker": (outdir.os, "replace"),
                   "lerobot": (LeRobotWriter, "add_episode"),
                   "summary": (g, "atomic_write_json")}[stage]
    orig, calls = getattr(owner, name), [0]
    def killer(*a, **kw):
        calls[0] += 1
        if calls[0] == k:
            os.kill(os.getpid(), signal.SIGKILL)
        return orig(*a, **kw)
    setattr(owner, name, killer)
    g.generate(sys.argv[1], sys.argv[2], progress=False, plots=False)
""")


# (stage, k): kill at the k-th call. record 1-4: the shards' trajectories, 5-8: the
# merge; marker 1: the manifest, 2: shard 0's done.json; lerobot 3: mid-export.
_KILLS = [("record", 3), ("marker", 2), ("record", 6), ("lerobot", 3), ("summary", 1),
          ("marker", 1), ("record", 1)]


@pytest.mark.slow
@pytest.mark.parametrize(("stage", "k"), _KILLS if os.environ.get("TORCHPROMP_SLOW")
                         else _KILLS[:1])
def test_sigkill_at_any_stage_resumes_to_identical_output(reference, recipe_file, tmp_path,
                                                          stage, k):
    """SIGKILL at an injected point, then ``--resume``: byte-identical outputs. The
    default suite kills in the middle of a shard; TORCHPROMP_SLOW=1 runs the whole
    sweep (about 10 s a point here)."""
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-c", _KILL, str(recipe_file), str(out), stage,
                        str(k)], capture_output=True, text=True, env=ENV, timeout=300)
    assert r.returncode == -signal.SIGKILL, r.stderr
    generate(recipe_file, out, resume=True, progress=False, plots=False)
    _same_outputs(out, reference)


# ----------------------------------------------- damaged recordings (hold today: kept)
def test_damaged_shard_recordings_never_give_wrong_data(reference, tmp_path):
    """Cuts and one-byte flips of a real recording: reading either refuses with a
    RecordingError or returns the source's trajectories; recovery returns a prefix of
    them (every trajectory complete before the damage, for a cut)."""
    import random

    src_path = reference / "trajectories.mcap"
    data = src_path.read_bytes()
    source = read_recording(src_path).trajectories
    rng = random.Random(0)
    cuts = sorted({0, 5, 8, 30, len(data) // 4, len(data) // 2, len(data) - 30,
                   len(data) - 1, *rng.sample(range(len(data)), 8)})
    flips = sorted(rng.sample(range(len(data)), 16))
    damaged = [(f"cut{c}", data[:c]) for c in cuts]
    for p in flips:
        b = bytearray(data)
        b[p] ^= 0xFF
        damaged.append((f"flip{p}", bytes(b)))

    def same(a, b) -> bool:
        return a.q.numpy().tobytes() == b.q.numpy().tobytes() and a.info == b.info

    for name, blob in damaged:
        path = tmp_path / f"{name}.mcap"
        path.write_bytes(blob)
        try:
            rec = read_recording(path)
            assert len(rec) == len(source) and all(map(same, rec.trajectories, source))
        except RecordingError:
            pass
        try:
            rec = recover_recording(path)
        except RecordingError:
            continue
        # what recovery keeps is source trajectories, in order: a prefix, or (a damaged
        # chunk skipped through the summary's index) the others
        it = iter(source)
        assert all(any(same(r, s) for s in it) for r in rec.trajectories), name


# --------------------------------------------------------------- 9. replay
@pytest.fixture(scope="module")
def a_recording(reference) -> Path:
    return reference / "trajectories.mcap"


def test_replay_plot_under_a_regular_file_is_one_line(a_recording, tmp_path, capfd):
    (tmp_path / "afile").write_text("x")
    code, err = _cli(capfd, "replay", a_recording, "--plot", tmp_path / "afile" / "p.png")
    assert code == 2 and len(err) == 1 and "is a file" in err[0]


def test_replay_plot_into_a_new_folder_works(a_recording, tmp_path, capfd):
    code, _ = _cli(capfd, "replay", a_recording, "--plot", tmp_path / "new" / "p.png",
                   "--max-lines", 1)
    assert code == 0 and (tmp_path / "new" / "p.png").read_bytes()[:4] == b"\x89PNG"


def test_replay_max_lines_zero_is_a_one_line_usage_error(a_recording, tmp_path, capfd):
    with pytest.raises(SystemExit) as info:
        main(["replay", str(a_recording), "--max-lines", "0", "--plot", str(tmp_path / "p.png")])
    assert info.value.code == 2
    err = capfd.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--max-lines" in err
    assert not (tmp_path / "p.png").exists()


def test_replay_recover_says_damaged_not_truncated_for_a_header_flip(a_recording, tmp_path,
                                                                     capfd):
    data = bytearray(a_recording.read_bytes())
    data[20] ^= 0xFF  # inside the header record
    bad = tmp_path / "flip.mcap"
    bad.write_bytes(bytes(data))
    for extra in ((), ("--recover",)):
        code, err = _cli(capfd, "replay", bad, *extra)
        assert code == 2 and len(err) == 1
        assert "damaged" in err[0] and "truncated" not in err[0].split("not truncated")[0]


# ------------------------------------------- 9. workers die with their driver (28.1)
def _session(sid: int) -> list[int]:
    """Live (not zombie) processes of session ``sid``, from /proc."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[3]) == sid and fields[0] not in "ZX":  # (state, ppid, pgrp, session)
            pids.append(int(stat.parent.name))
    return pids


def _files(out: Path) -> dict[str, int]:
    return {str(p.relative_to(out)): p.stat().st_mtime_ns
            for p in out.rglob("*") if p.is_file() and not p.is_symlink()}


def _driver_with_workers(recipe_file: Path, out: Path) -> subprocess.Popen:
    """A ``--workers 2`` run of 20 small shards in its own session, returned once its
    first shard is done (so that the workers are busy with the next ones)."""
    import time

    p = subprocess.Popen([sys.executable, "-m", "torchpromp.jobs.cli", "generate",
                          str(recipe_file), "--out", str(out), "--n", "40", "--workers", "2",
                          "--quiet", "--no-plots"], env=ENV, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 240
    while not list(out.glob("shards/shard_*/done.json")):
        assert p.poll() is None, p.communicate()
        assert time.monotonic() < deadline, "no shard finished in 240 s"
        time.sleep(0.05)
    assert len(_session(p.pid)) >= 4  # the driver, the fork server, two workers
    return p


def _gone(sid: int, timeout: float = 10.0) -> list[int]:
    """The processes of session ``sid`` still alive after ``timeout`` s (then killed, so
    that a failing test leaves none behind)."""
    import time

    deadline = time.monotonic() + timeout
    while (left := _session(sid)) and time.monotonic() < deadline:
        time.sleep(0.1)
    for pid in left:
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    return left


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc and PR_SET_PDEATHSIG")
def test_sigkill_of_a_two_worker_run_leaves_no_process_and_writes_nothing_after(
        recipe_file, tmp_path):
    import time

    out = tmp_path / "run"
    p = _driver_with_workers(recipe_file, out)
    p.kill()
    p.wait()
    assert _gone(p.pid) == [], "processes of the killed run survive"
    time.sleep(0.3)  # what a surviving worker wrote would have a later mtime
    before = _files(out)
    time.sleep(3.0)  # a shard takes ~0.5 s here: a live worker would finish one
    assert _files(out) == before
    # and the folder is free again: --resume finishes it (no stale worker holds it)
    r = _cli_subprocess("generate", recipe_file, "--out", out, "--n", "40", "--resume",
                        "--quiet", "--no-plots", "--workers", "1")
    assert r.returncode == 0, r.stderr


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc")
def test_sigterm_of_a_two_worker_run_is_one_line_with_the_resume_hint(recipe_file, tmp_path):
    out = tmp_path / "run"
    p = _driver_with_workers(recipe_file, out)
    p.terminate()
    _, err = p.communicate(timeout=60)
    assert p.returncode == 143, err
    line = _one_line(err)
    assert "terminated (SIGTERM) while generating the shards" in line
    assert line.endswith(f"--out {out} --resume")
    assert _gone(p.pid) == []


_MARKED_TREE = """
import os, subprocess, sys, time
from torchpromp.jobs import parallel
# as ray.init starts the raylet: a marked child, which starts an unmarked one (an agent)
agent = ("import subprocess, sys, time; subprocess.Popen([sys.executable, '-c', "
         "'import time; time.sleep(600)'], env={}); time.sleep(600)")
subprocess.Popen([sys.executable, "-c", agent],
                 env={**os.environ, parallel._RAY_MARK: sys.argv[1]})
parallel._start_reaper(sys.argv[1], sys.argv[2])
subprocess.Popen(["sleep", "600"])  # an unmarked child of the driver: not the instance's
time.sleep(600)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc")
def test_the_ray_reaper_kills_the_marked_processes_and_their_children_after_the_driver(
        tmp_path):
    """What keeps a local Ray instance from outliving its driver, without Ray: a
    SIGKILLed driver's marked child and that child's unmarked child (as the raylet's
    agents are) are killed and the tasks' folder removed; an unmarked child of the
    driver is left alone."""
    import time

    folder = tmp_path / "tasks"
    (folder / "torchpromp-shard-x").mkdir(parents=True)
    p = subprocess.Popen([sys.executable, "-c", _MARKED_TREE, "m-1", str(folder)], env=ENV,
                         start_new_session=True)
    deadline = time.monotonic() + 60
    while len(_session(p.pid)) < 5:  # driver, marked child, its child, reaper, sleep
        assert time.monotonic() < deadline and p.poll() is None
        time.sleep(0.1)
    time.sleep(1.5)  # the reaper lists them once a second
    p.kill()
    p.wait()
    deadline = time.monotonic() + 10
    while len(left := _session(p.pid)) > 1 and time.monotonic() < deadline:
        time.sleep(0.1)
    names = [Path(f"/proc/{pid}/cmdline").read_bytes() for pid in left]
    _gone(p.pid, 0)
    assert names == [b"sleep\x00600\x00"], names
    assert not folder.exists()


@pytest.mark.skipif(not (sys.platform.startswith("linux") and parallel.ray_available()
                         and os.environ.get("TORCHPROMP_SLOW")),
                    reason="Ray's local start takes ~45 s here: TORCHPROMP_SLOW=1 runs it")
def test_sigkill_of_a_ray_run_leaves_no_process_and_writes_nothing_after(recipe_file,
                                                                          tmp_path):
    import time

    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "torchpromp.jobs.cli", "generate",
                          str(recipe_file), "--out", str(out), "--n", "40", "--ray", "local",
                          "--workers", "2", "--quiet", "--no-plots"], env=ENV,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         start_new_session=True)
    deadline = time.monotonic() + 300
    while not list(out.glob("shards/shard_*/done.json")):
        assert p.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    assert len(_session(p.pid)) >= 6  # driver, GCS, raylet, agents, workers, reaper
    p.kill()
    p.wait()
    assert _gone(p.pid) == [], "processes of the killed Ray run survive"
    time.sleep(0.3)
    before = _files(out)
    time.sleep(3.0)
    assert _files(out) == before


# ----------------------------------- 10. one line, naming the key or the path (28.3-4)
def _edit(recipe_file: Path, *pairs: str) -> str:
    text = recipe_file.read_text()
    for a, b in zip(pairs[::2], pairs[1::2], strict=True):
        assert a in text, a
        text = text.replace(a, b)
    return text


_BAD = {  # case: (recipe bytes or path, extra CLI arguments, what the line must name)
    "binary": (lambda r, d: b"\xff\xfe\x00\x81garbage", (), "is not UTF-8 text"),
    "latin-1": (lambda r, d: _edit(r, 'name = "planar_2dof"', 'name = "caf\xe9"').encode(
        "latin-1"), (), "byte 0xe9"),
    "duration 1e308": (lambda r, d: _edit(r, "duration = 1.0", "duration = 1e308"), (),
                       "primitive.duration: expected duration * fps + 1 <= 100000"),
    "duration 1e5 at 1000 fps": (lambda r, d: _edit(r, "duration = 1.0", "duration = 1e5",
                                                    "fps = 100", "fps = 1000"), (),
                                 "primitive.duration"),
    "a shard too big": (lambda r, d: _edit(r, "duration = 1.0", "duration = 100.0",
                                           "shard_size = 2", "shard_size = 1000",
                                           "n_trajectories = 4", "n_trajectories = 1000"),
                        (), "output.shard_size: expected shard_size * frames <= 1000000"),
    "start and goal 1e300": (lambda r, d: _edit(r, "value = [0.0, 0.0]", "value = [1e300, 0.0]",
                                                "value = [0.4, 0.4]", "value = [0.4, -1e300]"),
                             (), "start.value: expected numbers <= 1e+06, got 1e+300"),
    "lam 1e300": (lambda r, d: _edit(r, "lam = 0.01", "lam = 1e300"), (), "primitive.lam"),
    "basis_margin 1e300": (lambda r, d: _edit(r, "lam = 0.01", "lam = 0.01\nbasis_margin = 1e300"),
                           (), "primitive.basis_margin"),
    "sigma_lambda 1e300": (lambda r, d: _edit(r, "sigma_lambda = 0.2", "sigma_lambda = 1e300"),
                           (), "contextual.sigma_lambda"),
    "missing, no .toml": (lambda r, d: d / "no_such_recipe", (),
                          "no_such_recipe: No such file or directory"),
    "a directory": (lambda r, d: d, (), "Is a directory"),
    "/dev/null": (lambda r, d: Path("/dev/null"), (), "(recipe file /dev/null)"),
    "--n 0": (lambda r, d: r, ("--n", "0"), "--n: expected a positive integer, got 0"),
    "--n 10^9": (lambda r, d: r, ("--n", str(10**9)), "--n: expected an integer <= 100000000"),
    "--ray ''": (lambda r, d: r, ("--ray", ""), "--ray: expected 'local' or a cluster address"),
}


@pytest.mark.parametrize("case", sorted(_BAD))
def test_a_bad_recipe_or_argument_is_one_line_naming_it_and_writes_nothing(
        recipe_file, tmp_path, capfd, case):
    make, extra, expect = _BAD[case]
    made = make(recipe_file, tmp_path)
    if isinstance(made, str | bytes):
        path = tmp_path / "bad.toml"
        path.write_bytes(made.encode() if isinstance(made, str) else made)
        made = path
    out = tmp_path / "run"
    usage = case in ("--n 0", "--ray ''")  # argparse's: it exits 2 with one line
    with pytest.raises(SystemExit) if usage else contextlib.nullcontext():
        code, err = _cli(capfd, "generate", made, "--out", out, "--quiet", *extra)
    if usage:
        err = [line for line in capfd.readouterr().err.splitlines() if line.strip()]
        code = 2
    assert code == 2 and len(err) == 1, err
    assert expect in err[0] and "Traceback" not in err[0]
    assert not out.exists()


def test_a_bad_n_from_python_names_the_argument(recipe_file, tmp_path):
    with pytest.raises(RecipeError, match=r"^n: expected an integer >= 1, got 0"):
        generate(recipe_file, tmp_path / "run", n=0, progress=False)


def test_a_manifest_with_damaged_writes_is_overwritten_removing_only_run_entries(
        reference, recipe_file, tmp_path, capfd):
    out = _copy(reference, tmp_path / "run")
    (out / "mine.txt").write_text("the user's")
    m = json.loads((out / MANIFEST).read_text())
    atomic_write_text(out / MANIFEST, json.dumps({**m, "writes": 5}))
    code, err = _cli(capfd, "generate", recipe_file, "--out", out, "--quiet", "--no-plots",
                     "--overwrite")
    assert code == 0, err
    _same_outputs(out, reference)
    assert (out / "mine.txt").read_text() == "the user's"


@pytest.mark.parametrize("field", ["recipe_source", "recipe", "seed"])
def test_resume_of_a_manifest_with_a_field_of_the_wrong_type_is_one_line(
        reference, recipe_file, tmp_path, capfd, field):
    out = _copy(reference, tmp_path / "run")
    m = json.loads((out / MANIFEST).read_text())
    atomic_write_text(out / MANIFEST, json.dumps({**m, field: [5]}))
    code, err = _cli(capfd, "generate", recipe_file, "--out", out, "--quiet", "--resume")
    assert code == 2 and len(err) == 1, err
    assert f"is damaged ({field}: expected" in err[0] and "--overwrite" in err[0]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc")
def test_ctrl_c_while_the_fork_server_starts_is_one_line(recipe_file, tmp_path):
    """Ctrl-C (SIGINT to the process group, as a terminal sends it) while the workers'
    fork server imports its preloads: the driver's line only, no traceback."""
    import time

    p = subprocess.Popen([sys.executable, "-m", "torchpromp.jobs.cli", "generate",
                          str(recipe_file), "--out", str(tmp_path / "run"), "--workers", "2",
                          "--quiet", "--no-plots"], env=ENV, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 120
    while not any("forkserver" in Path(f"/proc/{pid}/cmdline").read_text(errors="replace")
                  for pid in _session(p.pid) if pid != p.pid):
        assert p.poll() is None and time.monotonic() < deadline, p.communicate()
        time.sleep(0.02)
    os.killpg(p.pid, signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert "interrupted while" in _one_line(err)
    assert _gone(p.pid) == []


# --------------------------------------------------- 11. symbolic links (28.9)
@pytest.mark.parametrize("flag", ["--overwrite", "--resume"])
@pytest.mark.parametrize("entry", ["plots", "shards"])
def test_a_symlinked_folder_of_the_run_is_refused_and_the_users_files_are_kept(
        reference, recipe_file, tmp_path, capfd, flag, entry):
    out = _copy(reference, tmp_path / "run")
    users = tmp_path / "users"
    shutil.copytree(out / entry, users) if (out / entry).exists() else users.mkdir()
    (users / "trajectories.png").write_bytes(b"the user's own picture")
    before = {p.relative_to(users): p.read_bytes() for p in users.rglob("*") if p.is_file()}
    shutil.rmtree(out / entry, ignore_errors=True)
    (out / entry).symlink_to(users, target_is_directory=True)
    code, err = _cli(capfd, "generate", recipe_file, "--out", out, "--quiet", flag)
    assert code == 2 and len(err) == 1, err
    assert f"{out / entry} is a symbolic link (to {users})" in err[0]
    assert {p.relative_to(users): p.read_bytes() for p in users.rglob("*") if p.is_file()} \
        == before
    assert (out / entry).is_symlink()


# ------------------------------------------ 12. recovery past a damaged chunk (28.6)
def test_recovery_skips_a_damaged_chunk_the_summary_indexes_and_counts_its_messages(
        reference, tmp_path):
    import torch
    from mcap.reader import make_reader
    from mcap.records import Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    clean_path = reference / "trajectories.mcap"
    clean = read_recording(clean_path).trajectories
    data = clean_path.read_bytes()
    with open(clean_path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes,
                        key=lambda c: c.chunk_start_offset)
    with_trajectories = 0
    for k, ci in enumerate(chunks):
        raw = data[ci.chunk_start_offset: ci.chunk_start_offset + ci.chunk_length]
        chunk = next(StreamReader(io.BytesIO(raw), skip_magic=True, emit_chunks=True).records)
        n_messages = sum(isinstance(r, Message) for r in breakup_chunk(chunk))
        damaged = bytearray(data)
        damaged[ci.chunk_start_offset + ci.chunk_length // 2] ^= 0x01
        path = tmp_path / f"chunk{k}.mcap"
        path.write_bytes(bytes(damaged))
        got = recover_recording(path, tmp_path / f"chunk{k}_recovered.mcap")
        assert got.dropped == n_messages > 0, k
        lost = len(clean) - len(got.trajectories)
        assert lost <= 1, k  # at most the damaged chunk's trajectory
        with_trajectories += lost
        kept = [r for r in clean if any(torch.equal(r.q, g.q) for g in got.trajectories)]
        assert len(kept) == len(got.trajectories), k
        again = read_recording(tmp_path / f"chunk{k}_recovered.mcap").trajectories
        assert [r.q.tolist() for r in again] == [r.q.tolist() for r in got.trajectories]
    assert with_trajectories == len(clean)  # every trajectory lives in one chunk


# ------------------------------------------------- 13. the LeRobot readers (28.7)
_LEROBOT_DAMAGE = {
    "data parquet truncated": lambda r: _cut(r / "data" / "chunk-000" / "file-000.parquet"),
    "data parquet emptied": lambda r: (r / "data" / "chunk-000" / "file-000.parquet").write_bytes(
        b""),
    "episodes meta removed": lambda r: next((r / "meta" / "episodes").rglob("*.parquet")).unlink(),
    "tasks meta removed": lambda r: (r / "meta" / "tasks.parquet").unlink(),
    "episodes meta truncated": lambda r: _cut(next((r / "meta" / "episodes").rglob("*.parquet"))),
}


@pytest.mark.parametrize("damage", sorted(_LEROBOT_DAMAGE))
def test_the_lerobot_readers_name_the_dataset_and_never_go_to_the_hub(reference, tmp_path,
                                                                       damage):
    from torchpromp.io.lerobot import count_episodes, load_episodes

    root = tmp_path / "lerobot"
    shutil.copytree(reference / "lerobot", root)
    assert count_episodes(root) == len(load_episodes(root)) > 0  # intact first
    _LEROBOT_DAMAGE[damage](root)
    assert count_episodes(root) is None
    with pytest.raises((FileNotFoundError, ValueError)) as info:
        load_episodes(root)
    msg = str(info.value)
    assert str(root) in msg and "\n" not in msg and "huggingface" not in msg.lower(), msg
