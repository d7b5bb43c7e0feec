"""Algorithm 1 (SADP): the policy-iteration loop over PEV, the J_c fit and the constrained PIM.

The two modes share this loop; they differ only in where targets and constraint gradients come from:
  * model_based: rollouts and the gradient of J_c through the analytic model eq. (67);
  * model_free:  rollouts through the learned dynamics model (``targets: learned_dynamics``) or on the MuJoCo
    plant (``targets: monte_carlo``); the PIM constraint uses the learned J_c network only.
The objective gradient comes from the action-dependent critic in both modes.

``SADP.step`` is one PI iteration, a call per step: ``_evaluate_by_rollouts`` / ``_evaluate_on_episodes`` (steps
2-5), ``_constraint_bounds`` (the bounds of eq. (12), sadp/constraint_set.py), ``_improve_policy`` (step 6, u),
``update_disturbance`` (step 6, w, eq. (61)), ``_bookkeeping`` (step 7). sadp/selection.py chooses the iterate
the run returns.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import time
from collections.abc import Callable
from typing import NamedTuple

import torch
from tensordict import TensorDict
from torch import nn

from sadp_mf.config import Config, ConstraintConfig, NetworksConfig
from sadp_mf.data.buffer import make_replay_buffer
from sadp_mf.errors import DivergenceError
from sadp_mf.nets import Actor, ConstraintCost, Critic, Disturbance, flat_params
from sadp_mf.plants.base import Plant
from sadp_mf.problem import make_box, make_utility
from sadp_mf.sadp.adversary import adversaries
from sadp_mf.sadp.constraint_fit import ConstraintFit, ConstraintFitWorker
from sadp_mf.sadp.constraint_set import BoundRule, PoolSpec, admit, bounds, draw_pool, fit_picks, robust
from sadp_mf.sadp.continuation import Continuation
from sadp_mf.sadp.improvement import (
    Pieces,
    PIMLog,
    TrustRegion,
    gradient_step,
    improve_by_lagrangian,
    improve_policy,
    update_disturbance,
)
from sadp_mf.sadp.initial import fit_initial_actor, initial_gain
from sadp_mf.sadp.pev import PEVResult, evaluate_policy, minibatches
from sadp_mf.sadp.returns import MonteCarloReturns
from sadp_mf.sadp.rollout import PlantSource, make_source, mc_horizon, model_safe_cost, rollout_model, rollout_targets
from sadp_mf.sadp.selection import Selection, predicted_cost, predicted_costs, screen_max_h, state_score

DTYPE = torch.float64


class Evaluation(NamedTuple):
    """What steps 2-5 give the PIM: PEV's result, the J_c fit's mean absolute error and max target (nan where
    J_c is not fitted), and the PIM's states, (N, n)."""

    pev: PEVResult
    jc_mae: float
    jc_max: float
    states: torch.Tensor


def constraint_cost_net(
    c: ConstraintConfig, net: NetworksConfig, scale: torch.Tensor, box, head: str | None = None
) -> ConstraintCost:
    """The J_c network of the config (networks.constraint*, constraint.n_c, gamma_c, temperature, tolerance), in
    networks.constraint_dtype; `head` overrides networks.constraint_head. scale: (n + m + k,) of (x, u, w)."""
    return ConstraintCost(
        scale,
        net.constraint,
        "tanh",
        net.constraint_features,
        head=net.constraint_head if head is None else head,
        box=box,
        horizon=c.n_c,
        gamma_c=c.gamma_c,
        temperature=c.temperature,
        level=c.tolerance,
    ).to(getattr(torch, net.constraint_dtype))


class SADP:
    """The learner: networks, optimisers, the data source, and one method per step of Algorithm 1.

    Args:
        cfg: the experiment.
        data: D_M (TensorDict of the buffer's keys).
        dynamics: the torch model of the rollouts (eq. (67) in the model-based mode, the learned ensemble in the
            model-free mode with learned_dynamics); None with monte_carlo targets.
        plant: the MuJoCo plant, only for monte_carlo targets.
    """

    def __init__(self, cfg: Config, data: TensorDict, *, dynamics: nn.Module | None = None, plant: Plant | None = None):
        self.cfg = cfg
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.box = make_box(cfg.problem)
        self.utility = make_utility(cfg.problem)
        net = cfg.networks
        x_scale = torch.tensor(
            [max(abs(lo), abs(hi)) for lo, hi in zip(cfg.problem.omega_low, cfg.problem.omega_high, strict=True)]
        )
        self.u_bound = torch.tensor(cfg.problem.input_bound, dtype=DTYPE)
        self.w_bound = torch.tensor([cfg.problem.omega_max], dtype=DTYPE)
        in_scale = torch.cat([x_scale, self.u_bound, self.w_bound])
        with torch.random.fork_rng():  # network initialisation from the seed; every later draw uses self.gen
            torch.manual_seed(cfg.seed)
            self.actor = Actor(x_scale, self.u_bound, net.actor, net.actor_activation, odd=net.actor_odd).to(DTYPE)
            self.disturbance = Disturbance(x_scale, self.w_bound, net.disturbance, "tanh").to(DTYPE)
            self.critic = Critic(in_scale, net.critic, net.critic_activation, net.critic_features).to(DTYPE)
            self.jc_net = constraint_cost_net(cfg.constraint, cfg.networks, in_scale, self.box)
            with torch.no_grad():  # start the disturbance player near w = 0
                self.disturbance.net[-1].weight.mul_(0.01)
                self.disturbance.net[-1].bias.zero_()
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.pev.lr, fused=True)
        self.jc_opt = torch.optim.Adam(self.jc_net.parameters(), lr=cfg.constraint.lr, fused=True)
        self.dist_opt = torch.optim.Adam(self.disturbance.parameters(), lr=cfg.pim.disturbance_lr, fused=True)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.pim.actor_lr, fused=True)  # ADHDP, lagrangian

        self.source = make_source(cfg.mode, cfg.training.targets, dynamics, plant)  # the mode, read here only
        self.monte_carlo_targets = isinstance(self.source, PlantSource)
        self.returns: MonteCarloReturns | None = None  # the Monte-Carlo-return mode's episodes and fits
        if self.monte_carlo_targets:  # closed loops from x0 and constraint states (selection, screen) on the plant
            self.returns = MonteCarloReturns(
                cfg.returns,
                plant,
                make_utility(cfg.problem),
                self.box,
                constraint=cfg.constraint,
                pev=cfg.pev,
                problem=cfg.problem,
                u_bound=self.u_bound,
                w_bound=self.w_bound,
                gen=self.gen,
            )
        self.dynamics = dynamics
        self.n_p = cfg.pev.n_p if cfg.pev.n_p is not None else mc_horizon(cfg.problem.gamma, cfg.pev.mc_tolerance)
        self.mc_returns = cfg.pev.n_p is None

        x = data["x"].to(DTYPE)
        keep = self.box.h(x) <= 0.25  # states far outside the box carry no information for this problem
        self.data = data[keep]
        self.rb = make_replay_buffer(self.data, batch_size=cfg.training.batch, generator=self.gen)
        inside = self.data["x"][self.box.h(self.data["x"]) <= 0]
        self.monitor = inside[torch.randperm(inside.shape[0], generator=self.gen)[:1024]].to(DTYPE)
        self.inside_states = inside.to(DTYPE)
        self.iteration = 0
        self.v_prev = math.inf
        self.infeasible_run = 0
        self.log: list[dict] = []
        self.selection = Selection(self.actor, self.disturbance, by_cost=cfg.training.select != "last")
        self.bound_rule = BoundRule.from_config(cfg.constraint)  # each constraint state's bound (constraint_set)
        self.active_margin: torch.Tensor | None = None  # J_c - bound per constraint state at the last PIM
        self.constrained = cfg.pim.method != "gradient"  # the PIM of problem (47); else ADHDP's gradient step
        self.trust_region = TrustRegion.from_config(cfg.pim)
        self.lagrangian = cfg.pim.method == "lagrangian"
        self.multipliers = torch.zeros(0, dtype=DTYPE)  # lambda_k of pim.method lagrangian, one per constraint state
        self.jc_fitted = not self.source.given and self.constrained  # the J_c network is used
        self.jc_fit = ConstraintFit(
            cfg.constraint,
            cfg.problem.gamma,
            self.source,
            self.utility,
            self.box,
            self.w_bound,
            self.actor,
            self.disturbance,
            self.jc_net,
            self.jc_opt,
        )
        self.worker: ConstraintFitWorker | None = None  # training.constraint_worker
        self._scored: tuple[torch.Tensor, tuple[float, float, float]] | None = None  # ``_predictions``' last actor

    # -- Algorithm 1, initialisation ---------------------------------------------------------------------------
    def initialise(self) -> dict:
        """Fit the actor to the initial admissible policy (see sadp/initial.py) and fix the constraint states.

        The constraint states (sadp/constraint_set.py) are the states of a pool drawn inside the box where the
        initial policy's J_c is <= ``constraint.admission`` (default: the tolerance), by rollouts from the mode's
        source under the constraint adversaries (``_adversaries``). The PIM keeps J_c <= bound on them in every
        iteration (``constraint_set.bounds``); none is ever dropped.
        """
        self._start_worker()  # it boots while the initial policy is fitted
        with self._worker_cores():  # training.borrow_worker_threads: the worker is idle until the first fit
            return self._initial_policy_and_states()

    def _initial_policy_and_states(self) -> dict:
        """``initialise``'s work: the initial actor, the constraint states, the warm-up J_c fit, the selection's
        reference. Returns the initialisation's info."""
        cfg = self.cfg
        K = initial_gain(cfg.training, cfg.problem, self.data, self.box, self.dynamics if self.source.given else None)
        rms = fit_initial_actor(
            self.actor, K, self.inside_states, self.u_bound, cfg.training.initial_fit_steps, self.gen
        )
        pool = draw_pool(self.inside_states, self.box, self.gen, PoolSpec.from_config(cfg.training, cfg.problem))

        with torch.no_grad():
            if self.returns is not None:  # episodes on the plant from every pool state, kept for the J_c fits
                pool_episodes, jc = self.returns.constraint_episodes(pool, self.actor, self.disturbance, 0, noise=False)
            else:
                _, jc = self.jc_fit.targets(pool, self.actor(pool))
        admission = cfg.constraint.tolerance if cfg.constraint.admission is None else cfg.constraint.admission
        # also reported (not used) by the unconstrained ADHDP; c_init: the initial policy's J_c there (rollouts)
        self.cstates, self.c_init = admit(pool, robust(jc, pool.shape[0]), admission)
        if self.returns is not None:  # returns.continuation_steps: the admitted states' paths
            self.returns.follow(pool_episodes, keep=robust(jc, pool.shape[0]) <= admission)
        self.multipliers = torch.zeros(self.cstates.shape[0], dtype=DTYPE)
        self.active_margin = None
        if self.jc_fitted and self.cstates.shape[0]:  # before the first PIM
            if self.returns is not None:  # on every pool episode of the initial policy
                rounds = max(1, cfg.constraint.warmup_steps // cfg.constraint.steps)  # (R2)'s bootstraps settle
                self.returns.fit_jc(
                    self.jc_net, self.jc_opt, cfg.constraint.warmup_steps, self.actor, pool_episodes, rounds
                )
            else:
                self._fit_jc(self.rb.sample()["x"].to(DTYPE), cfg.constraint.warmup_steps)
        self.selection.screen_states = None
        if cfg.training.select_screen_steps is not None:  # the states the initial policy keeps by the source
            # a hair inside the box, so that no state flips on a different batch's float rounding
            self.selection.screen_states = self.cstates[self._screen_max_h(self.cstates) <= -1e-6]
        self.selection.states = self.selection.reference = self._scored = None
        if cfg.training.select == "state_cost" and self.cstates.shape[0]:  # none: the cost from x0 scores
            # a generator of its own: the training's draws stay as they are
            pick = torch.randperm(self.cstates.shape[0], generator=torch.Generator().manual_seed(cfg.seed))
            self.selection.states = self.cstates[pick[: cfg.training.select_states]]
        _, x0_max_h, score = self._predictions()  # state_cost: the initial policy's costs become the reference
        self.selection.consider(0, score, x0_max_h)
        self.init_info = {
            "initial_gain": K.tolist(),
            "initial_fit_rms": rms,
            "constraint_states": int(self.cstates.shape[0]),
            "constraint_pool": int(pool.shape[0]),
        }
        return self.init_info

    # -- helpers -----------------------------------------------------------------------------------------------
    def _adversaries(self, actor: nn.Module) -> list[nn.Module]:
        """The disturbance policies of the J_c rollouts (``constraint.adversary``, see sadp/adversary.py)."""
        return adversaries(self.cfg.constraint.adversary, actor, self.disturbance, self.w_bound)

    def _jc_inputs(self, x0: torch.Tensor, steps: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The J_c network's training tuples, where the constraint is queried: half the start states, half
        constraint states, with the policy's action plus a little noise; and the fit's minibatches. Every random
        number of the fit is drawn here, so the fit itself can run anywhere. Returns x (N, n), u (N, m), batches
        (steps, b) of indices into the S * N target rows (S adversaries)."""
        cfg = self.cfg
        n = x0.shape[0] // 2
        if self.cstates.shape[0]:
            pick = fit_picks(self.cstates.shape[0], self.active_margin, n, cfg.constraint.fit_active_share, self.gen)
            pool = self.cstates[pick]
            xc = torch.cat([x0[:n], pool])
        else:
            xc = x0
        with torch.no_grad():
            uc = self.actor(xc)
            uc = uc + cfg.constraint.action_noise * torch.randn(uc.shape, generator=self.gen, dtype=DTYPE)
            uc = uc.clamp(-self.u_bound, self.u_bound)
        rows = len(self._adversaries(self.actor)) * xc.shape[0]
        size = cfg.pev.minibatch if cfg.constraint.minibatch is None else cfg.constraint.minibatch
        return xc, uc, minibatches(rows, steps, size, self.gen)

    def _fit_jc(self, x0: torch.Tensor, steps: int) -> tuple[float, float]:
        """Fit the J_c network here (``_jc_inputs``). Returns (mean abs error after the fit, max target)."""
        return self.jc_fit(*self._jc_inputs(x0, steps))

    def _start_worker(self) -> None:
        """The J_c fit's worker process (training.constraint_worker), started once (it boots in the background)."""
        cfg = self.cfg  # the Monte-Carlo-return mode's fit on given targets, without the lambda-targets' rounds
        given = self.monte_carlo_targets and cfg.returns.constraint_lam is None
        wanted = cfg.training.constraint_worker and self.jc_fitted and (given or not self.monte_carlo_targets)
        if self.worker is None and wanted:  # the plant stays here: the worker fits on the targets it is given
            fit = dataclasses.replace(self.jc_fit, source=None) if given else self.jc_fit
            self.worker = ConstraintFitWorker(fit, cfg.training.threads)

    def close(self) -> None:
        """Stop the J_c worker process, if any (a finished or abandoned learner; a worker never closed stops at
        interpreter exit). The next step starts a new one if the config asks for it."""
        if self.worker is not None:
            self.worker.close()
            self.worker = None

    def _model_safe_cost(
        self,
        x: torch.Tensor,
        actor: nn.Module,
        level: float | None = None,
        tau: float | None = None,
        gamma_c: float | None = None,
    ) -> torch.Tensor:
        """J_c(x), the max over the adversaries of N_c-step rollouts through the learner's rollout model (eq. (67)
        model-based; model-free, the learned ensemble's folded mean, for the refinement's report), differentiable
        in the actor (rollout.py).
        ``level``: the tightened box of the CBF condition (constraint.py), default constraint.tolerance; ``tau``:
        its temperature, default constraint.temperature; ``gamma_c``: its CBF decay, default constraint.gamma_c.
        (B, n) -> (B,)."""
        c = self.cfg.constraint
        level = c.tolerance if level is None else level
        tau = c.temperature if tau is None else tau
        gamma_c = c.gamma_c if gamma_c is None else gamma_c
        advs = self._adversaries(actor)
        return model_safe_cost(
            x, actor, self.source.model, advs, self.box, n_c=c.n_c, gamma_c=gamma_c, tau=tau, level=level
        )

    def safe_cost_now(self, x: torch.Tensor, actor: nn.Module) -> torch.Tensor:
        """J_c(x) of the policy `actor`: through a given model (model-based) or the J_c network (model-free), max
        over the adversaries. (B,)."""
        if self.source.given:
            return self._model_safe_cost(x, actor)
        u = actor(x)
        return torch.stack([self.jc_net(x, u, adversary(x)) for adversary in self._adversaries(actor)]).amax(0)

    def predicted_cost(self) -> tuple[float, float]:
        """The current actor's discounted nominal cost from problem.x0 over eval_steps and the max of h along that
        path, as the learner's source predicts them (``selection.predicted_cost``)."""
        x0, steps, gamma = torch.tensor([self.cfg.problem.x0], dtype=DTYPE), self.cfg.eval_steps, self.cfg.problem.gamma
        return predicted_cost(self.source, self.actor, self.utility, self.box, self.w_bound, x0, steps, gamma)

    def _predictions(self) -> tuple[float, float, float]:
        """The current actor's predicted cost from x0, the max of h along that path, and its score for the
        selection (sadp/selection.py): the cost from x0 (model_cost, last), or the mean predicted cost over the
        selection states relative to the initial policy's (state_cost, ``selection.state_score``; x0 rolled
        out in the same batch). An actor unchanged since the last call (a refused PIM) gets the same figures."""
        if self.selection.states is None:
            x0_cost, x0_max_h = self.predicted_cost()
            return x0_cost, x0_max_h, x0_cost
        theta = flat_params(self.actor)
        if self._scored is not None and torch.equal(self._scored[0], theta):
            return self._scored[1]
        cfg, x0 = self.cfg, torch.tensor([self.cfg.problem.x0], dtype=DTYPE)
        x = torch.cat([x0, self.selection.states])  # x0 and the selection states in one batch
        args = (self.source, self.actor, self.utility, self.box, self.w_bound, x, cfg.eval_steps, cfg.problem.gamma)
        cost, max_h = predicted_costs(*args)
        if self.selection.reference is None:  # the initial policy (initialise): J_0, so its score is exactly 1
            self.selection.reference = cost[1:]
        out = float(cost[0]), float(max_h[0]), state_score(cost[1:], self.selection.reference)
        self._scored = (theta, out)
        return out

    def _screen_max_h(self, x: torch.Tensor) -> torch.Tensor:
        """The selection's screen of the current actor from the states x (B, n) over training.select_screen_steps
        (``selection.screen_max_h``). (B,)."""
        return screen_max_h(self.source, self.actor, self.box, self.w_bound, x, self.cfg.training.select_screen_steps)

    def select_policy(self) -> int | None:
        """Load the selected iterate (actor and its disturbance player) into the learner (sadp/selection.py).
        Returns its iteration, or None if there is none (select: last, or no admissible iterate: the last
        iterate stays)."""
        return self.selection.select(self._screen_max_h)

    def _start_tuples(self):
        batch = self.rb.sample()
        x0 = batch["x"].to(DTYPE)
        B = x0.shape[0]
        n_pol = int(round(self.cfg.pev.policy_action_fraction * B))
        noise = self.cfg.pev.action_noise
        with torch.no_grad():
            u_pol = self.actor(x0[:n_pol])
            u_pol = torch.maximum(
                torch.minimum(u_pol + noise * torch.randn(u_pol.shape, generator=self.gen, dtype=DTYPE), self.u_bound),
                -self.u_bound,
            )
            w_pol = self.disturbance(x0[:n_pol])
        u0 = torch.cat([u_pol, batch["u"][n_pol:].to(DTYPE)])
        w0 = torch.cat([w_pol, batch["w"][n_pol:].to(DTYPE)])
        with torch.no_grad():
            x1_pol = self.source.first(x0[:n_pol], u_pol, w_pol)
            if self.source.given:  # model-based: every target through eq. (67)
                x1_buf = self.source.first(x0[n_pol:], u0[n_pol:], w0[n_pol:])
            else:
                x1_buf = batch["x_next"][n_pol:].to(DTYPE)  # real data for the buffer's own actions
        return x0, u0, w0, torch.cat([x1_pol, x1_buf])

    @staticmethod
    def _check(name: str, value: float, i: int) -> None:
        if not math.isfinite(value):
            raise DivergenceError(f"PI iteration {i}: {name} is {value}")

    def _evaluate_by_rollouts(self, i: int) -> Evaluation:
        """Steps 2-5 with targets by rollouts through the model (eq. (67) or the learned one): the start tuples,
        the J_c fit, PEV."""
        cfg = self.cfg
        x0, u0, w0, x1 = self._start_tuples()  # step 2
        jc_mae, jc_max = float("nan"), float("nan")
        if self.jc_fitted:  # steps 3-4, eqs. (62)-(65): J_c's targets and fit, beside PEV with the worker
            jc_inputs = self._jc_inputs(x0, cfg.constraint.steps)
            self._start_worker()
            if self.worker is not None:
                self.worker.submit(self.jc_fit.job(*jc_inputs))
            else:
                jc_mae, jc_max = self.jc_fit(*jc_inputs)
                self._check("J_c fit error", jc_mae, i)
        roll = rollout_targets(
            self.source,
            x0,
            u0,
            w0,
            x1,
            actor=self.actor,
            disturbance=self.disturbance,
            utility=self.utility,
            box=self.box,
            gamma=cfg.problem.gamma,
            n_p=self.n_p,
            n_c=cfg.constraint.n_c,
            monte_carlo=self.mc_returns,
        )  # step 3
        pev = evaluate_policy(
            self.critic,
            self.critic_opt,
            roll,
            actor=self.actor,
            disturbance=self.disturbance,
            gamma=cfg.problem.gamma,
            n_p=self.n_p,
            eps=cfg.pev.eps,
            max_iters=cfg.pev.max_iters,
            steps_per_iter=cfg.pev.steps_per_iter,
            minibatch=cfg.pev.minibatch,
            gen=self.gen,
        )  # step 5
        self._check("PEV loss", pev.loss, i)
        if self.worker is not None:  # it exists only where the J_c network is fitted
            jc_mae, jc_max = self.jc_fit.load(self.worker.result())
            self._check("J_c fit error", jc_mae, i)
        if pev.residual > cfg.pev.max_residual:
            raise DivergenceError(f"PI iteration {i}: PEV residual {pev.residual:.3g} exceeds {cfg.pev.max_residual}")

        # the PIM's states: buffer starts and on-policy rollout states inside the box
        visited = roll.visited[self.box.h(roll.visited) <= 0]
        visited = visited[torch.randperm(visited.shape[0], generator=self.gen)[: x0.shape[0]]]
        states = torch.cat([x0[self.box.h(x0) <= 0], visited])
        return Evaluation(pev, jc_mae, jc_max, states)

    def _evaluate_on_episodes(self, i: int) -> Evaluation:
        """Steps 2-5 of the Monte-Carlo-return mode (sadp/returns.py): new value episodes and constraint episodes on
        the plant into their buffers, the J_c fit and PEV on everything the buffers hold."""
        cfg, mc = self.cfg, self.returns
        starts = mc.value_starts(self.actor, self.disturbance)  # step 2's random numbers, first as ever
        jc_mae, jc_max = float("nan"), float("nan")
        fitting = self.jc_fitted and self.cstates.shape[0]
        if fitting:  # steps 3-4, eqs. (62)-(65), beside the value episodes and PEV with the worker
            n, share = cfg.returns.constraint_episodes, cfg.constraint.fit_active_share
            pick = fit_picks(self.cstates.shape[0], self.active_margin, n, share, self.gen)
            episodes, _ = mc.constraint_episodes(self.cstates[pick], self.actor, self.disturbance, i, noise=True)
            mc.follow(episodes, index=pick)
            self._start_worker()
            if self.worker is not None:
                self.worker.submit(self.jc_fit.given_job(*mc.fit_inputs(cfg.constraint.steps)))
            else:
                jc_mae, jc_max = mc.fit_jc(self.jc_net, self.jc_opt, cfg.constraint.steps, self.actor)
        beside = fitting and self.worker is not None  # the fit has the other core: the plant on this one only
        with mc.plant.serial() if beside else contextlib.nullcontext():
            mc.value_episodes(self.actor, self.disturbance, i, starts)  # step 2
        pev = mc.evaluate(self.critic, self.critic_opt, self.actor, self.disturbance)  # step 5
        self._check("PEV loss", pev.loss, i)
        if fitting:
            if self.worker is not None:
                jc_mae, jc_max = self.jc_fit.load(self.worker.result())
            self._check("J_c fit error", jc_mae, i)
            if mc.continuation is not None:  # (C1)'s slopes by the fitted network under u_i
                mc.continuation.freeze(self.jc_net, self.actor, self._adversaries(self.actor))
        if pev.residual > cfg.pev.max_residual:
            raise DivergenceError(f"PI iteration {i}: PEV residual {pev.residual:.3g} exceeds {cfg.pev.max_residual}")
        return Evaluation(pev, jc_mae, jc_max, mc.pim_states(cfg.training.batch))

    # -- one PI iteration --------------------------------------------------------------------------------------
    def step(self) -> dict:
        """Steps 2-7 of Algorithm 1: PI iteration i = self.iteration + 1. Returns the iteration's log row."""
        i, t0 = self.iteration + 1, time.perf_counter()
        # steps 2-5: start states, rollouts, the J_c fit (eq. (62)) and PEV (eq. (45)); on the plant or a model
        ev = self._evaluate_on_episodes(i) if self.returns is not None else self._evaluate_by_rollouts(i)
        with self._worker_cores():  # training.borrow_worker_threads: the worker waits for the next fit
            bound, constraint_now = self._constraint_bounds()  # eq. (12): each constraint state's bound on J_c
            pim = self._improve_policy(i, ev.states, bound, constraint_now)  # step 6: u_{i+1}, dual (55), (58)
            v_dist = update_disturbance(
                self.disturbance, self.dist_opt, self.critic, self.actor, ev.states, self.cfg.pim.disturbance_steps
            )  # step 6: w_{i+1}, eq. (61)
            return self._bookkeeping(i, t0, ev, pim, v_dist)  # step 7

    @contextlib.contextmanager
    def _worker_cores(self):
        """With training.borrow_worker_threads, within the block the learner's torch work also runs on the idle J_c
        worker's training.threads (without a worker, on as many more: the same threads either way)."""
        if not self.cfg.training.borrow_worker_threads:
            yield
            return
        threads = torch.get_num_threads()
        torch.set_num_threads(threads + self.cfg.training.threads)
        try:
            yield
        finally:
            torch.set_num_threads(threads)

    def _constraint_bounds(self) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Each constraint state's bound for this PIM (``constraint_set.bounds``: the tolerance, or the ratchet on
        the current J_c) and, where the bounds read the current J_c, J_c - bound at u_i: the PIM's constraint now
        (else None: the PIM computes it), kept as ``active_margin`` for the next J_c fit. (S,), (S,) or None."""
        rule, x = self.bound_rule, self.cstates
        if not (rule.reads_current and x.shape[0]):
            return bounds(rule, self.c_init), None
        with torch.no_grad():
            now = self.safe_cost_now(x, self.actor)  # as the PIM's constraint reads it: model or network
            rollouts = None
            if rule.reads_rollouts:  # the ceiling by N_c-step rollouts of u_i through the source
                rollouts = robust(self.jc_fit.targets(x, self.actor(x))[1], x.shape[0])
            bound = bounds(rule, self.c_init, now, rollouts)
        self.active_margin = now - bound
        return bound, self.active_margin

    def _improve_policy(
        self, i: int, states: torch.Tensor, bound: torch.Tensor, constraint_now: torch.Tensor | None
    ) -> PIMLog:
        """Step 6, u_{i+1}: on the PIM's states (N, n), uniformly weighted, the trust-region step of problem (47)
        by its dual (55), (58) under eq. (12) as ONE inequality over the constraint states x_k,
        c = max_k (J_c(x_k) - bound_k) <= 0 (bound (S,); constraint_now: its pieces at u_i, (S,), or None);
        ADHDP (pim.method: gradient): gradient descent on the critic, unconstrained. Raises DivergenceError on a
        non-finite result or pim.max_infeasible infeasible steps in a row that do not reduce the constraint."""
        cfg, cstates = self.cfg, self.cstates
        with torch.no_grad():
            w_states = self.disturbance(states)

        def of_actions(u: torch.Tensor) -> torch.Tensor:
            return self.critic(states, u, w_states).mean()  # E V_i(x, u(x), w_i(x)), eq. (24)

        def objective(actor: nn.Module) -> torch.Tensor:
            return of_actions(actor(states))

        continuation = None if self.returns is None else self.returns.continuation
        if continuation is not None and continuation.u_ref is None:  # not frozen: no J_c fit this iteration
            continuation = None

        def constraint(actor: nn.Module, index: torch.Tensor | None) -> torch.Tensor:
            # the pieces J_c(x_k) - bound_k, all or those of `index`; the PIM linearises the max by its nearly
            # active pieces (see solve_bundle)
            x, b = (cstates, bound) if index is None else (cstates[index], bound[index])
            if continuation is not None:  # with the successors' inputs, (C1)
                return continuation.safe_cost(self.jc_net, actor, x, self._adversaries(actor), index) - b
            return self.safe_cost_now(x, actor) - b

        if not self.constrained:  # ADHDP: plain gradient descent on the critic, no state constraint
            pim = gradient_step(self.actor, self.actor_opt, objective, cfg.pim.actor_steps)
        elif self.lagrangian:  # one multiplier per constraint state
            screen = None if continuation is None else self._float32_pieces(continuation, bound)
            objective32 = self._float32_objective(states, w_states) if cfg.pim.objective_dtype == "float32" else None
            pim, self.multipliers = improve_by_lagrangian(
                self.actor, self.actor_opt, states, objective=objective, constraint=constraint,
                multipliers=self.multipliers, steps=cfg.pim.actor_steps, penalty=cfg.pim.penalty,
                proximal=cfg.pim.proximal, settings=self.trust_region, constraint_now=constraint_now,
                edge_states=cstates, edge_proximal=cfg.pim.edge_proximal, objective_of_actions=of_actions,
                max_rise=cfg.pim.max_rise, screen=screen, objective32=objective32,
            )  # fmt: skip
        else:
            pim = improve_policy(
                self.actor, states, objective=objective, constraint=constraint, settings=self.trust_region,
                constraint_now=constraint_now,
            )  # fmt: skip
        for name in ("lambda1", "lambda2", "q", "s", "c") if self.constrained else ("objective_after",):
            self._check(f"PIM {name}", getattr(pim, name), i)
        stalled = pim.c > 0 and (not pim.accepted or pim.constraint_after >= pim.c)  # infeasible and not mending
        self.infeasible_run = self.infeasible_run + 1 if self.constrained and stalled else 0
        if self.infeasible_run >= cfg.pim.max_infeasible:
            raise DivergenceError(
                f"PI iteration {i}: {self.infeasible_run} infeasible PIM steps in a row that did not "
                "reduce the constraint"
            )
        return pim

    def _float32_pieces(self, continuation: Continuation, bound: torch.Tensor) -> Pieces:
        """(C1)'s pieces J_c'(x_k) - bound_k of ``index`` in float32, without the graph: the PIM's screen of the
        pieces it differentiates (``improve_by_lagrangian``). A float32 copy of the actor takes the actor's weights
        at each call; the adversaries, the paths and the slopes are fixed within the PIM."""
        f32 = torch.float32
        actor = copy.deepcopy(self.actor).to(f32)
        advs = adversaries(self.cfg.constraint.adversary, actor, copy.deepcopy(self.disturbance).to(f32),
                           self.w_bound.to(f32))  # fmt: skip
        frozen, x, b = continuation.astype(f32), self.cstates.to(f32), bound.to(f32)

        def pieces(live: nn.Module, index: torch.Tensor) -> torch.Tensor:
            for p, q in zip(actor.parameters(), live.parameters(), strict=True):
                p.copy_(q)
            return frozen.safe_cost(self.jc_net, actor, x[index], advs, index) - b[index]

        return pieces

    def _float32_objective(self, states: torch.Tensor, w_states: torch.Tensor) -> Callable:
        """E V_i(x, u, w_i(x)) over the PIM's states (N, n) as a function of float32 actions (N, m), on a float32
        copy of the critic (fixed within the PIM): pim.objective_dtype float32 (``improve_by_lagrangian``)."""
        f32 = torch.float32
        critic, x, w = copy.deepcopy(self.critic).to(f32), states.to(f32), w_states.to(f32)
        return lambda u: critic(x, u, w).mean()  # eq. (24)

    def _bookkeeping(self, i: int, t0: float, ev: Evaluation, pim: PIMLog, v_dist: float) -> dict:
        """Step 7: V_{i+1} on the monitor states (``converged`` tests |V_{i+1} - V_i| < DeltaV_eps), the
        prediction from x0, the iterate offered to the selection, the log row (returned and appended)."""
        with torch.no_grad():
            v_mon = float(self.critic(self.monitor, self.actor(self.monitor), self.disturbance(self.monitor)).mean())
        self._check("V", v_mon, i)
        dv = abs(v_mon - self.v_prev)
        self.v_prev = v_mon
        self.iteration = i
        x0_cost, x0_max_h, score = self._predictions()
        violation = max(0.0, pim.constraint_after) if self.constrained else 0.0  # the PIM's, with these bounds
        self.selection.consider(i, score, x0_max_h, violation)
        row = {
            "iteration": i,
            "pev_iterations": ev.pev.iterations,
            "pev_residual": ev.pev.residual,
            "pev_loss": ev.pev.loss,
            "jc_fit_mae": ev.jc_mae,
            "jc_target_max": ev.jc_max,
            "constraint_states": int(self.cstates.shape[0]),
            "pim_states": int(ev.states.shape[0]),
            **{f"pim_{k}": v for k, v in pim.as_dict().items()},
            "v_disturbance": v_dist,
            "v_monitor": v_mon,
            "delta_v": dv,
            "x0_predicted_cost": x0_cost,
            "x0_predicted_max_h": x0_max_h,
            "selection_score": score,
            "seconds": time.perf_counter() - t0,
        }
        self.log.append(row)
        return row

    @torch.no_grad()
    def diagnostics(self, nominal_states, worst_states) -> dict:
        """Learned quantities along evaluation trajectories: J_c (network or model) along the nominal run and the
        critic's V(x_t, u(x_t), w(x_t)) along the worst-case run (to compare with the actual cost-to-go)."""
        xn = torch.as_tensor(nominal_states, dtype=DTYPE)
        xw = torch.as_tensor(worst_states, dtype=DTYPE)
        return {
            "nominal_jc": self.safe_cost_now(xn, self.actor).numpy(),
            "worst_learned_value": self.critic(xw, self.actor(xw), self.disturbance(xw)).numpy(),
        }

    # -- checkpoints -------------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything needed to continue the run bit for bit (see sadp/checkpoint.py)."""
        return {
            "nets": {k: getattr(self, k).state_dict() for k in ("actor", "critic", "disturbance", "jc_net")},
            "optims": {k: getattr(self, k).state_dict() for k in ("critic_opt", "jc_opt", "dist_opt", "actor_opt")},
            "dynamics": self.dynamics.state_dict() if isinstance(self.dynamics, nn.Module) else None,
            "generator": self.gen.get_state(),
            "iteration": self.iteration,
            "v_prev": self.v_prev,
            "infeasible_run": self.infeasible_run,
            "log": self.log,
            "cstates": self.cstates,
            "c_init": self.c_init,
            "multipliers": self.multipliers,
            "active_margin": self.active_margin,
            "monitor": self.monitor,
            "init_info": getattr(self, "init_info", {}),
            "candidates": self.selection.candidates,
            "screen_states": self.selection.screen_states,
            "selection_states": self.selection.states,
            "selection_last_violation": self.selection.last_violation,
            "selection_scored": self._scored,  # a resumed run scores (and, on the plant, counts) as an unbroken one
            "selection_reference": self.selection.reference,
            "returns": None if self.returns is None else self.returns.state_dict(),  # the episode buffers
        }

    def load_state_dict(self, state: dict) -> None:
        self.close()  # a J_c worker holds a copy of the learned model: it restarts with the loaded one
        for k, sd in state["nets"].items():
            getattr(self, k).load_state_dict(sd)
        with torch.no_grad():  # the config's bounds (a checkpoint of 2026-12-18 or before holds their float32 rounding)
            self.actor.bound.copy_(self.u_bound)
            self.disturbance.bound.copy_(self.w_bound)
        for k, sd in state["optims"].items():
            getattr(self, k).load_state_dict(sd)
        if state["dynamics"] is not None and isinstance(self.dynamics, nn.Module):
            self.dynamics.load_state_dict(state["dynamics"])
            self.source.model = rollout_model(self.dynamics)  # the J_c fit shares this source
        self.gen.set_state(state["generator"])
        self.iteration = int(state["iteration"])
        self.v_prev = float(state["v_prev"])
        self.infeasible_run = int(state["infeasible_run"])
        self.log = list(state["log"])
        self.cstates = state["cstates"]
        self.c_init = state["c_init"]
        self.multipliers = state.get("multipliers", torch.zeros(self.cstates.shape[0], dtype=DTYPE))  # older files
        self.active_margin = state["active_margin"]
        self.selection.screen_states = state["screen_states"]
        self.selection.states = state.get("selection_states")  # None in a checkpoint of 2026-12-24 or before
        self.selection.reference = state.get("selection_reference")
        self.selection.last_violation = state.get("selection_last_violation", 0.0)
        self._scored = state.get("selection_scored")
        self.monitor = state["monitor"]
        self.init_info = dict(state["init_info"])
        self.selection.candidates = state["candidates"]
        if self.returns is not None:
            self.returns.load_state_dict(state["returns"])

    def converged(self) -> bool:
        """Step 7's test: |V_{i+1} - V_i| < DeltaV_eps after the minimum number of iterations."""
        t = self.cfg.training
        return self.iteration >= max(1, t.min_pi_iterations) and self.log[-1]["delta_v"] < t.delta_v_eps

    def train(self, on_iteration: Callable[[dict], None] | None = None) -> list[dict]:
        """Run PI iterations until convergence or i_N."""
        while self.iteration < self.cfg.training.pi_iterations:
            row = self.step()
            if on_iteration is not None:
                on_iteration(row)
            if self.converged():
                break
        return self.log
