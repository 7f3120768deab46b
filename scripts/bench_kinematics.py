"""Benchmark: WAM kinematics through torchpromp versus pytorch-kinematics directly,
and the latency of task-space obstacle avoidance in the Fig. 5 scenario.

1. Forward kinematics + geometric Jacobian of the flange for N random
   configurations within the joint limits (default 100,000), in one batched call:
   ``tp.Kinematics(tp.robots.wam7()).jacobian(q, return_pose=True)`` against
   ``pytorch_kinematics.build_serial_chain_from_urdf(...).to(dtype).jacobian(q,
   ret_eef_pose=True)`` on the same URDF, in the same process. Also the
   positions and Jacobians of 13 link points (what link clearance needs), and the
   accuracy of each against an independent numpy DH product (float64 offsets
   recomputed by torchpromp; pytorch-kinematics keeps its parser's float32 ones).
2. Link-point positions and Jacobians at the sizes task-space avoidance asks for
   (one SCP iteration of the ``bench_avoid.py`` WAM case: 420 configurations x 9
   active points typically, 2,512 x 13 at most), one thread, float64:
   ``Kinematics.point_jacobians`` against pytorch-kinematics' forward kinematics
   followed by the geometric formula ``z_j x (p - o_j)`` with ``torch.cross`` (what
   ``Kinematics`` did before it had its own forward pass), same chain, same process.
3. Task-space avoidance (``taskspace.avoid_task``) for the Fig. 5 scenario
   (``scripts/fig5_wam.py``): a joint-space 7-DoF ProMP, two bottles kept clear of
   the flange and 13 link points at 40 time steps, joint limits on; the first
   call (the solvers are set up) and the warm calls are reported separately,
   beside the 2-D paper-mode problem of the same figure.

    python scripts/bench_kinematics.py [--quick] [--json PATH] [--threads N]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path


def _timeit(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        tic = time.perf_counter()
        fn()
        out.append(time.perf_counter() - tic)
    return out


def dh_flange(q):
    """Independent oracle: flange pose ``(N, 4, 4)`` by the DH product in numpy."""
    import numpy as np

    from torchpromp.robots import WAM7_DH

    n = q.shape[0]
    acc = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    for i, (a, al, d, th0) in enumerate(WAM7_DH):
        ct, st = np.cos(q[:, i] + th0), np.sin(q[:, i] + th0)
        ca, sa = np.cos(al), np.sin(al)
        A = np.zeros((n, 4, 4))
        A[:, 0] = np.stack([ct, -st * ca, st * sa, a * ct], -1)
        A[:, 1] = np.stack([st, ct * ca, -ct * sa, a * st], -1)
        A[:, 2] = [0.0, sa, ca, d]
        A[:, 3] = [0.0, 0.0, 0.0, 1.0]
        acc = acc @ A
    return acc


def bench_fk(n: int, repeats: int) -> list[dict]:
    import pytorch_kinematics as pk
    import torch

    from torchpromp.robots import WAM7_JOINT_LIMITS, wam7, wam7_link_points, wam7_urdf
    from torchpromp.robots.kinematics import Kinematics

    lim = torch.tensor(WAM7_JOINT_LIMITS, dtype=torch.float64)
    gen = torch.Generator().manual_seed(0)
    q64 = lim[:, 0] + torch.rand(n, 7, generator=gen, dtype=torch.float64) * (lim[:, 1] - lim[:, 0])
    ref = dh_flange(q64.numpy())
    pts = wam7_link_points()
    rows = []
    for dtype in (torch.float64, torch.float32):
        q = q64.to(dtype)
        kin = Kinematics(wam7(dtype=dtype))
        chain = pk.build_serial_chain_from_urdf(wam7_urdf(), "wam_flange").to(dtype=dtype)
        traj = q.reshape(n // 100, 100, 7)

        def tp_fn(kin=kin, q=q):
            return kin.jacobian(q, return_pose=True)

        def pk_fn(chain=chain, q=q):
            return chain.jacobian(q, ret_eef_pose=True)

        def pts_fn(kin=kin, q=q):
            return kin.point_jacobians(q, pts)

        def traj_fn(kin=kin, traj=traj):
            return kin.jacobian(traj, return_pose=True)

        for fn in (tp_fn, pk_fn, pts_fn, traj_fn):  # warm-up
            fn()
        _, pose_tp = tp_fn()
        _, pose_pk = pk_fn()
        err_tp = float(abs(pose_tp.double().numpy() - ref).max())
        err_pk = float(abs(pose_pk.double().numpy() - ref).max())
        t_tp, t_pk = _timeit(tp_fn, repeats), _timeit(pk_fn, repeats)
        t_pts, t_traj = _timeit(pts_fn, repeats), _timeit(traj_fn, repeats)
        name = str(dtype).replace("torch.", "")
        pk_med = statistics.median(t_pk)
        for label, ts, err in (
            ("pytorch-kinematics jacobian(ret_eef_pose)", t_pk, err_pk),
            ("tp Kinematics.jacobian(return_pose)", t_tp, err_tp),
            (f"tp jacobian on ({n // 100}, 100, 7) trajectories", t_traj, None),
            (f"tp point_jacobians, {len(pts)} link points", t_pts, None),
        ):
            rows.append({"dtype": name, "what": label, "n": n,
                         "median_ms": 1e3 * statistics.median(ts), "best_ms": 1e3 * min(ts),
                         "ratio_to_pk": statistics.median(ts) / pk_med,
                         "max_pose_err_vs_dh": err})
    return rows


def pk_point_jacobians(chain, q, pts):
    """The peer: pytorch-kinematics' poses of every frame, then ``z_j x (p - o_j)``
    (``torch.cross``) for the joints ``j`` that move each point's frame."""
    import torch

    n_frames = chain._num_frames
    names = [chain.idx_to_frame[i] for i in range(n_frames)]
    dof = {int(chain.joint_indices[f]): f for f in range(n_frames)
           if int(chain.joint_indices[f]) >= 0}
    dof_frame = [dof[j] for j in range(len(dof))]
    fidx = [names.index(n) for n in pts.links]
    moves = torch.tensor([[fj in {int(a) for a in chain.parents_indices[f]} for fj in dof_frame]
                          for f in fidx], dtype=q.dtype)  # (P, n)
    tf = chain.forward_kinematics_tensor(q)  # (F, N, 4, 4)
    tp_ = tf[fidx]  # (P, N, 4, 4)
    pos = torch.einsum("pnab,pb->pna", tp_[..., :3, :3], pts.offsets.to(q)) + tp_[..., :3, 3]
    tj = tf[dof_frame]  # (n, N, 4, 4)
    z = torch.einsum("jnab,jb->jna", tj[..., :3, :3], chain.axes)
    o = tj[..., :3, 3]
    lin = torch.cross(z.unsqueeze(0).expand(len(fidx), -1, -1, -1),
                      pos.unsqueeze(1) - o.unsqueeze(0), dim=-1)  # (P, n, N, 3)
    lin = lin * moves[:, :, None, None]
    return pos.movedim(0, 1), lin.permute(2, 0, 3, 1)  # (N, P, 3), (N, P, 3, n)


def bench_points(repeats: int, calls: int) -> list[dict]:
    import torch

    from torchpromp.robots import WAM7_JOINT_LIMITS, wam7, wam7_link_points
    from torchpromp.robots.kinematics import LinkPoints

    kin = wam7()
    every = wam7_link_points()
    active = LinkPoints(every.links[2:11], every.offsets[2:11])  # a typical active set
    lim = torch.tensor(WAM7_JOINT_LIMITS, dtype=torch.float64)
    gen = torch.Generator().manual_seed(1)
    rows = []
    for n, pts in ((420, active), (2512, every)):
        q = lim[:, 0] + torch.rand(n, 7, generator=gen, dtype=torch.float64) \
            * (lim[:, 1] - lim[:, 0])
        ours, peer = kin.point_jacobians(q, pts), pk_point_jacobians(kin.chain, q, pts)
        err = max(float((a - b).abs().max()) for a, b in zip(ours, peer, strict=True))

        def many(fn):
            return lambda: [fn() for _ in range(calls)]
        t_ours = _timeit(many(lambda q=q, pts=pts: kin.point_jacobians(q, pts)), repeats)
        t_peer = _timeit(many(lambda q=q, pts=pts: pk_point_jacobians(kin.chain, q, pts)),
                         repeats)
        rows.append({"configurations": n, "points": len(pts),
                     "ours_us": 1e6 * min(t_ours) / calls, "peer_us": 1e6 * min(t_peer) / calls,
                     "speedup": min(t_peer) / min(t_ours), "max_abs_diff": err})
    return rows


def bench_avoid(repeats: int, n_samples: int) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import fig5_wam

    sc = fig5_wam.build_scenario(n_samples=n_samples)
    cold = _timeit(lambda: fig5_wam.avoid_joint_space(sc), 1)[0]
    out = {"cold_ms": 1e3 * cold, "repeats": repeats, "target_ms": 200.0}
    for tol in (1e-2, 1e-3):
        res = fig5_wam.avoid_joint_space(sc, tol=tol)
        warm = _timeit(lambda tol=tol: fig5_wam.avoid_joint_space(sc, tol=tol), repeats)
        out[f"tol={tol:g}"] = {
            "status": res.status_names()[0], "feasible": bool(res.feasible),
            "scp_iterations": int(res.iterations), "objective": float(res.objective),
            "median_ms": 1e3 * statistics.median(warm), "min_ms": 1e3 * min(warm),
            "max_ms": 1e3 * max(warm)}
    paper = _timeit(lambda: fig5_wam.avoid_paper_2d(sc), repeats)
    out["paper_2d_median_ms"] = 1e3 * statistics.median(paper)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="small smoke run")
    parser.add_argument("--smoke", action="store_true", help="a few seconds (CI)")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--threads", type=int, default=1,
                        help="torch and Clarabel (rayon) threads; 0 leaves the defaults")
    args = parser.parse_args(argv)
    if args.threads > 0:  # before the first solve creates Clarabel's thread pool
        os.environ.setdefault("RAYON_NUM_THREADS", str(args.threads))
    import torch

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    n = 100 if args.smoke else 10_000 if args.quick else 100_000
    repeats = 1 if args.smoke else 3 if args.quick else 7
    fk = bench_fk(n, repeats)
    pts = bench_points(repeats, 2 if args.smoke else 20)
    av = bench_avoid(1 if args.smoke else 3 if args.quick else 15,
                     5 if args.smoke else 100 if args.quick else 500)

    print(f"torch {torch.__version__}, {torch.get_num_threads()} torch thread(s), "
          f"RAYON_NUM_THREADS={os.environ.get('RAYON_NUM_THREADS', 'default')}")
    print(f"\nFK + Jacobian of the flange, {n} random WAM configurations (one call)")
    print(f"{'dtype':8} {'what':52} {'median ms':>10} {'best ms':>9} {'/ pk':>6} "
          f"{'max |pose - DH|':>16}")
    for r in fk:
        err = "" if r["max_pose_err_vs_dh"] is None else f"{r['max_pose_err_vs_dh']:.2e}"
        print(f"{r['dtype']:8} {r['what']:52} {r['median_ms']:10.1f} {r['best_ms']:9.1f} "
              f"{r['ratio_to_pk']:6.2f} {err:>16}")
    print("\nLink points, positions + Jacobians (N, P, 3, 7), float64: Kinematics vs "
          "pytorch-kinematics FK + torch.cross (best per call)")
    print(f"{'N x P':>10} {'ours us':>9} {'peer us':>9} {'speed-up':>9} {'max |diff|':>11}")
    for r in pts:
        print(f"{str(r['configurations']) + ' x ' + str(r['points']):>10} {r['ours_us']:9.0f} "
              f"{r['peer_us']:9.0f} {r['speedup']:8.1f}x {r['max_abs_diff']:11.1e}")
    print(f"\nTask-space avoidance, Fig. 5 scenario: joint-space 7-DoF ProMP, 13 link points, "
          f"40 steps, joint limits ({av['repeats']} warm runs; target < "
          f"{av['target_ms']:.0f} ms median)")
    print(f"{'first call (solvers set up), tol=0.01':44} {av['cold_ms']:9.1f} ms")
    for key in ("tol=0.01", "tol=0.001"):
        r = av[key]
        print(f"{'warm, SCP ' + key + ', median [min, max]':44} {r['median_ms']:9.1f} ms "
              f"[{r['min_ms']:.1f}, {r['max_ms']:.1f}]  {r['status']}, "
              f"{r['scp_iterations']} SCP iterations, ||w - mu||^2 = {r['objective']:.5f}")
    print(f"{'2-D task-space ProMP, paper mode (Eq. 18)':44} "
          f"{av['paper_2d_median_ms']:9.1f} ms median")
    if args.json is not None:
        args.json.write_text(json.dumps({"fk": fk, "points": pts, "avoid": av,
                                         "threads": args.threads, "torch": torch.__version__},
                                        indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
