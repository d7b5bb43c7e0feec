"""Refinement of the returned policy over a distribution of initial states after the policy iteration (beyond
the paper; both modes), by one of two methods (``refine.method``):

- ``trajectories`` (``refine_by_trajectories``, the experiments'): an actor fitted to the open-loop optima from
  many starts through the learner's model (sadp/trajectories.py), in a box tightened where the actor's closed
  loop fails its J_c check; see that function.
- ``closed_loop`` (``refine_policy``), described here:

A controller is a law for every state, so the refinement minimises the expected cost over many initial states,
each relative to the cost of SADP's own policy from it, through the learner's model, and keeps the learner's
constraint by a penalty:

    min_theta  mean_{x_0 in S} J_theta(x_0) / J_SADP(x_0)  +  penalty * sum_x relu(J_c(x) - bound(x))^2,
    J(x_0) = sum_{t < T} gamma^t U(x_t, u(x_t), 0)   (eq. (3), discounted as eq. (2)),

x_{t+1} = f(x_t, u_t, 0), f the learner's model: eq. (67) model-based, the ensemble learned from D_M model-free
(the analytic model is never called there). S: the constraint states (the states the initial policy keeps,
by the learner's own model or J_c), every second one shrunk towards the origin (``start_states``), or a user's
own list. The relative form weighs a small state as much as a large one, so the gain near the origin is held
where the utility's gradient vanishes. x in the penalty runs over the constraint states and as many buffer
states inside the box (so that the states only SADP's policy keeps, as the kernel's corners, are held too), J_c(x)
the robust safe cost of eq. (64) by N_c-step rollouts through the same f (the max over the adversaries),
bound(x) = max(tolerance, J_c of the returned policy): no state may end worse than the policy iteration left it.
Model-free, J_c is not the J_c network: that is fitted to the closed loop of the policy iteration's last policy
and does not follow a refined one; the rollouts through the learned model follow any policy exactly as the model
does. Optionally on a wider actor distilled from SADP's first (``refine.hidden``). A penalty leaves the few
active states a hair above their bound (the run reports how many and by how much); ``sadp-mf verify`` checks
the result on the plant.

The objective is deterministic, so L-BFGS (strong-Wolfe line search) is the optimiser. Its history is
kept while the penalised states are re-chosen every ``refine.reselect`` iterations and restarted when a round
makes no progress (the history of the earlier states then misleads it). The rollouts run in ``refine.dtype``
(float32 by default) through the learned ensemble's mean folded into one wide net (nets.EnsembleMean); the
report's figures are the learner's own rollout model's (the one its policy iteration used: eq. (67), or the
ensemble's mean in the ensemble's precision), with float64 states.
"""

from __future__ import annotations

import copy
import math
import time
from typing import TYPE_CHECKING

import numpy as np
import torch
from tqdm import tqdm

from sadp_mf.config import ConstraintConfig, NetworksConfig, ProblemConfig, RefineConfig
from sadp_mf.errors import DivergenceError
from sadp_mf.nets import Actor
from sadp_mf.sadp.adversary import adversaries
from sadp_mf.sadp.rollout import model_safe_cost, rollout_model
from sadp_mf.sadp.trajectories import optimal_trajectories

if TYPE_CHECKING:  # annotations only: refine takes the learner, never builds one
    from sadp_mf.sadp.algorithm import SADP


def new_actor(like: Actor, hidden: list[int], activation: str, gen: torch.Generator, odd: bool | None = None) -> Actor:
    """A freshly initialised actor with ``like``'s input scale, input bound and dtype and the given hidden widths
    (odd by construction with ``odd``; None: as ``like``), its weights drawn from ``gen`` (the global RNG untouched)."""
    dtype = next(like.parameters()).dtype
    with torch.random.fork_rng():
        torch.manual_seed(int(torch.randint(2**31 - 1, (1,), generator=gen)))
        return Actor(like.scale, like.bound, hidden, activation, odd=like.odd if odd is None else odd).to(dtype)


def _adam_fit(
    actor: Actor, states: torch.Tensor, targets: torch.Tensor, steps: int, gen: torch.Generator, lr: float, anneal: bool
) -> torch.Tensor:
    """Adam on the squared difference of ``actor``'s inputs and ``targets`` (N, m) at ``states`` (N, n), one
    minibatch of 2048 per step, the step size annealed from ``lr`` to 0 (cosine) with ``anneal``; in place.
    Returns the last minibatch's loss (0 after no step)."""
    opt = torch.optim.Adam(actor.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps) if anneal else None
    loss = torch.tensor(0.0)
    for _ in range(steps):
        idx = torch.randint(states.shape[0], (min(2048, states.shape[0]),), generator=gen)
        loss = ((actor(states[idx]) - targets[idx]) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if schedule is not None:
            schedule.step()
    return loss.detach()


def fit_actor(
    actor: Actor, states: torch.Tensor, targets: torch.Tensor, steps: int, gen: torch.Generator, lr: float = 3e-3
) -> float:
    """Fit ``actor`` to the inputs ``targets`` (N, m) at ``states`` (N, n) by Adam on the squared difference,
    minibatches of 2048, the step size annealed from ``lr`` to 0 (cosine) over ``steps``; in place. Returns the rms
    error over all N (rad)."""
    dtype = next(actor.parameters()).dtype
    states, targets = states.to(dtype), targets.to(dtype)
    _adam_fit(actor, states, targets, steps, gen, lr, anneal=True)
    with torch.no_grad():
        return float(((actor(states) - targets) ** 2).mean().sqrt())


def distil(
    actor: Actor,
    hidden: list[int],
    activation: str,
    states: torch.Tensor,
    steps: int,
    gen: torch.Generator,
    *,
    odd: bool | None = None,
) -> tuple[Actor, float]:
    """A new actor with the given hidden widths (odd by construction with ``odd``; None: as ``actor``) fitted to
    ``actor`` on ``states`` (N, n) by Adam on the squared difference of their actions, in the actor's dtype.
    Returns (actor, rms of the last minibatch, rad)."""
    dtype = next(actor.parameters()).dtype
    states = states.to(dtype)
    new = new_actor(actor, hidden, activation, gen, odd)
    with torch.no_grad():
        target = actor(states)
    return new, float(_adam_fit(new, states, target, steps, gen, 3e-3, anneal=False).sqrt())


def discounted_costs(actor: Actor, model, utility, x0: torch.Tensor, w_dim: int, horizon: int, gamma: float):
    """sum_{t < T} gamma^t U(x_t, u(x_t), 0) from each start x0 (B, n) through ``model`` f(x, u, w) with w = 0,
    T = ``horizon`` (eq. (3), discounted as eq. (2)), in x0's dtype; differentiable in the actor. (B,)."""
    calm = torch.zeros(x0.shape[0], w_dim, dtype=x0.dtype)
    x, xs, us = x0, [], []
    with actor.offset_once():
        for _ in range(horizon):
            u = actor(x)
            xs.append(x)
            us.append(u)
            x = model(x, u, calm)  # eq. (67), or the learned model
    U = utility(torch.cat(xs), torch.cat(us), calm.repeat(horizon, 1))  # eq. (3) at x_0 .. x_{T-1}, in one call
    return gamma ** torch.arange(horizon, dtype=x0.dtype) @ U.reshape(horizon, -1)  # eq. (2), discounted


def start_states(learner: SADP, n: int, gen: torch.Generator, states_file: str | None = None) -> torch.Tensor:
    """The refinement's initial states, (n', n): a user's own list (``states_file``, a .npy of (N, n)), or n of the
    constraint states (the states the initial policy keeps by the learner's own model or J_c: learner-viable),
    every second one shrunk towards the origin by a log-uniform factor in [0.01, 1] (the objective is relative,
    so these hold the policy's gain near the origin as firmly as its braking at the edge)."""
    dtype = learner.cstates.dtype
    if states_file is not None:
        return torch.as_tensor(np.load(states_file, allow_pickle=False), dtype=dtype)
    pool = learner.cstates
    x = pool[torch.randperm(pool.shape[0], generator=gen)[:n]].clone()
    shrink = torch.exp(torch.rand(x.shape[0] // 2, 1, generator=gen, dtype=dtype) * math.log(0.01))
    x[1::2] = x[1::2] * shrink[: x[1::2].shape[0]]
    return x


def refine_policy(
    learner: SADP,
    settings: RefineConfig,
    *,
    constraint: ConstraintConfig,
    problem: ProblemConfig,
    networks: NetworksConfig,
    gen: torch.Generator,
    progress: bool = False,
) -> tuple[Actor, dict]:
    """Refine ``learner.actor`` (the returned policy) as the module docstring says (``refine.method: closed_loop``).

    Args:
        learner: the trained learner: its actor (n -> m, rad), rollout model, disturbance player and bound,
            constraint states (N_c, n) and buffer states inside the box.
        settings: the refinement (``refine``): steps, starts, horizon, penalty, dtype, hidden, ...
        constraint: ``constraint``: the adversary and N_c of the J_c rollouts, and tolerance, temperature and
            gamma_c where ``settings`` leaves them None.
        problem: ``problem``: gamma of the discounted cost and x0 (n,) of the report.
        networks: ``networks``: actor_activation and actor_odd of the actor distilled with ``settings.hidden``.
        gen: every random number of the refinement (the global RNG untouched).
        progress: a progress bar of the loss evaluations.

    Returns:
        The refined actor (a new module in the learner's dtype; the learner's is untouched) and a report: the mean
        over the starts of the model cost relative to SADP's, before and after, the constraint states penalised and
        those left above their bound (by the learner's own model, in its dtype; h units), seconds.
    """
    r, c, p = settings, constraint, problem
    t0 = time.perf_counter()
    model_name = learner.source.name
    tolerance = c.tolerance if r.tolerance is None else r.tolerance
    tau = c.temperature if r.temperature is None else r.temperature
    gamma_c = c.gamma_c if r.gamma_c is None else r.gamma_c
    dtype, own_dtype = getattr(torch, r.dtype), next(learner.actor.parameters()).dtype
    # the refinement's copies, in refine.dtype: the model (the ensemble's mean as one wide net), the adversaries
    model = rollout_model(learner.dynamics, dtype)
    disturbance, w_bound = copy.deepcopy(learner.disturbance).to(dtype), learner.w_bound.to(dtype)
    w_dim = w_bound.numel()
    sadp_actor = copy.deepcopy(learner.actor).to(dtype)
    actor, distil_rms = sadp_actor, None
    if r.hidden is not None:
        hidden, act = list(r.hidden), networks.actor_activation
        actor, distil_rms = distil(
            sadp_actor, hidden, act, learner.inside_states, r.distil_steps, gen, odd=networks.actor_odd
        )
    else:
        actor = copy.deepcopy(sadp_actor)
    starts_own = start_states(learner, r.starts, gen, r.states_file)
    starts = starts_own.to(dtype)
    # the constraint states: the policy iteration's, which the initial policy keeps, and as many buffer states
    # inside the box, so that the states only SADP's policy keeps (the kernel's corners) are held too
    inside = learner.inside_states
    extra = inside[torch.randperm(inside.shape[0], generator=gen)[: learner.cstates.shape[0]]]
    cstates_own = torch.cat([learner.cstates, extra.to(learner.cstates.dtype)])
    cstates = cstates_own.to(dtype)

    def safe_cost(x: torch.Tensor, actor: Actor) -> torch.Tensor:
        """eq. (64) through the refinement's model, differentiable in the actor, for the box tightened to the
        refinement's tolerance (constraint.py: J_c <= tolerance then keeps h <= tolerance)."""
        advs = adversaries(c.adversary, actor, disturbance, w_bound)
        return model_safe_cost(x, actor, model, advs, learner.box, n_c=c.n_c, gamma_c=gamma_c, tau=tau, level=tolerance)

    def costs(actor: Actor) -> torch.Tensor:
        return discounted_costs(actor, model, learner.utility, starts, w_dim, r.horizon, p.gamma)

    with torch.no_grad():
        bound = torch.clamp(safe_cost(cstates, sadp_actor), min=tolerance)
        reference = costs(sadp_actor).clamp(min=1e-12)  # SADP's cost from each start: the objective is relative
    start_actor = copy.deepcopy(actor).to(own_dtype)  # for the report: the start, in the learner's model
    near = torch.zeros(0, dtype=torch.long)

    def loss_fn() -> torch.Tensor:
        excess = safe_cost(cstates[near], actor) - bound[near] if near.numel() else torch.zeros(0, dtype=dtype)
        # the expected cost over the starts, each relative to SADP's from it, and the constraint's penalty
        return (costs(actor) / reference).mean() + r.penalty * (torch.relu(excess) ** 2).sum()

    rounds, candidates = 0, torch.arange(cstates.shape[0])

    def choose_near() -> torch.Tensor:
        """The constraint states near their bound (the others add no gradient while they stay below it), chosen
        among the candidates: every state each fifth round, else those found within 4 * active of their bound
        then (J_c over all of them was a fifth of the refinement's time)."""
        nonlocal rounds, candidates
        full, rounds = rounds % 5 == 0, rounds + 1
        with torch.no_grad():
            if full:  # every state: keep_best, always called just before with this actor, computed their gaps
                candidates = torch.arange(cstates.shape[0])
                gap = best["excess"]
            else:
                gap = safe_cost(cstates[candidates], actor) - bound[candidates]
            if full:
                keep = gap > -4 * r.active
                candidates, gap = candidates[keep], gap[keep]
            return candidates[gap > -r.active]

    evals, bar = 0, tqdm(total=r.steps, desc="refine", unit="eval", disable=not progress)
    best: dict = {"loss": math.inf, "params": None, "evaluation": 0, "excess": None}

    def keep_best() -> None:
        """The whole objective (every constraint state penalised) of the current actor, kept if the best so far:
        the refinement returns its best actor, not its last (a round may end worse than it began)."""
        with torch.no_grad():
            excess = best["excess"] = safe_cost(cstates, actor) - bound  # choose_near's next full round reads it
            whole = float((costs(actor) / reference).mean() + r.penalty * (torch.relu(excess) ** 2).sum())
        if whole < best["loss"]:
            best.update(loss=whole, params=[q.detach().clone() for q in actor.parameters()], evaluation=evals)

    def closure() -> torch.Tensor:
        nonlocal evals
        loss = loss_fn()
        evals += 1
        bar.update()
        if not torch.isfinite(loss):
            raise DivergenceError(
                f"refinement evaluation {evals}: loss {float(loss)} (try refine.dtype: float64 or a smaller "
                "refine.penalty)"
            )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        return loss

    stopped = None  # a non-finite loss after a finite best: the refinement stops there and returns its best
    try:
        keep_best()

        # L-BFGS with a strong-Wolfe line search, its curvature history kept across the re-choices (Adam, tried,
        # moves every weight at once and lifts held states above their bound: the smoke refinement returned its start)
        def lbfgs() -> torch.optim.LBFGS:
            return torch.optim.LBFGS(
                actor.parameters(),
                lr=1.0,
                max_iter=max(2, r.reselect),
                history_size=r.history,
                line_search_fn="strong_wolfe",
            )

        opt, fresh = lbfgs(), True
        first = next(actor.parameters())
        while evals < r.steps:
            near = choose_near()
            opt.param_groups[0]["max_eval"] = r.steps - evals
            start = float(opt.step(closure).detach())
            keep_best()
            # progress: the loss at the start of the round's last iteration below the round's start (a
            # round has at least two iterations, so a round that gained only in its last is judged stalled)
            if opt.state[first].get("prev_loss", start) < start - 1e-12:
                fresh = False
            elif fresh:  # no progress from a fresh history: nothing left to gain
                break
            else:  # no progress: the history of the earlier penalised states misleads it; restart it
                opt, fresh = lbfgs(), True
        keep_best()
    except DivergenceError as e:
        if best["params"] is None:  # not one finite evaluation: nothing to return
            raise
        stopped = str(e)
    finally:
        bar.close()
    with torch.no_grad():  # the best actor by the whole objective
        for q, b in zip(actor.parameters(), best["params"], strict=True):
            q.copy_(b)
    refined = actor.to(own_dtype)
    refined.bound.copy_(learner.u_bound)  # the bound exact again after the refine.dtype round trip
    own_model = learner.source.model  # the learner's rollout model, as its J_c (_model_safe_cost) uses it
    with torch.no_grad():  # the report, by the learner's own rollout model in its own dtype
        x0 = torch.tensor([p.x0], dtype=own_dtype)

        def own_costs(a: Actor, x: torch.Tensor) -> torch.Tensor:
            return discounted_costs(a, own_model, learner.utility, x, w_dim, r.horizon, p.gamma)

        own_jc = learner._model_safe_cost(cstates_own, learner.actor, level=tolerance, tau=tau, gamma_c=gamma_c)
        own_bound = torch.clamp(own_jc, min=tolerance)
        excess = learner._model_safe_cost(cstates_own, refined, level=tolerance, tau=tau, gamma_c=gamma_c) - own_bound
        ref = own_costs(learner.actor, starts_own).clamp(min=1e-12)  # as the objective's reference
        before, after = own_costs(start_actor, starts_own) / ref, own_costs(refined, starts_own) / ref
        x0_costs = [float(own_costs(a, x0)[0]) for a in (learner.actor, refined)]
    report = {
        "steps": r.steps,
        "evaluations": evals,
        "best_evaluation": best["evaluation"],  # the evaluations done when the returned actor was the current one
        "dtype": r.dtype,
        "hidden": list(r.hidden) if r.hidden is not None else None,
        "distil_rms": distil_rms,
        "starts": int(starts.shape[0]),
        # the objective: the mean over the starts of the model cost relative to SADP's actor (1.0 = SADP's)
        "model_relative_cost_before": float(before.mean()),  # the actor refined (distilled) before its first step
        "model_relative_cost_after": float(after.mean()),
        "model_relative_cost_worst": float(after.max()),
        "model_cost_x0_sadp": x0_costs[0],  # for reference only: x0 is not the objective
        "model_cost_x0_after": x0_costs[1],
        "tolerance": tolerance,
        "temperature": tau,
        "gamma_c": gamma_c,
        "constraint": f"J_c by N_c-step rollouts through {model_name}",
        "constraint_states": int(cstates.shape[0]),
        "penalised_states_last": int(near.numel()),
        "states_above_bound": int((excess > 0).sum()),
        "max_excess": float(excess.max()) if excess.numel() else 0.0,
        "stopped": stopped,  # None, or why the refinement stopped before its steps (it returned its best)
        "seconds": time.perf_counter() - t0,
    }
    return refined, report


def refine_by_trajectories(
    learner: SADP,
    settings: RefineConfig,
    *,
    constraint: ConstraintConfig,
    problem: ProblemConfig,
    networks: NetworksConfig,
    gen: torch.Generator,
    progress: bool = False,
) -> tuple[Actor, dict]:
    """Refine ``learner.actor`` by imitation of optimal trajectories (``refine.method: trajectories``):

    1. from each start x_0^b (``start_states``, and ``refine.omega_starts`` drawn in Omega), the open-loop
       optimum through the learner's model (sadp/trajectories.py) in the box tightened to level_b = tolerance -
       margin;
    2. an actor (``refine.hidden``, or SADP's widths) fitted to the inputs u_t at the states x_t of those
       trajectories, t < T - log(0.1) / log(gamma) (the steps whose optimum the truncation at T hardly bends);
    3. the actor's own closed loop checked by J_c (eq. (64), N_c-step rollouts through the same model against the
       adversaries of constraint.adversary): at each start where it ends above max(tolerance, J_c of SADP's policy),
       level_b is lowered by ``margin`` and its trajectory solved again (warm-started; the other starts' are
       converged for their level, or at the iteration limit, and kept), then 2-3 repeat, ``rounds`` times at most.

    The policy is learned where the optimum is smooth (the interior) from the optimum itself, and the margin grows
    only where the closed loop needs it (the kernel's edge). Model-free: the learned model's rollouts only, never
    eq. (67).

    Args:
        learner: the trained learner: its actor (n -> m, rad), rollout model and J_c rollouts
            (``_model_safe_cost``), constraint states (N_c, n).
        settings: the refinement (``refine``): steps (iLQR iterations), rounds, starts, omega_starts, horizon,
            margin (h units), penalty, dtype, hidden, distil_steps.
        constraint: ``constraint``: tolerance, temperature and gamma_c where ``settings`` leaves them None.
        problem: ``problem``: gamma, omega_low / omega_high (n,) of the Omega starts and x0 (n,) of the report.
        networks: ``networks``: the actor's widths (``actor``, unless ``settings.hidden``), activation and oddness.
        gen: every random number of the refinement (the global RNG untouched).
        progress: a progress bar of the rounds.

    Returns:
        The actor in the learner's dtype and a report (per round: fit rms in rad, starts above their bound, the
        lowest level in h units, mean trajectory cost; the model costs relative to SADP's).
    """
    r, c, p = settings, constraint, problem
    t0 = time.perf_counter()
    tolerance = c.tolerance if r.tolerance is None else r.tolerance
    tau = c.temperature if r.temperature is None else r.temperature
    gamma_c = c.gamma_c if r.gamma_c is None else r.gamma_c
    dtype, own_dtype = getattr(torch, r.dtype), next(learner.actor.parameters()).dtype
    model = rollout_model(learner.dynamics, dtype)
    sadp_actor = copy.deepcopy(learner.actor).to(dtype)
    u_bound, w_dim = learner.u_bound.to(dtype), learner.w_bound.numel()
    starts_own = start_states(learner, r.starts, gen, r.states_file)
    if r.omega_starts:
        lo, hi = (torch.tensor(b, dtype=starts_own.dtype) for b in (p.omega_low, p.omega_high))
        omega = lo + (hi - lo) * torch.rand(r.omega_starts, lo.numel(), generator=gen, dtype=lo.dtype)
        starts_own = torch.cat([starts_own, omega])
    x0 = starts_own.to(dtype)
    B, T = x0.shape[0], r.horizon
    # the steps t with gamma^(T - t) < 0.1, whose optimum the truncation at T hardly bends
    keep = max(1, T - math.ceil(math.log(0.1) / math.log(p.gamma))) if p.gamma < 1 else T
    with torch.no_grad():  # the warm start: SADP's closed loop through the model
        calm, x, us = torch.zeros(B, w_dim, dtype=dtype), x0, []
        for _ in range(T):
            us.append(sadp_actor(x))
            x = model(x, us[-1], calm)
        u_init = torch.stack(us, 1)
        # no start may end worse than the policy iteration left it
        bound = learner._model_safe_cost(starts_own, learner.actor, level=tolerance, tau=tau, gamma_c=gamma_c)
        bound = bound.clamp(min=tolerance)
    hidden = list(r.hidden) if r.hidden is not None else list(networks.actor)
    actor = new_actor(sadp_actor, hidden, networks.actor_activation, gen, odd=networks.actor_odd)
    level = torch.full((B,), tolerance - r.margin, dtype=dtype)
    rounds, bar = [], tqdm(total=r.rounds, desc="refine", unit="round", disable=not progress)
    solve = torch.ones(B, dtype=torch.bool)  # the starts whose trajectory is (re-)solved this round
    n = x0.shape[1]
    # the trajectories' states, inputs (the warm starts, then the optima) and costs, start by start
    xs, us, cost = torch.empty(B, T, n, dtype=dtype), u_init, torch.empty(B, dtype=dtype)
    for k in range(r.rounds):
        i = solve.nonzero()[:, 0]
        traj = optimal_trajectories(
            model, learner.utility, learner.box, x0[i], us[i], level[i],
            gamma=p.gamma, u_bound=u_bound, w_dim=w_dim, iterations=r.steps, penalty=r.penalty,
        )  # fmt: skip
        xs[i], us[i], cost[i] = traj.x, traj.u, traj.cost  # the others' are converged for their unchanged level
        rms = fit_actor(
            actor, xs[:, :keep].reshape(-1, n), us[:, :keep].reshape(B * keep, -1), r.distil_steps, gen,
            lr=3e-3 if k == 0 else 1e-3,
        )  # fmt: skip
        with torch.no_grad():
            own = copy.deepcopy(actor).to(own_dtype)
            own.bound.copy_(learner.u_bound)
            excess = learner._model_safe_cost(starts_own, own, level=tolerance, tau=tau, gamma_c=gamma_c) - bound
        failing = excess > 0
        rounds.append(
            {"fit_rms": rms, "starts_above_bound": int(failing.sum()), "lowest_level": float(level.min()),
             "trajectory_cost": float(cost.mean()), "solved": int(i.numel()), "solver_iterations": traj.iterations,
             "seconds": time.perf_counter() - t0}
        )  # fmt: skip
        bar.update()
        if not failing.any():
            break
        solve = failing.to(level.device)
        level = torch.where(solve, level - r.margin, level)
    bar.close()
    refined = own
    with torch.no_grad():
        x0_own = torch.tensor([p.x0], dtype=own_dtype)

        def own_costs(a: Actor, x: torch.Tensor) -> torch.Tensor:
            return discounted_costs(a, learner.source.model, learner.utility, x, w_dim, T, p.gamma)

        ref = own_costs(learner.actor, starts_own).clamp(min=1e-12)
        after = own_costs(refined, starts_own) / ref
        x0_costs = [float(own_costs(a, x0_own)[0]) for a in (learner.actor, refined)]
    report = {
        "method": "trajectories",
        "steps": r.steps,
        "rounds": rounds,
        "dtype": r.dtype,
        "hidden": hidden,
        "starts": B,
        "fitted_steps": keep,
        "model_relative_cost_after": float(after.mean()),  # the mean over the starts of the cost relative to SADP's
        "model_relative_cost_worst": float(after.max()),
        "model_cost_x0_sadp": x0_costs[0],  # for reference only: x0 is not the objective
        "model_cost_x0_after": x0_costs[1],
        "tolerance": tolerance,
        "temperature": tau,
        "gamma_c": gamma_c,
        "constraint": f"J_c by N_c-step rollouts through {learner.source.name}",
        "states_above_bound": rounds[-1]["starts_above_bound"],  # of the starts, by the learner's own model
        "max_excess": float(excess.max()),
        "seconds": time.perf_counter() - t0,
    }
    return refined, report


def refine(
    learner: SADP,
    settings: RefineConfig,
    *,
    constraint: ConstraintConfig,
    problem: ProblemConfig,
    networks: NetworksConfig,
    gen: torch.Generator,
    progress: bool = False,
) -> tuple[Actor, dict]:
    """The refinement ``settings.method`` names: ``refine_policy`` (closed_loop) or ``refine_by_trajectories``
    (trajectories), with the same arguments (see those)."""
    method = refine_by_trajectories if settings.method == "trajectories" else refine_policy
    return method(
        learner, settings, constraint=constraint, problem=problem, networks=networks, gen=gen, progress=progress
    )
