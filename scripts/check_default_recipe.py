"""Check the default recipe's data the way a robot-learning user checks it.

    python scripts/check_default_recipe.py [--n 40] [--seeds 11] [--json FILE]
    python scripts/check_default_recipe.py --n 250 --seeds 21 22 23 24   # 1,000 reaches
    python scripts/check_default_recipe.py --smoke

Runs ``torchpromp generate`` on ``datasets/wam_reach.toml`` once per seed and prints,
recomputed here from what was recorded (the MCAP's joints, obstacles and context, the
LeRobot table) and not from the job's own summary, whether each property holds:

- the solved fraction (>= 99.5 %);
- the least gap between two bottles' surfaces (>= the recipe's ``min_gap``);
- the start: the flange at t = 0 within 1 mm of the recipe's start, and one joint
  posture at t = 0 per elbow branch;
- rest at both ends: ``|qdot|`` at the first and the last frame <= 0.01 rad/s;
- joint speed and acceleration of every solved trajectory within the WAM's limits
  (``robots.WAM7_VELOCITY_LIMITS``, ``WAM7_ACCELERATION_LIMITS``), as the largest ratio;
- the branch counts (the recorded ``branch`` context), and every solved trajectory's
  whole arm clear of every bottle at every frame (forward kinematics and the
  cylinders' exact distance), the flange in the plane (1 mm) with the tool vertical;
- the LeRobot states equal to the MCAP's joints.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import tempfile
from pathlib import Path

import numpy as np
import torch


def check_run(out: Path, recipe, model) -> dict:
    """The properties of one generated run in ``out``, recomputed from its files."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from torchpromp.io import read_recording
    from torchpromp.robots import WAM7_ACCELERATION_LIMITS, WAM7_VELOCITY_LIMITS
    from torchpromp.robots.clearance import obstacle_distance

    o, h = recipe.obstacles, recipe.task_space.height
    start = torch.tensor([*recipe.start.centre, h], dtype=torch.float64)
    vmax = torch.tensor(WAM7_VELOCITY_LIMITS, dtype=torch.float64)
    amax = torch.tensor(WAM7_ACCELERATION_LIMITS, dtype=torch.float64)
    rec = read_recording(out / "trajectories.mcap")
    solved = [r for r in rec.trajectories if r.info["feasible"]]
    gaps, start_err, ends, speed, accel, margins, plane, tilt = ([] for _ in range(8))
    postures = collections.defaultdict(list)
    for r in rec.trajectories:
        c, rad = r.obstacles[:, :2], r.obstacle_radii
        d = (c[:, None] - c[None]).norm(dim=-1) - rad[:, None] - rad[None]
        gaps.append(float(d[~torch.eye(len(rad), dtype=torch.bool)].min()))
    for r in solved:
        pose = model.kin.flange_pose(r.q)  # (T, 4, 4)
        start_err.append(float((pose[0, :3, 3] - start).norm()))
        postures[int(r.context["branch"])].append(r.q[0])
        ends.append(float(r.qd[[0, -1]].abs().max()))
        qdd = torch.gradient(r.qd, spacing=1.0 / recipe.fps, dim=0, edge_order=2)[0]
        speed.append(float((r.qd.abs() / vmax).max()))
        accel.append(float((qdd.abs() / amax).max()))
        pts = model.kin.points(r.q, model.arm_points)  # (T, P, 3)
        obs3 = torch.cat([r.obstacles, torch.full_like(r.obstacles[:, :1], h)], -1)
        dist = obstacle_distance(pts, obs3, r.obstacle_radii, o.shape, o.bottom, o.top)
        margins.append(float((dist - model.arm_radii[:, None] - o.clearance).min()))
        plane.append(float((pose[:, :3, 3] - torch.cat([r.context["plane_path"], torch.full(
            (len(r.t), 1), h, dtype=torch.float64)], -1)).norm(dim=-1).max()))
        tilt.append(float(torch.acos((-pose[:, 2, 2]).clamp(-1, 1)).max()))
    spread = max((float((torch.stack(v) - v[0]).abs().max()) for v in postures.values()),
                 default=0.0)
    ds = LeRobotDataset("torchpromp/generated", root=out / "lerobot")
    table = ds.hf_dataset.with_format("numpy")
    ep = np.asarray(table["episode_index"])
    state = np.stack(table["observation.state"])
    equal = ds.meta.total_episodes == len(solved) and all(
        np.array_equal(state[ep == e][:, :7], r.q.numpy().astype(np.float32))
        for e, r in enumerate(solved))
    return {
        "n": len(rec), "solved": len(solved),
        "status": dict(collections.Counter(r.status for r in rec.trajectories)),
        "least_obstacle_gap_m": min(gaps), "max_start_error_m": max(start_err, default=0.0),
        "start_posture_spread_rad": spread, "max_end_joint_speed_rad_s": max(ends, default=0.0),
        "max_speed_over_limit": max(speed, default=0.0),
        "max_acceleration_over_limit": max(accel, default=0.0),
        "branches": {str(b): len(v) for b, v in sorted(postures.items())},
        "min_whole_arm_margin_m": min(margins, default=0.0),
        "max_flange_path_error_m": max(plane, default=0.0),
        "max_tool_tilt_rad": max(tilt, default=0.0), "lerobot_states_equal_mcap": bool(equal),
    }


def combine(runs: list[dict]) -> dict:
    """The worst of every property over several runs, counts added."""
    worst_min = ("least_obstacle_gap_m", "min_whole_arm_margin_m")
    out = {"n": sum(r["n"] for r in runs), "solved": sum(r["solved"] for r in runs)}
    for key in runs[0]:
        if key in ("n", "solved"):
            continue
        vals = [r[key] for r in runs]
        if key in ("status", "branches"):
            out[key] = dict(sum((collections.Counter(v) for v in vals), collections.Counter()))
        elif key == "lerobot_states_equal_mcap":
            out[key] = all(vals)
        else:
            out[key] = min(vals) if key in worst_min else max(vals)
    out["solved_fraction"] = out["solved"] / out["n"]
    return out


def verdicts(res: dict, recipe) -> list[tuple[str, str, bool]]:
    return [
        ("solved >= 99.5 %", f"{100 * res['solved_fraction']:.2f} %",
         res["solved_fraction"] >= 0.995),
        ("least gap between bottles", f"{100 * res['least_obstacle_gap_m']:.2f} cm",
         res["least_obstacle_gap_m"] >= recipe.obstacles.min_gap - 1e-12),
        ("start within 1 mm", f"{res['max_start_error_m']:.1e} m",
         res["max_start_error_m"] <= 1e-3),
        ("one start posture per branch", f"{res['start_posture_spread_rad']:.1e} rad",
         res["start_posture_spread_rad"] <= 1e-9),
        ("|qdot| at both ends <= 0.01 rad/s", f"{res['max_end_joint_speed_rad_s']:.1e}",
         res["max_end_joint_speed_rad_s"] <= 0.01),
        ("joint speed within the limits", f"{res['max_speed_over_limit']:.2f} x limit",
         res["max_speed_over_limit"] <= 1),
        ("joint acceleration within the limits",
         f"{res['max_acceleration_over_limit']:.2f} x limit",
         res["max_acceleration_over_limit"] <= 1),
        ("branch counts (0 = q_home's side)", json.dumps(res["branches"]), True),
        ("whole arm clear", f"{100 * res['min_whole_arm_margin_m']:.2f} cm",
         res["min_whole_arm_margin_m"] >= -1e-6),
        ("flange on the plane path, tool vertical",
         f"{res['max_flange_path_error_m']:.1e} m, {res['max_tool_tilt_rad']:.1e} rad",
         res["max_flange_path_error_m"] <= 1e-3 and res["max_tool_tilt_rad"] <= 1e-3),
        ("LeRobot states == MCAP joints", str(res["lerobot_states_equal_mcap"]),
         res["lerobot_states_equal_mcap"]),
    ]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=40, help="trajectories per seed")
    p.add_argument("--seeds", type=int, nargs="+", default=[11])
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--smoke", action="store_true", help="4 trajectories, one seed")
    args = p.parse_args()
    if args.smoke:
        args.n, args.seeds = 4, [11]
    torch.set_num_threads(1)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from torchpromp.jobs.generate import DEFAULT_RECIPE, generate
    from torchpromp.jobs.model import build_model
    from torchpromp.jobs.recipe import load_recipe

    recipe = load_recipe(DEFAULT_RECIPE)
    model = build_model(recipe)
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            out = Path(tmp) / f"seed{seed}"
            generate(DEFAULT_RECIPE, out, n=args.n, seed=seed, overwrite=True, progress=False,
                     plots=False)
            runs.append(check_run(out, recipe, model))
    res = combine(runs)
    print(f"default recipe, {res['n']} trajectories over seeds {args.seeds}")
    print(f"{'property':42s} {'measured':>28s} {'holds':>6s}")
    for name, value, ok in verdicts(res, recipe):
        print(f"{name:42s} {value:>28s} {ok!s:>6}")
    print(f"statuses: {json.dumps(res['status'])}")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
