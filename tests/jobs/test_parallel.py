"""Parallel generation: the same bytes whatever runs the shards (one process, two
worker processes, a local Ray instance) and whatever OMP_NUM_THREADS says; worker
failures and Ctrl-C reach the driver; per-worker statistics add up."""

import json
import os
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
import torch

from torchpromp.jobs import generate as generate_mod
from torchpromp.jobs import parallel
from torchpromp.jobs.cli import main
from torchpromp.jobs.parallel import LocalProcesses, ShardRun, one_thread, worker_stats
from torchpromp.jobs.shard import ShardResult

DATASETS = Path(__file__).resolve().parents[2] / "datasets"
HAS_RAY = parallel.ray_available()

# n = 8 in 4 shards, so both workers get shards; each configuration in a fresh
# process, as a user runs the command, with the thread count set before torch loads
CHILD = """
import json, sys
from torchpromp.jobs.generate import generate
from torchpromp.jobs.recipe import load_recipe
r = load_recipe(sys.argv[1]).with_overrides(n_trajectories=8, shard_size=2, n_samples=200)
for spec in sys.argv[3:]:
    workers, ray = spec.split(":")
    s = generate(r, f"{sys.argv[2]}/{workers}-{ray}", progress=False, plots=False,
                 workers=int(workers), ray=ray or None)
    print(json.dumps({"spec": spec, "executor": s["parallel"]["executor"],
                      "workers": sorted(s["workers"])}))
"""


def _outputs(folder: Path) -> dict[str, bytes]:
    """Every byte of the MCAP recording and the LeRobot dataset."""
    files = [folder / "trajectories.mcap", *sorted((folder / "lerobot").rglob("*"))]
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in files if p.is_file()}


def _summary_data(folder: Path) -> str:
    """summary.json's text without its timing and worker fields."""
    data = json.loads((folder / "summary.json").read_text())
    return json.dumps({k: v for k, v in data.items()
                       if k not in generate_mod.SUMMARY_RUN_FIELDS}, indent=2)


def _generate_in_child(out: Path, threads: int, *specs: str) -> list[dict]:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": str(threads),
           "MKL_NUM_THREADS": str(threads)}
    proc = subprocess.run([sys.executable, "-c", CHILD, str(DATASETS / "planar_2dof.toml"),
                           str(out), *specs], capture_output=True, text=True, env=env,
                          timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]


def test_same_bytes_for_one_or_two_workers_ray_and_any_thread_count(tmp_path):
    one = _generate_in_child(tmp_path / "omp1", 1, "1:")
    many = _generate_in_child(tmp_path / "omp2", 2, "1:", "2:", *(["2:local"] if HAS_RAY else []))
    assert [r["executor"] for r in one + many] == \
        ["in-process", "in-process", "processes", *(["ray"] if HAS_RAY else [])]
    assert all(len(r["workers"]) == 2 for r in many[1:]), many  # both workers ran shards
    reference = _outputs(tmp_path / "omp1" / "1-")
    assert "trajectories.mcap" in reference and any(k.endswith(".parquet") for k in reference)
    for run in ["omp2/1-", "omp2/2-", *(["omp2/2-local"] if HAS_RAY else [])]:
        got = _outputs(tmp_path / run)
        assert got.keys() == reference.keys(), run
        differ = [k for k in reference if got[k] != reference[k]]
        assert not differ, f"{run}: {differ} differ from OMP_NUM_THREADS=1, --workers 1"
        # the summary too, but for the fields that say how the run went
        assert _summary_data(tmp_path / run) == _summary_data(tmp_path / "omp1" / "1-"), run
    summary = json.loads((tmp_path / "omp2" / "2-" / "summary.json").read_text())
    stats = summary["workers"]
    assert sum(w["trajectories"] for w in stats.values()) == summary["n_trajectories"] == 8
    assert sum(w["shards"] for w in stats.values()) == summary["shards"] == 4
    assert sum(w["solved"] for w in stats.values()) == summary["n_feasible"]
    for w in stats.values():
        assert w["peak_rss_mb"] > 0 and w["cpu_s"] > 0
        assert set(w["seconds"]) == set(w["stage_peak_rss_mb"]) >= {"avoidance", "recording"}
    assert set(summary["peak_rss_mb"]) == {"contextual_fit", "shards", "merge", "lerobot"}


def test_ray_missing_gets_a_one_line_install_hint(monkeypatch):
    monkeypatch.setattr(parallel, "ray_available", lambda: False)
    with pytest.raises(ImportError, match=r"^[^\n]*pip install 'torchpromp\[ray\]'$"):
        parallel.make_executor(None, workers=2, ray="local")


def test_cli_without_ray_prints_how_to_install_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(parallel, "ray_available", lambda: False)  # read when the CLI runs
    code = main(["generate", str(DATASETS / "planar_2dof.toml"), "--out", str(tmp_path / "o"),
                 "--ray", "local", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert "pip install 'torchpromp[ray]'" in err
    assert not (tmp_path / "o").exists()


def test_cli_workers_must_be_positive(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["generate", "--out", str(tmp_path / "o"), "--workers", "0"])
    assert "--workers" in capsys.readouterr().err


def test_one_thread_restores_the_callers_setting():
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        with pytest.raises(RuntimeError), one_thread():
            assert torch.get_num_threads() == 1
            raise RuntimeError("inside")
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def _alive(pids: list[int]) -> list[int]:
    alive = []
    for pid in pids:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            continue
        alive.append(pid)
    return alive


def test_worker_errors_and_crashes_reach_the_driver_and_stop_the_workers():
    # a worker that raises: its exception, in the driver
    with pytest.raises(ValueError, match="invalid literal"), \
            LocalProcesses(None, 1, fn=int) as ex:
        list(ex.imap(["not a number"]))
    # a worker that dies outright (as if killed or out of memory): an error, not a hang
    from concurrent.futures.process import BrokenProcessPool

    with pytest.raises(BrokenProcessPool), LocalProcesses(None, 1, fn=os._exit) as ex:
        list(ex.imap([3]))


def test_interrupt_terminates_busy_workers():
    t0 = time.perf_counter()
    with pytest.raises(KeyboardInterrupt), LocalProcesses(None, 2, fn=time.sleep) as ex:
        busy = [ex.pool.submit(time.sleep, 60) for _ in range(2)]
        while not all(f.running() for f in busy):
            time.sleep(0.05)
        pids = list(ex.pool._processes)
        assert len(pids) == 2 and _alive(pids) == pids
        raise KeyboardInterrupt  # as Ctrl-C does, while the driver waits on shards
    assert time.perf_counter() - t0 < 30  # not the workers' 60 s
    assert not _alive(pids)


def test_worker_stats_sum_per_worker():
    def run(index, worker, n, solved, wall, cpu, rss, seconds):
        res = ShardResult(index, n, Counter(solved=solved), seconds, solved,
                          peak_rss_mb={k: rss - 1 for k in seconds})
        return ShardRun(res, worker, wall, cpu, rss)

    runs = [run(0, "a", 4, 3, 2.0, 1.5, 100.0, {"avoidance": 1.0, "recording": 0.5}),
            run(2, "a", 2, 2, 1.0, 0.5, 120.0, {"avoidance": 0.25}),
            run(1, "b", 4, 1, 4.0, 3.0, 90.0, {"avoidance": 2.0})]
    stats = worker_stats(runs)
    assert stats["a"] == {"shards": 2, "trajectories": 6, "solved": 5, "wall_s": 3.0,
                          "cpu_s": 2.0, "peak_rss_mb": 120.0,
                          "seconds": {"avoidance": 1.25, "recording": 0.5},
                          "stage_peak_rss_mb": {"avoidance": 119.0, "recording": 99.0},
                          "trajectories_per_s": 2.0}
    assert stats["b"]["trajectories_per_s"] == 1.0 and stats["b"]["shards"] == 1


def test_bad_executor_arguments_are_refused():
    with pytest.raises(ValueError, match="workers"):
        parallel.make_executor(None, workers=0)
    with pytest.raises(ValueError, match="ray"):
        parallel.make_executor(None, workers=2, ray="")
    assert isinstance(parallel.make_executor(None, workers=1), parallel.InProcess)
    assert isinstance(parallel.make_executor(None, workers=3), parallel.LocalProcesses)


def test_ray_shard_files_are_written_done_json_last(tmp_path, monkeypatch):
    order = []
    real = Path.write_bytes
    monkeypatch.setattr(Path, "write_bytes", lambda p, b: (order.append(p.name), real(p, b)))
    shard = tmp_path / "shard_0000"
    shard.mkdir()
    (shard / "stale.txt").write_text("from an interrupted run")
    parallel._write_shard_files(shard, {"done.json": b"{}", "trajectories.mcap": b"x",
                                        "lerobot/data.parquet": b"y"})
    assert order[-1] == "done.json" and len(order) == 3
    assert not (shard / "stale.txt").exists()
    assert (shard / "lerobot" / "data.parquet").read_bytes() == b"y"


def test_workers_start_with_what_their_first_shard_imports_already_imported():
    # the fork server imports them once for every worker (2 s of lerobot a worker)
    pytest.importorskip("lerobot")
    probes = [f"{m!r} in __import__('sys').modules" for m in parallel.WORKER_PRELOAD]
    with LocalProcesses(None, 1, fn=eval) as ex:
        assert list(ex.imap(probes)) == [True] * len(probes)


def test_workers_start_with_one_thread_pools_and_the_driver_env_is_restored(monkeypatch):
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "7")
    monkeypatch.delenv("MKL_NUM_THREADS", raising=False)
    with LocalProcesses(None, 1, fn=os.getenv) as ex:
        got = list(ex.imap(["OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS"]))
    assert got == ["1", "1", "1"]
    assert os.environ["OPENBLAS_NUM_THREADS"] == "7" and "MKL_NUM_THREADS" not in os.environ


def test_the_threaded_merge_is_the_sequential_one_whatever_order_shards_finish(tmp_path):
    from torchpromp.jobs.export import OrderedMerge
    from torchpromp.jobs.generate import generate
    from torchpromp.jobs.model import build_model
    from torchpromp.jobs.recipe import load_recipe
    from torchpromp.jobs.shard import _recorder_options

    recipe = load_recipe(DATASETS / "planar_2dof.toml").with_overrides(
        n_trajectories=6, shard_size=2, n_samples=200)
    run = tmp_path / "run"
    generate(recipe, run, progress=False, plots=False)  # one process: merged after the shards
    model = build_model(recipe)
    dirs = sorted((run / "shards").glob("shard_*"))
    meta = {"recipe": recipe.source, "seed": str(recipe.seed), "name": recipe.name,
            "shards": str(len(dirs))}
    out = tmp_path / "again"
    merge = OrderedMerge(model, dirs, out / "trajectories.mcap", out / "lerobot", meta,
                         _recorder_options(model))
    out.mkdir()
    merge.start()
    for i in reversed(range(len(dirs))):  # the last shard finishes first
        time.sleep(0.05)
        merge.shard_done(i)
    merge.finish()
    summary = json.loads((run / "summary.json").read_text())
    assert merge.n_trajectories == 6 and merge.n_episodes == summary["lerobot_episodes"] > 0
    assert _outputs(out) == _outputs(run)

    stopped = OrderedMerge(model, dirs, tmp_path / "x.mcap", tmp_path / "x", meta,
                           _recorder_options(model))
    stopped.start()
    stopped.shard_done(1)  # shard 0 never finishes: the merges wait, then stop
    stopped.abort()
    assert stopped.n_trajectories == 0 and stopped.failed is None


def test_a_prestarted_fork_server_gives_workers_one_thread_pools(tmp_path):
    # a fresh interpreter, so that no fork server runs yet: the one started early (while
    # the model is built) must carry the one-thread environment to the workers it forks
    code = (
        "import os\n"
        "from torchpromp.jobs.parallel import LocalProcesses, prestart_workers\n"
        "if __name__ == '__main__':\n"
        "    os.environ['OMP_NUM_THREADS'] = '7'\n"
        "    prestart_workers()\n"
        "    assert os.environ['OMP_NUM_THREADS'] == '7'\n"
        "    os.environ['MKL_NUM_THREADS'] = '5'\n"  # after the fork server started
        "    with LocalProcesses(None, 1, fn=os.getenv) as ex:\n"
        "        print(list(ex.imap(['OMP_NUM_THREADS', 'MKL_NUM_THREADS'])))\n")
    script = tmp_path / "prestart.py"
    script.write_text(code)
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         timeout=120, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "['1', '1']"


def test_auto_workers_runs_small_jobs_in_the_driver_and_big_ones_on_every_core():
    small = parallel.MIN_TRAJECTORIES_FOR_WORKERS - 1
    assert parallel.auto_workers(small, 8, cores=4) == 1
    assert parallel.auto_workers(small + 1, 8, cores=4) == 4
    assert parallel.auto_workers(10**6, 3, cores=4) == 3  # never more workers than shards
    assert parallel.auto_workers(10**6, 1, cores=4) == 1
    assert parallel.auto_workers(10**6, 8, cores=1) == 1


def test_the_cli_default_runs_a_small_job_in_process(tmp_path, capsys):
    text = (DATASETS / "planar_2dof.toml").read_text().replace(
        "n_samples = 500", "n_samples = 50").replace("shard_size = 100", "shard_size = 2")
    recipe = tmp_path / "small.toml"
    recipe.write_text(text)
    out = tmp_path / "run"
    # 8 trajectories in 4 shards: workers would be started for them if the default were
    # the core count (the machine's cores are not consulted below the crossover)
    assert main(["generate", str(recipe), "--out", str(out), "--n", "8", "--quiet",
                 "--no-plots"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["parallel"]["executor"] == "in-process" and summary["shards"] == 4
