"""Improve the demonstration-free planar model by contextual policy search.

Starts from the demonstration-free contextual ProMP of ``datasets/planar_2dof.toml``
(Algorithm 2 prior, Algorithm 3 closed-form fit, built as the generator builds it)
and improves, by contextual REPS (Kupcsik et al. 2013), a reward that no synthetic
model encodes. Each episode draws a context (the via-point at t = 0.25, from the
prior's marginal, as the recipe draws it), a weight vector from the policy, and
executes it: the ProMP feedback controller of ``N(w, exec_var I)`` drives a double
integrator at the recipe's rate, with its control noise. The reward, on the
executed states ``q_t`` and controls ``u_t``:

    R = 10 min(0, min_t ||q_t - o|| - D) - 1e-3 sum_t ||u_t||^2 dt - 3 ||q_T - g||

(clearance shortfall to the recipe's obstacle o = box centre, D its clearance;
control effort; distance of the end from the goal). It reports the learning curve
(mean reward per iteration, mean and spread over seeds) and, on held-out contexts,
the final policy's mean against the initial model and against re-running the
convex avoidance (``tp.avoid``, trajectory mode) per context.

    python scripts/policy_search_planar.py --out runs/policy_search
    python scripts/policy_search_planar.py --quick

It also draws 10^4 rollouts of the controller for the recipe's prior over its band
(``controller_rollouts.png``).
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from pathlib import Path

import torch
from torchpromp.recipe import load_recipe

import torchpromp as tp
from torchpromp.contextual import ContextualProMP
from torchpromp.control import FeedbackController
from torchpromp.policy_search import ContextualREPS, set_covariance

F64 = torch.float64
ROOT = Path(__file__).resolve().parents[1]


def build(recipe):
    """The recipe's prior and contextual model, as ``generate.build_model`` makes them."""
    prior = recipe.prior(F64)
    ctx = ContextualProMP.fit_synthetic(
        prior, list(recipe.explore_t), recipe.degree, recipe.n_samples, recipe.sigma_lambda,
        generator=torch.Generator().manual_seed(recipe.seed), combine=recipe.combine,
        intercept=recipe.intercept)
    return prior, ctx


class Task:
    """Execution and reward of weight vectors ``w (N, n)``."""

    def __init__(self, recipe, prior, exec_var: float):
        self.recipe, self.prior, self.dt = recipe, prior, 1.0 / recipe.fps
        o = recipe.obstacles
        self.obstacle = torch.tensor(o.centre.centre, dtype=F64)  # the box's centre
        self.clearance = o.clearance + 0.5 * (o.radius[0] + o.radius[1])
        self.goal = torch.tensor(recipe.goal.centre, dtype=F64)
        self.exec_cov = exec_var * torch.eye(prior.n_weights, dtype=F64)

    def execute(self, w: torch.Tensor, gen: torch.Generator):
        """One controller rollout per weight vector: states ``(N, T+1, 4)``, controls."""
        p = tp.ProMP(w, self.exec_cov, self.prior.basis, self.prior.duration, validate=False)
        out = FeedbackController(p, self.dt).rollout(1, gen)
        return out.states[0], out.controls[0]

    def reward(self, states: torch.Tensor, controls: torch.Tensor) -> dict[str, torch.Tensor]:
        q = states[..., :2]
        margin = (q - self.obstacle).norm(dim=-1).amin(-1) - self.clearance
        effort = controls.square().sum((-2, -1)) * self.dt
        miss = (q[..., -1, :] - self.goal).norm(dim=-1)
        total = 10.0 * margin.clamp_max(0.0) - 1e-3 * effort - 3.0 * miss
        return {"reward": total, "margin": margin, "effort": effort, "goal_miss": miss}


def run_seed(recipe, ctx0, task, seed, iters, n_episodes, epsilon, explore):
    model = copy.deepcopy(ctx0)
    xi = torch.ones(model.n_points, dtype=F64)
    # exploration: the model's covariance scaled (pinned directions stay pinned); the
    # recipe's Sigma^0 = 0.2 I is sized for avoidance within one standard deviation
    set_covariance(model, explore * model.cov_of(xi), xi)
    reps = ContextualREPS(model, epsilon=epsilon, xi=xi)
    gen = torch.Generator().manual_seed(seed)
    curve, shift = [], torch.zeros(1, 2, dtype=F64)
    for _ in range(iters):
        y = recipe.sample_targets(n_episodes, prior=ctx0.prior, generator=gen)
        w = reps.sample(y, gen)
        r = task.reward(*task.execute(w, gen))["reward"]
        step = reps.update(y, w, r)
        curve.append(step.reward)
        shift = shift + step.origin_shift
    return model, curve, float(shift.abs().max())


def evaluate(task, w, gen):
    out = task.reward(*task.execute(w, gen))
    return {k: float(v.mean()) for k, v in out.items()} | {
        "clear_frac": float((out["margin"] >= 0).to(F64).mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipe", default=str(ROOT / "datasets" / "planar_2dof.toml"))
    ap.add_argument("--out", default=str(ROOT / "runs" / "policy_search"))
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--epsilon", type=float, default=0.5)
    ap.add_argument("--explore", type=float, default=0.02,
                    help="initial exploration: this times the model's covariance")
    ap.add_argument("--exec-var", type=float, default=1e-6)
    ap.add_argument("--n-test", type=int, default=50)
    ap.add_argument("--quick", action="store_true", help="2 seeds, 8 iterations")
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.iters, args.n_test = 2, 8, 10
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    recipe = load_recipe(args.recipe)
    prior, ctx0 = build(recipe)
    task = Task(recipe, prior, args.exec_var)

    t0 = time.perf_counter()
    models, curves, shifts = [], [], []
    for seed in range(args.seeds):
        m, c, s = run_seed(recipe, ctx0, task, seed, args.iters, args.episodes, args.epsilon,
                           args.explore)
        models.append(m)
        curves.append(c)
        shifts.append(s)
    search_s = time.perf_counter() - t0
    curves_t = torch.tensor(curves, dtype=F64)  # (seeds, iters)

    # held-out contexts: the policy's mean against the initial model and per-context avoidance
    gen = torch.Generator().manual_seed(12345)
    y = recipe.sample_targets(args.n_test, prior=prior, generator=gen)
    with torch.no_grad():
        w_init = ctx0(y).mean
        w_final = models[0](y).mean
    t1 = time.perf_counter()
    w_final = models[0](y).mean.detach()
    policy_ms = 1e3 * (time.perf_counter() - t1) / args.n_test
    o = recipe.obstacles
    t_grid = recipe.times(F64)[::max(1, (recipe.n_frames - 1) // 40)]
    t2 = time.perf_counter()
    res = [tp.avoid(ctx0(y[i:i + 1]), task.obstacle[None], 1.02 * task.clearance,
                    metric=o.metric, mahalanobis=o.mahalanobis, mode="trajectory", t=t_grid)
           for i in range(args.n_test)]
    avoid_ms = 1e3 * (time.perf_counter() - t2) / args.n_test
    w_avoid = torch.cat([r.weights for r in res])
    ok = ~w_avoid.isnan().any(-1)
    rows = {"initial model": evaluate(task, w_init, gen),
            "policy search (mean)": evaluate(task, w_final, gen),
            "avoidance per context": evaluate(task, w_avoid[ok], gen)}
    rows["avoidance per context"]["feasible_frac"] = float(ok.to(F64).mean())

    print(f"contextual REPS, {args.seeds} seeds x {args.iters} iterations x {args.episodes} "
          f"episodes, epsilon {args.epsilon}: {search_s:.1f} s")
    print("iteration  " + "  ".join(f"{i:>7d}" for i in range(0, args.iters, 5)))
    print("mean R     " + "  ".join(f"{curves_t[:, i].mean():7.3f}"
                                    for i in range(0, args.iters, 5)))
    print("std  R     " + "  ".join(f"{curves_t[:, i].std():7.3f}"
                                    for i in range(0, args.iters, 5)))
    print(f"largest accumulated context-origin shift over seeds: {max(shifts):.2e}")
    print(f"\n{args.n_test} held-out contexts   reward  margin  clear%  effort  goal_miss")
    for name, r in rows.items():
        print(f"{name:24s} {r['reward']:7.3f} {r['margin']:7.3f} {100 * r['clear_frac']:6.1f} "
              f"{r['effort']:7.2f} {r['goal_miss']:9.4f}")
    print(f"per context: policy {policy_ms:.3f} ms, avoidance {avoid_ms:.1f} ms "
          f"(feasible {100 * rows['avoidance per context']['feasible_frac']:.0f} %)")

    result = {"args": vars(args), "search_seconds": search_s, "curves": curves,
              "origin_shift_max": max(shifts), "held_out": rows,
              "policy_ms_per_context": policy_ms, "avoid_ms_per_context": avoid_ms}
    for path in [out / "policy_search.json"] + ([Path(args.json)] if args.json else []):
        path.write_text(json.dumps(result, indent=2))
    start = copy.deepcopy(ctx0)  # the policy search's starting policy
    xi = torch.ones(start.n_points, dtype=F64)
    set_covariance(start, args.explore * start.cov_of(xi), xi)
    plot(out, curves_t, task, prior, start, models[0], y[:8], gen)
    plot_controller(out, prior, 1.0 / recipe.fps)


def plot_controller(out, prior, dt):
    """10^4 controller rollouts of the recipe's prior over its +-2 std band."""
    import matplotlib.pyplot as plt

    ctl = FeedbackController(prior, dt)
    x = ctl.rollout(10_000, torch.Generator().manual_seed(0)).states
    t = ctl.t
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for j, (ax, name) in enumerate(zip(axes, ("position x", "velocity x"), strict=True)):
        i = 0 if j == 0 else 2
        m, sd = ctl.mean[:, i], ctl.cov[:, i, i].sqrt()
        ax.fill_between(t, m - 2 * sd, m + 2 * sd, color="C0", alpha=0.25,
                        label="ProMP +-2 std")
        ax.plot(t, m, color="C0", lw=2, label="ProMP mean")
        ax.plot(t, x[:30, :, i].T, color="k", lw=0.4, alpha=0.5)
        ax.plot(t, x[..., i].mean(0), "C1--", label="rollout mean (10^4)")
        ax.plot(t, x[..., i].mean(0) + 2 * x[..., i].std(0), "C1:", label="rollout +-2 std")
        ax.plot(t, x[..., i].mean(0) - 2 * x[..., i].std(0), "C1:")
        ax.set(xlabel="t", title=name)
    axes[0].legend(fontsize=8)
    fig.suptitle("ProMP feedback controller on a double integrator (dt = "
                 f"{dt:g}): 30 of 10^4 rollouts over the ProMP band")
    fig.tight_layout()
    fig.savefig(out / "controller_rollouts.png", dpi=120)
    print(f"wrote {out / 'controller_rollouts.png'}")


def plot(out, curves, task, prior, ctx0, model, y, gen):
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    it = torch.arange(curves.shape[1])
    m, s = curves.mean(0), curves.std(0)
    ax = axes[0]
    for c in curves:
        ax.plot(it, c, color="0.75", lw=0.8)
    ax.plot(it, m, color="C0", lw=2, label=f"mean over {curves.shape[0]} seeds")
    ax.fill_between(it, m - s, m + s, color="C0", alpha=0.25, label="+-1 std")
    ax.set(xlabel="iteration", ylabel="mean episode reward", title="contextual REPS")
    ax.legend()
    t = torch.linspace(0, 1, 101, dtype=F64)
    for ax, mdl, title in ((axes[1], ctx0, "before (demonstration-free model)"),
                           (axes[2], model, "after policy search")):
        with torch.no_grad():
            pol = mdl(y)
            w = pol.rsample_weights((3,), generator=gen)  # (3, K, n)
            states, _ = task.execute(w.reshape(-1, w.shape[-1]), gen)
            mean = pol.mean_trajectory(t)
        for k in range(y.shape[0]):
            ax.plot(mean[k, :, 0], mean[k, :, 1], color=f"C{k}", lw=2)
            ax.plot(y[k, 0, 0], y[k, 0, 1], "x", color=f"C{k}", ms=8)
        q = states[..., :2].reshape(3, y.shape[0], -1, 2)
        for j in range(3):
            for k in range(y.shape[0]):
                ax.plot(q[j, k, :, 0], q[j, k, :, 1], color=f"C{k}", lw=0.6, alpha=0.6)
        circ = plt.Circle(task.obstacle.tolist(), task.clearance, color="k", alpha=0.15)
        ax.add_patch(circ)
        ax.plot(*task.obstacle.tolist(), "k*", ms=10)
        ax.plot(*task.goal.tolist(), "ks", ms=6)
        ax.set(title=title, xlabel="x", ylabel="y", aspect="equal")
    fig.suptitle("planar recipe: mean trajectories (thick) and controller rollouts of policy "
                 "samples (thin); x: context via-point, grey: clearance D around the obstacle")
    fig.tight_layout()
    fig.savefig(out / "policy_search.png", dpi=120)
    print(f"wrote {out / 'policy_search.png'}")


if __name__ == "__main__":
    main()
