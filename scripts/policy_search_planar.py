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
    python scripts/policy_search_planar.py --smoke --out /tmp/ps   # a few seconds (CI)

Each run is plain REPS and REPS with a covariance floor (``--cov-floor 0 0.25``): the
learning curve reports the sampled episodes' reward and, separately, the mean policy's
on fixed held-out contexts, its clearance rate and the covariance trace, so that a
reward rise from the covariance shrinking is told apart from the mean's own gain.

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

import torchpromp as tp
from torchpromp.control import FeedbackController
from torchpromp.jobs.model import build_model, sample_targets
from torchpromp.jobs.recipe import load_recipe
from torchpromp.policy_search import ContextualREPS, set_covariance

F64 = torch.float64
ROOT = Path(__file__).resolve().parents[1]


def build(recipe):
    """The recipe's prior and contextual model, as the generator builds them."""
    model = build_model(recipe)
    return model.prior, model.ctx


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


def start_policy(ctx0, explore):
    """The search's starting policy: the model with its (PSD) covariance at xi = 1 scaled
    by ``explore`` (pinned directions stay pinned; the recipe's Sigma^0 = 0.2 I is sized
    for avoidance within one standard deviation, far more than exploration needs)."""
    model = copy.deepcopy(ctx0)
    xi = torch.ones(model.n_points, dtype=F64)
    with torch.no_grad():
        cov = model(model.prior.mean_trajectory(model.explore_t)[None], xi).cov[0]
    set_covariance(model, explore * cov, xi)
    return model


def run_seed(recipe, ctx0, task, seed, iters, n_episodes, epsilon, explore, cov_floor, y_eval):
    """One policy search; per iteration the sampled episodes' mean reward and clearance
    rate, and the mean policy's (no exploration) on the fixed contexts ``y_eval``."""
    model = start_policy(ctx0, explore)
    xi = torch.ones(model.n_points, dtype=F64)
    reps = ContextualREPS(model, epsilon=epsilon, xi=xi, cov_floor=cov_floor)
    trace0 = float(model.cov_of(xi).detach().trace())
    gen = torch.Generator().manual_seed(seed)
    eval_gen = torch.Generator().manual_seed(10_000 + seed)
    curve = {k: [] for k in ("sampled", "sampled_clear", "mean", "mean_clear", "cov_trace")}
    for _ in range(iters + 1):  # the last pass only evaluates the final policy
        mean = evaluate(task, reps.mean(y_eval), eval_gen)
        curve["mean"].append(mean["reward"])
        curve["mean_clear"].append(mean["clear_frac"])
        curve["cov_trace"].append(float(model.cov_of(xi).detach().trace()) / trace0)
        if len(curve["mean"]) > iters:
            break
        y = sample_targets(recipe, n_episodes, prior=ctx0.prior, generator=gen)
        w = reps.sample(y, gen)
        out = task.reward(*task.execute(w, gen))
        reps.update(y, w, out["reward"])
        curve["sampled"].append(float(out["reward"].mean()))
        curve["sampled_clear"].append(float((out["margin"] >= 0).to(F64).mean()))
    return model, curve


def evaluate(task, w, gen):
    out = task.reward(*task.execute(w, gen))
    return {k: float(v.mean()) for k, v in out.items()} | {
        "clear_frac": float((out["margin"] >= 0).to(F64).mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipe", default=str(ROOT / "datasets" / "planar_2dof.toml"))
    ap.add_argument("--out", default="runs/policy_search")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--iters", type=int, default=40)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--epsilon", type=float, default=0.5)
    ap.add_argument("--explore", type=float, default=0.02,
                    help="initial exploration: this times the model's covariance")
    ap.add_argument("--cov-floor", type=float, nargs="+", default=[0.0, 0.25],
                    help="ContextualREPS(cov_floor=...) variants to run (0: plain REPS)")
    ap.add_argument("--exec-var", type=float, default=1e-6)
    ap.add_argument("--n-test", type=int, default=50)
    ap.add_argument("--rollouts", type=int, default=10_000,
                    help="controller rollouts of the prior for controller_rollouts.png")
    ap.add_argument("--quick", action="store_true", help="2 seeds, 8 iterations")
    ap.add_argument("--smoke", action="store_true",
                    help="a few seconds: 1 seed, 2 iterations of 20 episodes, 3 test contexts")
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.iters, args.n_test = 2, 8, 10
    if args.smoke:
        args.seeds, args.iters, args.episodes, args.n_test, args.rollouts = 1, 2, 20, 3, 200
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    recipe = load_recipe(args.recipe)
    prior, ctx0 = build(recipe)
    task = Task(recipe, prior, args.exec_var)
    # held-out contexts: the learning curve's mean-policy evaluation and the final table
    y = sample_targets(recipe, args.n_test, prior=prior, generator=torch.Generator(
        ).manual_seed(12345))

    variants, search_s = {}, {}
    for floor in args.cov_floor:
        t0 = time.perf_counter()
        runs = [run_seed(recipe, ctx0, task, seed, args.iters, args.episodes, args.epsilon,
                         args.explore, floor, y) for seed in range(args.seeds)]
        search_s[floor] = time.perf_counter() - t0
        variants[floor] = ([m for m, _ in runs],
                           {k: torch.tensor([c[k] for _, c in runs], dtype=F64)
                            for k in runs[0][1]})

    gen = torch.Generator().manual_seed(54321)
    rows = {"initial model (mean)": evaluate(task, ctx0(y).mean.detach(), gen)}
    for floor, (models, _) in variants.items():
        finals = [evaluate(task, m.mean_of(y).detach(), gen) for m in models]
        rows[f"REPS floor {floor:g} (mean)"] = {k: sum(f[k] for f in finals) / len(finals)
                                                for k in finals[0]}
    t1 = time.perf_counter()
    variants[args.cov_floor[0]][0][0].mean_of(y).detach()
    policy_ms = 1e3 * (time.perf_counter() - t1) / args.n_test
    o = recipe.obstacles
    t_grid = recipe.times(F64)[::max(1, (recipe.n_frames - 1) // 40)]
    t2 = time.perf_counter()
    res = [tp.avoid(ctx0(y[i:i + 1]), task.obstacle[None], 1.02 * task.clearance,
                    metric=o.metric, mahalanobis=o.mahalanobis, mode="trajectory", t=t_grid,
                    metric_norm=o.metric_norm)
           for i in range(args.n_test)]
    avoid_ms = 1e3 * (time.perf_counter() - t2) / args.n_test
    w_avoid = torch.cat([r.weights for r in res])
    ok = ~w_avoid.isnan().any(-1)
    if ok.any():
        rows["avoidance per context"] = evaluate(task, w_avoid[ok], gen)
        rows["avoidance per context"]["feasible_frac"] = float(ok.to(F64).mean())

    print(f"contextual REPS, {args.seeds} seeds x {args.iters} iterations x {args.episodes} "
          f"episodes, epsilon {args.epsilon}, explore {args.explore:g} x the model's "
          "covariance")
    marks = list(range(0, args.iters + 1, max(1, args.iters // 8)))
    for floor, (_, c) in variants.items():
        print(f"\ncov_floor {floor:g} ({search_s[floor]:.1f} s); mean over seeds")
        print("iteration          " + "  ".join(f"{i:>7d}" for i in marks))
        for key, name in (("sampled", "sampled R"), ("mean", "mean-policy R"),
                          ("mean_clear", "mean clear %"), ("cov_trace", "cov trace / t0")):
            scale = 100.0 if key == "mean_clear" else 1.0
            vals = c[key].mean(0)
            print(f"{name:18s} " + "  ".join(
                f"{scale * float(vals[i]):7.3f}" if i < vals.numel() else "      -"
                for i in marks))
    print(f"\n{args.n_test} held-out contexts   reward  margin  clear%  effort  goal_miss")
    for name, r in rows.items():
        print(f"{name:24s} {r['reward']:7.3f} {r['margin']:7.3f} {100 * r['clear_frac']:6.1f} "
              f"{r['effort']:7.2f} {r['goal_miss']:9.4f}")
    feasible = 100 * float(ok.to(F64).mean())
    print(f"per context: policy {policy_ms:.3f} ms, avoidance {avoid_ms:.1f} ms "
          f"(feasible {feasible:.0f} %)")

    result = {"args": vars(args), "search_seconds": {str(k): v for k, v in search_s.items()},
              "curves": {str(f): {k: v.tolist() for k, v in c.items()}
                         for f, (_, c) in variants.items()},
              "held_out": rows, "policy_ms_per_context": policy_ms,
              "avoid_ms_per_context": avoid_ms, "avoid_feasible_frac": feasible / 100}
    for path in [out / "policy_search.json"] + ([Path(args.json)] if args.json else []):
        path.write_text(json.dumps(result, indent=2))
    plot(out, variants, task, start_policy(ctx0, args.explore), y[:8], gen)
    plot_controller(out, prior, 1.0 / recipe.fps, args.rollouts)


def plot_controller(out, prior, dt, n):
    """``n`` controller rollouts of the recipe's prior over its +-2 std band."""
    import matplotlib.pyplot as plt

    ctl = FeedbackController(prior, dt)
    x = ctl.rollout(n, torch.Generator().manual_seed(0)).states
    t = ctl.t
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for j, (ax, name) in enumerate(zip(axes, ("position x", "velocity x"), strict=True)):
        i = 0 if j == 0 else 2
        m, sd = ctl.mean[:, i], ctl.cov[:, i, i].sqrt()
        ax.fill_between(t, m - 2 * sd, m + 2 * sd, color="C0", alpha=0.25,
                        label="ProMP +-2 std")
        ax.plot(t, m, color="C0", lw=2, label="ProMP mean")
        ax.plot(t, x[:30, :, i].T, color="k", lw=0.4, alpha=0.5)
        ax.plot(t, x[..., i].mean(0), "C1--", label=f"rollout mean ({n})")
        ax.plot(t, x[..., i].mean(0) + 2 * x[..., i].std(0), "C1:", label="rollout +-2 std")
        ax.plot(t, x[..., i].mean(0) - 2 * x[..., i].std(0), "C1:")
        ax.set(xlabel="t", title=name)
    axes[0].legend(fontsize=8)
    fig.suptitle("ProMP feedback controller on a double integrator (dt = "
                 f"{dt:g}): 30 of {n} rollouts over the ProMP band")
    fig.tight_layout()
    fig.savefig(out / "controller_rollouts.png", dpi=120)
    print(f"wrote {out / 'controller_rollouts.png'}")


def plot(out, variants, task, ctx0, y, gen):
    """Learning curves (sampled and mean-policy reward, clearance rate, covariance) of
    every variant, and the policies before and after (the first variant's first seed)."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(16, 9))
    for j, (floor, (_, c)) in enumerate(variants.items()):
        colour = f"C{j}"
        for ax, keys, title in (
                (axes[0, 0], ("sampled", "mean"), "reward: sampled (--) and mean policy (-)"),
                (axes[0, 1], ("sampled_clear", "mean_clear"), "fraction clearing the obstacle"),
                (axes[0, 2], ("cov_trace",), "policy covariance trace / initial")):
            for key in keys:
                v = c[key]
                it = torch.arange(v.shape[1])
                style = "--" if key.startswith("sampled") else "-"
                ax.plot(it, v.mean(0), style, color=colour,
                        label=f"cov_floor {floor:g}" if key == keys[-1] else None)
                ax.fill_between(it, v.amin(0), v.amax(0), color=colour, alpha=0.15)
            ax.set(xlabel="iteration", title=title)
        axes[0, 2].set_yscale("log")
    axes[0, 0].legend()
    t = torch.linspace(0, 1, 101, dtype=F64)
    models = [(axes[1, 0], ctx0, "before (demonstration-free model)")] + [
        (axes[1, 1 + j], ms[0], f"after REPS, cov_floor {floor:g}")
        for j, (floor, (ms, _)) in enumerate(list(variants.items())[:2])]
    for ax, mdl, title in models:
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
    fig.suptitle("planar recipe, contextual REPS: curves over seeds (band: min-max); below, "
                 "mean trajectories (thick) and controller rollouts of policy samples (thin), "
                 "x: context via-point, grey: clearance D around the obstacle", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "policy_search.png", dpi=110)
    print(f"wrote {out / 'policy_search.png'}")


if __name__ == "__main__":
    main()
