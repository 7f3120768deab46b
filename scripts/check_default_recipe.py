"""Check the default recipe's physical properties on a generated run.

    python scripts/check_default_recipe.py [--n 40] [--seed 11] [--out DIR] [--json FILE]

Runs ``torchpromp generate`` on ``datasets/wam_reach.toml`` and prints the four
properties the default job must have: the solved fraction (>= 98 %), every solved
trajectory's whole arm clear of every bottle at every frame (recomputed here from the
recorded joints by forward kinematics and the cylinders' exact distance), the flange
within 1 cm of the plane at every frame, and the LeRobot states equal to the MCAP's
joint states. The JSON also has the largest joint speed (frame to frame) of the solved
trajectories.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=40)
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--smoke", action="store_true", help="a few seconds (CI)")
    args = p.parse_args()
    if args.smoke:
        args.n = 2
    torch.set_num_threads(1)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from torchpromp.io import read_recording
    from torchpromp.jobs.generate import DEFAULT_RECIPE, generate
    from torchpromp.jobs.model import build_model
    from torchpromp.jobs.recipe import load_recipe
    from torchpromp.robots.clearance import obstacle_distance

    out = args.out or Path(tempfile.mkdtemp()) / "run"
    summary = generate(DEFAULT_RECIPE, out, n=args.n, seed=args.seed, overwrite=True,
                       progress=False)
    recipe = load_recipe(DEFAULT_RECIPE)
    model = build_model(recipe)
    o, h = recipe.obstacles, recipe.task_space.height
    rec = read_recording(out / "trajectories.mcap")
    solved = [r for r in rec.trajectories if r.info["feasible"]]
    margins, plane, target, speed = [], [], [], []
    for r in solved:
        speed.append(float(r.q.diff(dim=0).abs().max()) * recipe.fps)  # rad/s
        target.append(float((r.context["plane_path"][-1] - r.context["targets"][-1]).norm()))
        pts = model.kin.points(r.q, model.arm_points)  # (T, P, 3)
        obs3 = torch.cat([r.obstacles, torch.full_like(r.obstacles[:, :1], h)], -1)
        d = obstacle_distance(pts, obs3, r.obstacle_radii, o.shape, o.bottom, o.top)
        margins.append(float((d - model.arm_radii[:, None] - o.clearance).min()))
        plane.append(float((model.kin.flange_position(r.q)[:, 2] - h).abs().max()))
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("torchpromp/generated", root=out / "lerobot")
    table = ds.hf_dataset.with_format("numpy")
    ep = np.asarray(table["episode_index"])
    state = np.stack(table["observation.state"])
    equal = all(np.array_equal(state[ep == e][:, :7], r.q.numpy().astype(np.float32))
                for e, r in enumerate(solved))
    res = {
        "n": len(rec), "solved": len(solved), "solved_fraction": len(solved) / len(rec),
        "status": summary["status"],
        "min_whole_arm_margin_m": min(margins) if margins else None,
        "max_flange_plane_error_m": max(plane) if plane else None,
        "max_end_point_error_m": max(target) if target else None,
        "max_joint_speed_rad_s": max(speed) if speed else None,  # frame to frame
        "lerobot_states_equal_mcap": bool(equal) and ds.meta.total_episodes == len(solved),
        "seconds_total": summary["seconds"]["total"],
    }
    checks = [("solved >= 98 %", res["solved_fraction"] >= 0.98),
              ("whole arm clear", margins != [] and min(margins) >= -1e-6),
              ("flange within 1 cm of the plane", plane != [] and max(plane) <= 0.01),
              ("LeRobot states == MCAP joints", res["lerobot_states_equal_mcap"])]
    print(f"{'property':36s} {'holds':>6s}")
    for name, ok in checks:
        print(f"{name:36s} {ok!s:>6}")
    print(json.dumps(res, indent=1))
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
