"""Is the 3 % target out of reach of SADP's constraint set, or of its policy iteration? A diagnostic.

From a finished run, keep its constraint states, their J_c (the learner's own: rollouts through eq. (67) in the
model-based mode, the J_c network in the model-free one) and tolerance, and minimise the cost from x0 directly:

    min_theta  sum_{t < T} gamma^t U(x_t, u_theta(x_t), 0)  +  penalty * sum_x max(0, J_c(x) - tolerance)^2

by Adam, the trajectory rolled out through the learner's model (eq. (67) or the learned ensemble), starting from the
run's actor (or, with --hidden, from a wider actor distilled onto it). The result is evaluated in closed loop on
the MuJoCo plant. If this reaches the target while the run does not, the constraint formulation admits the policy
and the limit is the policy iteration (its objective over the state distribution, the critic, the trust region),
not the constraint set. The penalty leaves a few constraint states slightly above the tolerance (printed).

    python benchmarks/direct_optimum.py runs/final_model_based [--hidden 64,64] [--steps 1000] [--path-only]
        [--last] [--save DIR]

With --save DIR the result is written as a run directory (the run's config.yaml and disturbance, the new
policy.safetensors), so that ``sadp-mf verify DIR`` checks its robust safety on the plant.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np
import torch

from sadp_mf.baselines.mpc import reference_optimum
from sadp_mf.config import DisturbanceSpec
from sadp_mf.data.buffer import load_h5
from sadp_mf.data.disturbance import make_process
from sadp_mf.evaluate import closed_loop, metrics
from sadp_mf.plants.auv import make_plant
from sadp_mf.policy import DISTURBANCE_FILE, POLICY_FILE, save_module
from sadp_mf.run import make_dynamics
from sadp_mf.sadp.algorithm import DTYPE, SADP
from sadp_mf.sadp.checkpoint import load_checkpoint
from sadp_mf.sadp.refine import distil
from sadp_mf.verify import load_run_config


def load_learner(run: Path, select: bool = True):
    """The run's learner from its checkpoint; with select, holding the iterate the run returned (training.select)
    instead of the last one."""
    cfg = load_run_config(run)
    data, _ = load_h5(Path(cfg.data.buffer) if cfg.data.buffer else run / "buffer.h5")
    dynamics, _ = make_dynamics(cfg, data, torch.Generator().manual_seed(cfg.seed + 1), fit=False)
    if dynamics is None:
        raise SystemExit(f"{run}: monte_carlo targets have no model to roll the objective through")
    learner = SADP(cfg, data, dynamics=dynamics)
    learner.load_state_dict(load_checkpoint(run))
    if select:
        learner.select_policy()
    return cfg, learner


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--hidden", default=None, help="widths of a wider actor distilled from the run's, e.g. 64,64")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--penalty", type=float, default=1e4)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--horizon", type=int, default=150, help="steps of the model rollout from x0 (gamma^150 ~ 5e-4)")
    ap.add_argument(
        "--path-only",
        action="store_true",
        help="penalise h(x_t) > 0 along the nominal trajectory from x0 instead of J_c at the constraint states: "
        "what the actor can reach on the nominal problem alone, without robustness",
    )
    ap.add_argument(
        "--active",
        type=float,
        default=None,
        help="penalise only the constraint states within this of the tolerance, re-chosen every 50 steps "
        "(the others add no gradient while they stay below it): cheaper",
    )
    ap.add_argument(
        "--last", action="store_true", help="start from the run's last iterate instead of the one it returned"
    )
    ap.add_argument("--save", type=Path, default=None, help="write the result as a run directory for verify")
    args = ap.parse_args()
    if args.save is not None and args.save.exists() and (not args.save.is_dir() or any(args.save.iterdir())):
        raise SystemExit(f"direct_optimum.py: --save {args.save}: exists and is not an empty directory")
    if args.active is not None and args.path_only:
        raise SystemExit("direct_optimum.py: --active applies to the constraint states, not to --path-only")

    cfg, s = load_learner(args.run, select=not args.last)
    actor = s.actor
    if args.hidden:
        hidden = [int(h) for h in args.hidden.split(",")]
        gen = torch.Generator().manual_seed(0)
        actor, rms = distil(actor, hidden, cfg.networks.actor_activation, s.inside_states, 3000, gen)
        print(f"distilled onto {args.hidden}: rms {rms:.4f} rad")
    x0 = torch.tensor([cfg.problem.x0], dtype=DTYPE)
    w0 = torch.zeros(1, 1, dtype=DTYPE)
    tol = cfg.constraint.tolerance

    def cost_from_x0() -> tuple[torch.Tensor, torch.Tensor]:
        """The discounted cost from x0 through the model and h(x_1..x_T) along the way."""
        x, total, hs = x0, torch.zeros((), dtype=DTYPE), []
        for t in range(args.horizon):
            u = actor(x)
            total = total + cfg.problem.gamma**t * s.utility(x, u, w0).sum()  # eq. (3), discounted
            x = s.dynamics(x, u, w0)
            hs.append(s.box.h(x))
        return total, torch.cat(hs)

    opt = torch.optim.Adam(actor.parameters(), lr=args.lr)
    for k in range(args.steps + 1):
        f, h_path = cost_from_x0()
        if args.path_only:  # the nominal path in the box, h <= 0 (eq. 12), nothing else
            jc, tol = h_path, 0.0
        else:
            if args.active is not None and k % 50 == 0:  # the states near their bound, re-chosen
                with torch.no_grad():
                    near = s.cstates[s.safe_cost_now(s.cstates, actor) > tol - args.active]
            jc = s.safe_cost_now(near if args.active is not None else s.cstates, actor)  # the learner's J_c
        loss = f + args.penalty * (torch.relu(jc - tol) ** 2).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if k % 200 == 0:
            above = int((jc > tol).sum())
            what = "h on the path" if args.path_only else "J_c - tol"
            where = "path steps" if args.path_only else "constraint states"
            print(
                f"step {k:5d}: model cost from x0 {f.item():.4f}, max {what} {jc.max().item() - tol:+.4f}, "
                f"{where} above {above} of {jc.shape[0]}",
                flush=True,
            )

    plant = make_plant(cfg)
    policy = lambda x: actor(torch.as_tensor(x, dtype=DTYPE)).detach().numpy()  # noqa: E731
    traj = closed_loop(
        plant,
        policy,
        np.array([cfg.problem.x0]),
        cfg.eval_steps,
        problem=cfg.problem,
        disturbance=make_process(DisturbanceSpec(kind="none"), None),
        rng=np.random.default_rng(0),
    )
    m = metrics(traj, cfg.problem)
    opt_cost = reference_optimum(cfg)["discounted_cost"]
    gap = 100 * (m["closed_loop_discounted"] / opt_cost - 1)
    print(
        f"on the MuJoCo plant from x0: discounted cost {m['closed_loop_discounted']:.4f} ({gap:+.1f} % of the "
        f"optimum {opt_cost:.4f}), violations {m['violations']}, max abs psi {m['max_abs_psi']:.4f}"
    )
    if args.save is not None:
        args.save.mkdir(parents=True, exist_ok=True)
        for name in ("config.yaml", DISTURBANCE_FILE):
            shutil.copyfile(args.run / name, args.save / name)
        save_module(actor, args.save / POLICY_FILE, "actor")
        print(f"wrote {args.save}: sadp-mf verify {args.save} checks it")


if __name__ == "__main__":
    main()
