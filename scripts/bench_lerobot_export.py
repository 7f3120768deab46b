"""Benchmark the LeRobot export: per-episode time of lerobot's own writer against
``LeRobotWriter``, and the peak memory of a streaming shard merge.

1. Export: the same ``--episodes`` episodes (161 frames x 7 DoF, a 9-long environment
   state, the main job's shape) written

   - ``lerobot add_frame``: lerobot 0.4.4's writer, one ``add_frame`` per frame and
     ``save_episode`` per episode (with ``embed_images`` skipped, as torchpromp's
     previous writer did: these datasets have no images);
   - ``LeRobotWriter``: torchpromp's writer (whole arrays per episode, pyarrow).

   Best of ``--repeat`` runs, in the same process; ms per episode and frames/s.
2. Merge: ``merge_lerobot`` of ``--shards`` shard datasets holding n episodes in all,
   for each n of ``--merge-n``, each in a fresh process: peak RSS of the process, its
   growth over the RSS after the imports, and arrow's peak of live buffers (flat in n if
   the merge streams; the RSS peak also carries the allocator's wandering high-water mark).

    python scripts/bench_lerobot_export.py [--episodes 40] [--merge-n 100 1000] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import numpy as np
import torch

T_FRAMES, N_DOF, ENV_DIM, FPS = 161, 7, 9, 20


def episodes(n: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [(rng.normal(size=(T_FRAMES, N_DOF)), rng.normal(size=(T_FRAMES, N_DOF)),
             rng.normal(size=ENV_DIM)) for _ in range(n)]


def export_lerobot_add_frame(root: Path, eps) -> float:
    """lerobot's own writer, frame by frame; seconds."""
    import lerobot.datasets.lerobot_dataset as lds
    from lerobot.utils.utils import SuppressProgressBars

    from torchpromp.io.lerobot_export import ACTION_KEY, ENV_KEY, STATE_KEY, lerobot_features

    t0 = time.perf_counter()
    ds = lds.LeRobotDataset.create("bench/old", FPS, lerobot_features(N_DOF, ENV_DIM),
                                   root=root, use_videos=False)
    embed = lds.embed_images
    lds.embed_images = lambda d: d  # what the previous writer's fast_save did
    try:
        for q, qd, env in eps:
            q32, qd32 = q.astype(np.float32), qd.astype(np.float32)
            state = np.concatenate([q32, qd32], 1)
            action = np.concatenate([q32[1:], q32[-1:]])
            env32 = env.astype(np.float32)
            for k in range(T_FRAMES):
                ds.add_frame({STATE_KEY: state[k], ACTION_KEY: action[k],
                              ENV_KEY: np.array(env32), "task": "reach"})
            with SuppressProgressBars():
                ds.save_episode()
        ds.finalize()
    finally:
        lds.embed_images = embed
    return time.perf_counter() - t0


def export_writer(root: Path, eps) -> float:
    from torchpromp.io.lerobot_export import LeRobotWriter

    t0 = time.perf_counter()
    with LeRobotWriter(root, FPS, N_DOF, ENV_DIM) as w:
        for q, qd, env in eps:
            w.add_episode(None, q, qd, env)
    return time.perf_counter() - t0


def bench_export(n: int, repeat: int, tmp: Path) -> list[dict]:
    eps = episodes(n)
    rows = []
    for name, fn in (("lerobot add_frame", export_lerobot_add_frame),
                     ("LeRobotWriter", export_writer)):
        secs = []
        for r in range(repeat):
            root = tmp / f"export-{name.replace(' ', '_')}-{r}"
            secs.append(fn(root, eps))
            shutil.rmtree(root)
        best = min(secs)
        rows.append({"writer": name, "episodes": n, "frames_per_episode": T_FRAMES,
                     "ms_per_episode": 1e3 * best / n, "frames_per_s": n * T_FRAMES / best})
    rows[1]["speedup"] = rows[0]["ms_per_episode"] / rows[1]["ms_per_episode"]
    return rows


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def merge_child(shards: list[str], out: str) -> None:
    """Runs in a fresh process: the merge alone, with its memory."""
    torch.set_num_threads(1)
    import lerobot.datasets.lerobot_dataset  # noqa: F401  (imports, not the merge)
    import pyarrow as pa

    from torchpromp.io.lerobot_merge import merge_lerobot

    base = _rss_mb()
    t0 = time.perf_counter()
    n = merge_lerobot(shards, out)
    secs = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    # the allocator's high-water mark wanders by tens of MB; arrow's own peak of live
    # buffers is the cleaner sign of streaming
    print(json.dumps({"episodes": n, "merge_s": secs, "rss_after_imports_mb": base,
                      "peak_rss_mb": peak, "growth_mb": peak - base,
                      "arrow_peak_mb": pa.default_memory_pool().max_memory() / 2**20}))


def bench_merge(ns: list[int], n_shards: int, tmp: Path) -> list[dict]:
    from torchpromp.io.lerobot_export import LeRobotWriter

    rows = []
    for n in ns:
        shards = []
        eps = episodes(n, seed=n)
        per = -(-n // n_shards)
        for s in range(n_shards):
            part = eps[s * per:(s + 1) * per]
            if not part:
                break
            root = tmp / f"merge{n}-shard{s}"
            with LeRobotWriter(root, FPS, N_DOF, ENV_DIM) as w:
                for q, qd, env in part:
                    w.add_episode(None, q, qd, env)
            shards.append(str(root))
        del eps
        out = tmp / f"merged{n}"
        res = subprocess.run([sys.executable, __file__, "--merge-child", str(out), *shards],
                             check=True, capture_output=True, text=True)
        row = json.loads(res.stdout.strip().splitlines()[-1])
        row["shards"] = len(shards)
        row["dataset_mb"] = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 2**20
        rows.append(row)
        shutil.rmtree(out)
        for s in shards:
            shutil.rmtree(s)
    return rows


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--merge-child":
        merge_child(sys.argv[3:], sys.argv[2])
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=40, help="episodes timed per writer")
    ap.add_argument("--repeat", type=int, default=2, help="runs per writer; the best counts")
    ap.add_argument("--merge-n", type=int, nargs="*", default=[100, 1000],
                    help="total episodes of each merge (default 100 1000)")
    ap.add_argument("--shards", type=int, default=10, help="shards per merge (default 10)")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    ap.add_argument("--smoke", action="store_true", help="a few seconds (CI)")
    args = ap.parse_args()
    if args.smoke:
        args.episodes, args.repeat, args.merge_n, args.shards = 2, 1, [4], 2
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        export = bench_export(args.episodes, max(1, args.repeat), Path(tmp))
        merge = bench_merge(args.merge_n, args.shards, Path(tmp))

    print(f"\nLeRobot export, {T_FRAMES} frames x {N_DOF} DoF + env {ENV_DIM} per episode, "
          f"best of {max(1, args.repeat)} x {args.episodes} episodes")
    print(f"{'writer':<20} {'ms/episode':>11} {'frames/s':>10} {'speedup':>8}")
    for r in export:
        sp = f"{r['speedup']:7.1f}x" if "speedup" in r else f"{'':>8}"
        print(f"{r['writer']:<20} {r['ms_per_episode']:11.2f} {r['frames_per_s']:10.0f} {sp}")
    print(f"\nmerge_lerobot of {args.shards} shards (fresh process each)")
    print(f"{'episodes':>9} {'merge s':>8} {'dataset MB':>11} {'RSS after imports':>18} "
          f"{'peak RSS MB':>12} {'growth MB':>10} {'arrow peak MB':>14}")
    for r in merge:
        print(f"{r['episodes']:9d} {r['merge_s']:8.2f} {r['dataset_mb']:11.1f} "
              f"{r['rss_after_imports_mb']:18.1f} {r['peak_rss_mb']:12.1f} {r['growth_mb']:10.1f} "
              f"{r['arrow_peak_mb']:14.1f}")
    if args.json:
        args.json.write_text(json.dumps({"export": export, "merge": merge}, indent=2))


if __name__ == "__main__":
    main()
