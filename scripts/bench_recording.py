"""Benchmark MCAP recording against trajectory generation.

Records N trajectories (default 10,000) of 100 steps x 7 DoF with
``torchpromp.io.Recorder``, with and without compression, for two payloads:

- ``joints``: times, positions, velocities, context and the primitive reference
  (the exact record plus 100 ROS 2 JointState messages per trajectory);
- ``full``: also two obstacles, the end-effector path (PosesInFrame) and the
  mean +/- 2 sigma tube (SceneUpdate); once more with ``view_every=10`` (the views
  show every 10th step, the exact record keeps all of them).

Reported side by side in the same process: the time to generate the same trajectories
with ``ProMP.sample`` (positions) and with weight samples mapped to positions and
velocities, recording throughput (trajectories/s, MB/s of file written), file size,
read-back time, and the ratio of recording to generation time. A second table compares
the vectorised JointState CDR encoder with mcap-ros2-support's per-message encoder on the
same messages.

    python scripts/bench_recording.py [--n 10000] [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from mcap_ros2._dynamic import serialize_dynamic

import torchpromp as tp
from torchpromp.io import Recorder, read_recording
from torchpromp.io.mcap_writer import _JointStateEncoder
from torchpromp.io.schemas import JOINT_STATE_MSGDEF

T_STEPS, N_DOF, N_BASIS = 100, 7, 20


def make_primitive() -> tp.ProMP:
    basis = tp.GaussianBasis(N_BASIS)
    y0 = torch.zeros(N_DOF, dtype=torch.float64)
    yT = torch.linspace(0.3, 0.9, N_DOF, dtype=torch.float64)
    return tp.from_endpoints(y0, yT, basis, prior_var=0.05)


def generate(p: tp.ProMP, t: torch.Tensor, n: int, seed: int):
    """Time both ways of generating n trajectories; return (q, qd, timings)."""
    g = torch.Generator().manual_seed(seed)
    t0, c0 = time.perf_counter(), time.process_time()
    p.sample(t, (n,), generator=g)
    t_sample, c_sample = time.perf_counter() - t0, time.process_time() - c0
    g = torch.Generator().manual_seed(seed)
    t0, c0 = time.perf_counter(), time.process_time()
    w = p.rsample_weights((n,), generator=g)
    q = p.trajectory(w, t)
    qd = p.trajectory(w, t, observe="velocity")
    t_state, c_state = time.perf_counter() - t0, time.process_time() - c0
    return q, qd, {"sample_s": t_sample, "sample_cpu_s": c_sample,
                   "sample_state_s": t_state, "sample_state_cpu_s": c_state}


def record(path: Path, p: tp.ProMP, t: torch.Tensor, q: torch.Tensor, qd: torch.Tensor,
           compression: str | None, payload: str, every: int = 1) -> tuple[float, float]:
    """Record; return (wall seconds, CPU seconds of this process)."""
    n = q.shape[0]
    obstacles = torch.tensor([[0.4, 0.1, 0.3], [0.5, -0.2, 0.3]], dtype=torch.float64)
    radii = torch.tensor([0.05, 0.04], dtype=torch.float64)
    std = torch.full((T_STEPS, 3), 0.01, dtype=torch.float64)
    ctx_all = q[:, [T_STEPS // 2, -1]]  # (n, 2, d): via-points as context
    xi = torch.full((2,), 0.98, dtype=torch.float64)
    t0, c0 = time.perf_counter(), time.process_time()
    with Recorder(path, metadata={"recipe": "bench", "seed": "0"},
                  compression=compression, view_every=every) as rec:
        pid = rec.add_primitive(p)
        for i in range(n):
            kw = {}
            if payload == "full":
                ee = q[i, :, :3]
                kw = dict(obstacles=obstacles, obstacle_radii=radii, ee_path=ee, tube=(ee, std))
            rec.write_trajectory(t, q[i], qd[i], primitive=pid,
                                 context={"via_y": ctx_all[i], "xi": xi}, **kw)
    return time.perf_counter() - t0, time.process_time() - c0


def bench_encoders(q: torch.Tensor, qd: torch.Tensor, n: int) -> dict:
    names = [f"joint_{i + 1}" for i in range(N_DOF)]
    stamps = np.arange(T_STEPS, dtype=np.int64) * 10_000_000
    enc = _JointStateEncoder(names)
    qn, qdn = q[:n].numpy(), qd[:n].numpy()
    t0 = time.perf_counter()
    for i in range(n):
        enc.encode(stamps, qn[i], qdn[i])
    ours = time.perf_counter() - t0
    ref = serialize_dynamic("sensor_msgs/msg/JointState",
                            JOINT_STATE_MSGDEF)["sensor_msgs/msg/JointState"]
    t0 = time.perf_counter()
    for i in range(n):
        for k in range(T_STEPS):
            ref({"header": {"stamp": {"sec": int(stamps[k] // 10**9),
                                      "nanosec": int(stamps[k] % 10**9)}, "frame_id": ""},
                 "name": names, "position": qn[i, k].tolist(), "velocity": qdn[i, k].tolist(),
                 "effort": []})
    theirs = time.perf_counter() - t0
    return {"trajectories": n, "numpy_cdr_us_per_traj": 1e6 * ours / n,
            "mcap_ros2_us_per_traj": 1e6 * theirs / n, "speedup": theirs / ours}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=10_000, help="trajectories (default 10,000)")
    ap.add_argument("--quick", action="store_true", help="small smoke run (n = 300)")
    ap.add_argument("--smoke", action="store_true", help="a few seconds (CI)")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    ap.add_argument("--repeat", type=int, default=2,
                    help="runs per configuration; the fastest is reported (default 2)")
    args = ap.parse_args()
    n = 300 if args.quick else args.n
    if args.smoke:
        n, args.repeat = 10, 1
    torch.set_num_threads(1)

    p = make_primitive()
    t = torch.linspace(0.0, float(p.duration), T_STEPS, dtype=torch.float64)
    runs = [generate(p, t, n, seed=0) for _ in range(max(1, args.repeat))]
    q, qd, _ = runs[0]
    gen = {k: min(r[2][k] for r in runs) for k in runs[0][2]}

    results = []
    with tempfile.TemporaryDirectory() as tmp:
        configs = [(payload, compression, 1) for payload in ("joints", "full")
                   for compression in (None, "lz4", "zstd")] + [("full", "zstd", 10)]
        for payload, compression, every in configs:
            path = Path(tmp) / f"{payload}-{compression}-{every}.mcap"
            # best of --repeat: on a shared machine the minimum is the least noisy
            secs, cpu = min(record(path, p, t, q, qd, compression, payload, every)
                            for _ in range(max(1, args.repeat)))
            size = path.stat().st_size
            row = {"payload": payload, "compression": compression or "none", "n": n,
                   "view_every": every,
                   "record_s": secs, "record_cpu_s": cpu, "traj_per_s": n / secs,
                   "mb_per_s": size / 1e6 / secs, "file_mb": size / 1e6,
                   "bytes_per_traj": size / n,
                   "record_over_sample": secs / gen["sample_s"],
                   "record_over_sample_state": secs / gen["sample_state_s"],
                   "cpu_record_over_sample_state": cpu / gen["sample_state_cpu_s"]}
            if payload == "full":
                reads = []
                for _ in range(max(1, args.repeat)):
                    t0 = time.perf_counter()
                    back = read_recording(path)
                    reads.append(time.perf_counter() - t0)
                row["read_s"] = min(reads)
                assert torch.equal(back.stacked("q"), q)  # bit-exact, all of it
            results.append(row)
            path.unlink()
    enc = bench_encoders(q, qd, min(n, 200))

    print(f"\nRecording {n} trajectories x {T_STEPS} steps x {N_DOF} DoF "
          f"(torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"best of {max(1, args.repeat)})")
    print(f"generation: ProMP.sample {gen['sample_s']:.3f} s (CPU {gen['sample_cpu_s']:.3f} s, "
          f"{n / gen['sample_s']:,.0f} traj/s); weights -> (q, qd) "
          f"{gen['sample_state_s']:.3f} s (CPU {gen['sample_state_cpu_s']:.3f} s, "
          f"{n / gen['sample_state_s']:,.0f} traj/s)\n")
    hdr = (f"{'payload':8} {'compr.':6} {'view 1/k':>8} {'record s':>9} {'CPU s':>7} "
           f"{'traj/s':>8} {'MB/s':>7} {'file MB':>8} {'kB/traj':>8} {'read s':>7} "
           f"{'rec/sample':>11} {'rec/(q,qd)':>11} {'CPU ratio':>10}")
    print(hdr)
    print("-" * len(hdr))
    for r in results:
        read = f"{r['read_s']:7.2f}" if "read_s" in r else f"{'-':>7}"
        print(f"{r['payload']:8} {r['compression']:6} {r['view_every']:8d} "
              f"{r['record_s']:9.2f} {r['record_cpu_s']:7.2f} {r['traj_per_s']:8.0f} "
              f"{r['mb_per_s']:7.2f} {r['file_mb']:8.2f} {r['bytes_per_traj'] / 1e3:8.2f} "
              f"{read} {r['record_over_sample']:10.1f}x {r['record_over_sample_state']:10.1f}x "
              f"{r['cpu_record_over_sample_state']:9.1f}x")
    print(f"\nJointState CDR encoding, {enc['trajectories']} trajectories x {T_STEPS} messages:")
    print(f"  numpy (torchpromp)      {enc['numpy_cdr_us_per_traj']:10.1f} us/trajectory")
    print(f"  mcap-ros2-support       {enc['mcap_ros2_us_per_traj']:10.1f} us/trajectory")
    print(f"  ratio                   {enc['speedup']:10.1f}x")
    if args.json is not None:
        args.json.write_text(json.dumps({"n": n, "steps": T_STEPS, "dof": N_DOF,
                                         "generation": gen, "recording": results,
                                         "joint_state_encoding": enc}, indent=2))


if __name__ == "__main__":
    main()
