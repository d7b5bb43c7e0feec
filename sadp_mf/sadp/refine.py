"""Refinement of the returned policy from x0 after the policy iteration (beyond the paper; both modes).

The policy iteration improves the actor on the critic over a distribution of states; its fixed point stays above
the cost from x0 that its own constraint set admits (README, "Where the gap is not"). The refinement minimises
that cost itself, through the learner's model, and keeps the learner's constraint by a penalty:

    min_theta  sum_{t < T} gamma^t U(x_t, u_theta(x_t), 0)  +  penalty * sum_x relu(J_c(x) - bound(x))^2

x_{t+1} = f(x_t, u_t, 0) from problem.x0 (eq. (3), discounted as eq. (2)), f the learner's model: eq. (67)
model-based, the ensemble learned from D_M model-free (the analytic model is never called there); x over the
constraint states, J_c(x) the robust safe cost of eq. (64) by N_c-step rollouts through the same f (the max over
the adversaries), bound(x) = max(tolerance, J_c of the returned policy): no state may end worse than the policy
iteration left it. Model-free, J_c is not the J_c network: that is fitted to the closed loop of the policy
iteration's last policy and does not follow a refined one (a prototype that refitted it along the refinement
chased its refit noise, README); the rollouts through the learned model follow any policy exactly as the model
does. Optionally on a wider actor distilled from SADP's first (``refine.hidden``): SADP's 2-16-1 actor cannot
bend its path at the box's edge and keep its brake next to it (README). A penalty leaves the few active states
a hair above their bound (the run reports how many and by how much); ``sadp-mf verify`` checks the result on
the plant.
"""

from __future__ import annotations

import copy
import time

import torch
from tqdm import tqdm

from sadp_mf.config import Config
from sadp_mf.errors import DivergenceError
from sadp_mf.nets import Actor


def distil(
    actor: Actor, hidden: list[int], activation: str, states: torch.Tensor, steps: int, gen: torch.Generator
) -> tuple[Actor, float]:
    """A new actor with the given hidden widths fitted to ``actor`` on ``states`` (N, n) by Adam on the squared
    difference of their actions. Returns (actor, rms of the last minibatch, rad)."""
    dtype = next(actor.parameters()).dtype
    with torch.random.fork_rng():  # initial weights from the run's generator, global RNG untouched
        torch.manual_seed(int(torch.randint(2**31 - 1, (1,), generator=gen)))
        new = Actor(actor.scale, actor.bound, hidden, activation).to(dtype)
    opt = torch.optim.Adam(new.parameters(), lr=3e-3)
    with torch.no_grad():
        target = actor(states)
    loss = torch.tensor(0.0)
    for _ in range(steps):
        idx = torch.randint(states.shape[0], (min(2048, states.shape[0]),), generator=gen)
        loss = ((new(states[idx]) - target[idx]) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return new, float(loss.detach().sqrt())


def refine_from_x0(learner, cfg: Config, gen: torch.Generator, progress: bool = False) -> tuple[Actor, dict]:
    """Refine ``learner.actor`` (the returned policy) as the module docstring says; returns the refined actor (a new
    module; the learner's is untouched) and a report: model cost from x0 before and after, the constraint states
    penalised and those left above their bound, seconds."""
    r = cfg.refine
    t0 = time.perf_counter()
    model_name = "eq. (67)" if cfg.mode == "model_based" else "the learned model"
    actor, distil_rms = learner.actor, None
    if r.hidden is not None:
        hidden, act = list(r.hidden), cfg.networks.actor_activation
        actor, distil_rms = distil(actor, hidden, act, learner.inside_states, r.distil_steps, gen)
    else:
        actor = copy.deepcopy(actor)
    dtype = next(actor.parameters()).dtype
    x0 = torch.tensor([cfg.problem.x0], dtype=dtype)
    calm = torch.zeros(1, learner.w_bound.numel(), dtype=dtype)
    discount = cfg.problem.gamma ** torch.arange(r.horizon, dtype=dtype)
    cstates = learner.cstates
    tolerance = cfg.constraint.tolerance if r.tolerance is None else r.tolerance

    def safe_cost(x: torch.Tensor, actor: Actor) -> torch.Tensor:
        """eq. (64) through the learner's model, differentiable in the actor, for the box tightened to the
        refinement's tolerance (constraint.py: J_c <= tolerance then keeps h <= tolerance)."""
        return learner._model_safe_cost(x, actor, level=tolerance)

    with torch.no_grad():
        bound = torch.clamp(safe_cost(cstates, learner.actor), min=tolerance)

    def cost_from_x0(actor: Actor) -> torch.Tensor:
        x, xs, us = x0, [], []
        with actor.offset_once():
            for _ in range(r.horizon):
                u = actor(x)
                xs.append(x)
                us.append(u)
                x = learner.dynamics(x, u, calm)  # eq. (67), or the learned model
        U = learner.utility(torch.cat(xs), torch.cat(us), calm)  # eq. (3) at x_0 .. x_{T-1}, in one call
        return U @ discount  # eq. (2), discounted

    with torch.no_grad():
        sadp_cost, before = float(cost_from_x0(learner.actor)), float(cost_from_x0(actor))
    opt = torch.optim.Adam(actor.parameters(), lr=r.lr)
    near = torch.zeros(0, dtype=torch.long)
    model_params = [p for p in learner.dynamics.parameters() if p.requires_grad]  # the learned model's, if any
    for p in model_params:  # the gradient is the actor's only: none is computed for the (fixed) model
        p.requires_grad_(False)
    try:
        for k in tqdm(range(r.steps), desc="refine", unit="step", disable=not progress):
            if k % 50 == 0:  # the states near their bound, re-chosen
                with torch.no_grad():
                    near = torch.nonzero(safe_cost(cstates, actor) > bound - r.active).squeeze(-1)
            excess = safe_cost(cstates[near], actor) - bound[near] if near.numel() else torch.zeros(0)
            loss = cost_from_x0(actor) + r.penalty * (torch.relu(excess) ** 2).sum()
            if not torch.isfinite(loss):
                raise DivergenceError(f"refinement step {k + 1}: loss {float(loss)} (try a smaller refine.lr)")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    finally:
        for p in model_params:
            p.requires_grad_(True)
    with torch.no_grad():
        after = float(cost_from_x0(actor))
        excess = safe_cost(cstates, actor) - bound
    report = {
        "steps": r.steps,
        "hidden": list(r.hidden) if r.hidden is not None else None,
        "distil_rms": distil_rms,
        "model_cost_sadp": sadp_cost,  # SADP's actor
        "model_cost_before": before,  # the actor refined (distilled, with hidden) before its first step
        "model_cost_after": after,
        "tolerance": tolerance,
        "constraint": f"J_c by N_c-step rollouts through {model_name}",
        "constraint_states": int(cstates.shape[0]),
        "penalised_states_last": int(near.numel()),
        "states_above_bound": int((excess > 0).sum()),
        "max_excess": float(excess.max()) if excess.numel() else 0.0,
        "seconds": time.perf_counter() - t0,
    }
    return actor, report
