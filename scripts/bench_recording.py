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

The third table is the job's output stages on the job's shape (161 frames x 7 DoF, the
WAM with ``/tf``, two cylinders, the tube), ms per trajectory, each
with its peer in the same run: recording through torchpromp's sink against the same
Recorder on ``mcap``'s own ``Writer`` (one Python message object per message, what the
Recorder used before); the MCAP merge copying chunks against decoding and writing
again; the LeRobot export from the tensors against reading the recording back first;
the LeRobot merge.

    python scripts/bench_recording.py [--n 10000] [--stages-n 500] [--smoke] [--json PATH]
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
from torchpromp.io.cdr import JOINT_STATE_MSGDEF
from torchpromp.io.cdr import JointStateEncoder as _JointStateEncoder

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
    p.sample((n,), t=t, generator=g)
    t_sample, c_sample = time.perf_counter() - t0, time.process_time() - c0
    g = torch.Generator().manual_seed(seed)
    t0, c0 = time.perf_counter(), time.process_time()
    w = p.rsample_weights((n,), generator=g)
    q = p.trajectory(w, t=t)
    qd = p.trajectory(w, t=t, observe="velocity")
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


class _WriterSink:
    """``McapSink``'s interface on ``mcap.writer.Writer`` (one ``add_message`` a
    message): the Recorder as it wrote before, the peer of the stages table."""

    def __init__(self, stream, compression, library, metadata, schemas, channels):
        from mcap.writer import CompressionType, Writer

        self.stream = stream
        self.w = Writer(stream, chunk_size=1 << 62, compression={
            None: CompressionType.NONE, "zstd": CompressionType.ZSTD,
            "lz4": CompressionType.LZ4}[compression])
        self.w.start(profile="", library=library)
        for name, data in metadata:
            self.w.add_metadata(name, data)
        for sc in schemas:
            self.w.register_schema(*sc)
        self.channel_ids = {t: self.w.register_channel(t, e, sid, m)
                            for t, e, sid, m in channels}

    def add(self, topic, log_time, data, sequence=0):
        self.w.add_message(self.channel_ids[topic], log_time, data, log_time, sequence)

    def add_batch(self, topic, log_times, sequences, payloads):
        for lg, sq, row in zip(log_times.tolist(), sequences.tolist(), payloads, strict=True):
            self.add(topic, lg, row.tobytes(), sq)

    def commit(self, fsync=False):
        self.w.flush()

    def finish(self):
        self.w.finish()


def job_stages(n: int, repeat: int) -> dict:
    """The job's output stages per trajectory (ms), each against its peer."""
    import contextlib
    import os

    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from torchpromp.io import lerobot_merge, mcap_reader, mcap_writer
    from torchpromp.io.lerobot import LeRobotWriter

    n_t, shard = 161, max(2, n // 2)
    kin = tp.robots.wam7()
    g = torch.Generator().manual_seed(0)
    t = torch.arange(n_t, dtype=torch.float64) / 20
    q = 0.3 * torch.randn(n, n_t, 7, generator=g, dtype=torch.float64).cumsum(1) / n_t ** 0.5
    qd = torch.gradient(q, spacing=0.05, dim=1)[0]
    ee = kin.flange_position(q)
    std = torch.full((n, n_t, 3), 0.01, dtype=torch.float64)
    obs = torch.rand(n, 2, 2, generator=g, dtype=torch.float64)
    radii = torch.full((n, 2), 0.03, dtype=torch.float64)
    ctx = {"targets": torch.randn(n, 1, 2, generator=g, dtype=torch.float64),
           "plane_path": ee[..., :2]}
    opts = dict(kinematics=kin, frame_id="wam_base", obstacle_shape="cylinder",
                obstacle_height=-0.3, obstacle_extent=(-0.05, 0.2),
                robot_joint_names=kin.joint_names, robot_description=tp.robots.wam7_urdf())
    prim = make_primitive()

    def record(path, idx, first=0, poses=None, tf=True):
        kw = opts if tf else {k: v for k, v in opts.items() if k != "kinematics"}
        with mcap_writer.Recorder(path, {"run": "bench"}, first_index=first, **kw) as rec:
            pid = rec.add_primitive(prim)
            for i in idx:
                rec.write_trajectory(t, q[i], qd[i], primitive=pid,
                                     context={k: v[i] for k, v in ctx.items()},
                                     obstacles=obs[i], obstacle_radii=radii[i], ee_path=ee[i],
                                     tube=(ee[i], std[i]), info={"feasible": True},
                                     link_poses=None if poses is None else poses[i])

    def best(fn) -> float:
        out = []
        for _ in range(max(1, repeat)):
            t0 = time.process_time()
            fn()
            out.append(time.process_time() - t0)
        return 1e3 * min(out) / n

    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        poses = None  # /tf from the chain's offsets and axes (no FK); not counted apart
        rows["record (torchpromp sink)"] = best(lambda: record(tmp / "a.mcap", range(n),
                                                               poses=poses))
        rows["record without /tf (no kinematics)"] = best(
            lambda: record(tmp / "c.mcap", range(n), tf=False))
        with contextlib.ExitStack() as st:
            st.callback(setattr, mcap_writer, "McapSink", mcap_writer.McapSink)
            mcap_writer.McapSink = _WriterSink
            rows["record (peer: mcap Writer, a message each)"] = best(
                lambda: record(tmp / "b.mcap", range(n), poses=poses))
            rows["record without /tf (peer: mcap Writer)"] = best(
                lambda: record(tmp / "d.mcap", range(n), tf=False))
        shards = [tmp / "s0.mcap", tmp / "s1.mcap"]
        record(shards[0], range(shard), 0, poses)
        record(shards[1], range(shard, n), shard, poses)

        def merge():
            with mcap_writer.Recorder(tmp / "m.mcap", {"run": "bench"}, **opts) as rec:
                for s_ in shards:
                    rec.append_recording(s_)
        rows["MCAP merge (copy the chunks)"] = best(merge)
        assert (tmp / "m.mcap").read_bytes() == (tmp / "a.mcap").read_bytes()
        with contextlib.ExitStack() as st:
            st.callback(setattr, mcap_reader, "copyable_chunks", mcap_reader.copyable_chunks)
            mcap_reader.copyable_chunks = lambda *a: None
            rows["MCAP merge (peer: decode, write again)"] = best(merge)
        env = torch.cat([ctx["targets"].reshape(n, -1), obs.reshape(n, -1), radii], 1)

        def export(root, from_file):
            import shutil

            shutil.rmtree(root, ignore_errors=True)
            with LeRobotWriter(root, 20, 7, env.shape[1]) as w:
                if from_file:
                    for r in read_recording(tmp / "a.mcap").trajectories:
                        w.add_episode(r.t, r.q, r.qd, torch.cat([
                            r.context["targets"].reshape(-1), r.obstacles.reshape(-1),
                            r.obstacle_radii]))
                else:
                    for i in range(n):
                        w.add_episode(t, q[i], qd[i], env[i])
        rows["LeRobot export (from the tensors)"] = best(lambda: export(tmp / "le", False))
        rows["LeRobot export (peer: read the MCAP back)"] = best(
            lambda: export(tmp / "le2", True))
        half = [tmp / "h0", tmp / "h1"]
        for k, (a, b) in enumerate([(0, shard), (shard, n)]):
            import shutil

            shutil.rmtree(half[k], ignore_errors=True)
            with LeRobotWriter(half[k], 20, 7, env.shape[1]) as w:
                for i in range(a, b):
                    w.add_episode(t, q[i], qd[i], env[i])

        def lmerge():
            import shutil

            shutil.rmtree(tmp / "lm", ignore_errors=True)
            lerobot_merge.merge_lerobot(half, tmp / "lm")
        rows["LeRobot merge"] = best(lmerge)
    return {"trajectories": n, "frames": n_t, "ms_per_trajectory": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=10_000, help="trajectories (default 10,000)")
    ap.add_argument("--quick", "--smoke", action="store_true", dest="quick",
                    help="small smoke run (n = 300, stages n = 20)")
    ap.add_argument("--stages-n", type=int, default=500,
                    help="trajectories for the output-stages table (default 500)")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    ap.add_argument("--repeat", type=int, default=2,
                    help="runs per configuration; the fastest is reported (default 2)")
    args = ap.parse_args()
    n = 300 if args.quick else args.n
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
    stages = job_stages(20 if args.quick else args.stages_n, args.repeat)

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
    print(f"\nThe job's output stages, {stages['trajectories']} trajectories x "
          f"{stages['frames']} frames x 7 DoF (WAM, /tf, cylinders, tube), CPU ms per "
          "trajectory, best of --repeat:")
    for name, ms in stages["ms_per_trajectory"].items():
        print(f"  {name:45} {ms:8.3f}")
    if args.json is not None:
        args.json.write_text(json.dumps({"n": n, "steps": T_STEPS, "dof": N_DOF,
                                         "generation": gen, "recording": results,
                                         "joint_state_encoding": enc,
                                         "job_stages": stages}, indent=2))


if __name__ == "__main__":
    main()
