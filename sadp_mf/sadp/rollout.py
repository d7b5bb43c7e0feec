"""Rollouts of the current policy pair (u_i, w_i) that give the PEV targets (40), (44) and the J_c targets (64).

Sources of next states, one interface: a torch dynamics module (the analytic eq. (67) in the model-based mode, the
learned ensemble in the model-free mode) or the MuJoCo plant itself (model-free, Monte-Carlo targets). The first
transition of every sample is given: (x_0, u_0, w_0) and x_1, from the buffer or from the source.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from sadp_mf.nets import DynamicsEnsemble
from sadp_mf.plants.base import Plant, StateBox
from sadp_mf.problem import Utility
from sadp_mf.sadp.adversary import Blocks
from sadp_mf.sadp.constraint import safe_cost


@dataclass
class Rollouts:
    """Per-sample quantities of a batch of rollouts (B samples, K steps).

    Attributes:
        x0, u0, w0: the start tuples, (B, n), (B, m), (B, k).
        ret: sum_{l < N_p} gamma^l U_l with U_0 = U(x0, u0, w0), (B,).
        x_boot: x_{N_p}, the bootstrap state of (44); None for Monte Carlo (no bootstrap).
        h0: h(x0), (B,).
        h_seq: h(x_1), ..., h(x_{N_c}), (B, N_c).
        visited: states x_1..x_K of the rollouts, (B * K, n), for the PIM state distribution.
    """

    x0: torch.Tensor
    u0: torch.Tensor
    w0: torch.Tensor
    ret: torch.Tensor
    x_boot: torch.Tensor | None
    h0: torch.Tensor
    h_seq: torch.Tensor
    visited: torch.Tensor


def rollout_model(dynamics: nn.Module, dtype: torch.dtype | None = None) -> nn.Module:
    """The dynamics as rollouts use it: a learned ensemble, fixed after its fit, as its mean folded into one wide
    MLP (nets.EnsembleMean, in ``dtype``, default the ensemble's: the same function to rounding, one matrix
    product per layer instead of the members' batched ones and their mean; the model-free PI iteration 1.94 ->
    1.75 s in the learner's process, measured); eq. (67) as it is (dtype-generic arithmetic)."""
    return dynamics.mean_model(dtype) if isinstance(dynamics, DynamicsEnsemble) else dynamics


class ModelSource:
    """Next states from a torch dynamics module f(x, u, w) -> x_next.

    Attributes:
        model: f.
        given: the model is given, not learned from D_M (the model-based mode's eq. (67)): the PIM's J_c comes
            from its rollouts and the buffer's own tuples take their successors from it. A learned model leaves
            J_c to the J_c network and the successors to the data.
        name: what the model is, for reports.
    """

    def __init__(self, model: nn.Module, *, given: bool = False, name: str = "the learned model"):
        self.model = model
        self.given = given
        self.name = name

    def first(self, x0, u0, w0):
        return self.model(x0, u0, w0)

    def rollout(self, x1, steps, actor, disturbance):
        xs = [x1]
        x = x1
        for _ in range(steps - 1):
            x = self.model(x, actor(x), disturbance(x))
            xs.append(x)
        return torch.stack(xs, 1)  # (B, steps, n)


def model_safe_cost(
    x: torch.Tensor,
    actor: nn.Module,
    model: nn.Module,
    advs: list[nn.Module],
    box: StateBox,
    *,
    n_c: int,
    gamma_c: float,
    tau: float,
    level: float,
) -> torch.Tensor:
    """J_c(x) of eq. (64) by N_c-step rollouts through a dynamics module, the max over the adversaries ``advs``
    (their rollouts as one batch), differentiable in the actor, for the box tightened to ``level``
    (constraint.py). (B, n) -> (B,)."""
    B = x.shape[0]
    adversary = Blocks(advs, B) if len(advs) > 1 else advs[0]
    xs = x.repeat(len(advs), 1)  # adversary-major, (S * B, n)
    once = getattr(actor, "offset_once", None)  # nets.Actor: its centring net(0) once per rollout
    with once() if once is not None else contextlib.nullcontext():
        x1 = model(xs, actor(xs), adversary(xs))
        hs = box.h(ModelSource(model).rollout(x1, n_c, actor, adversary))  # (S * B, N_c)
    jc = safe_cost(box.h(xs), hs, gamma_c, tau, level)  # eq. (64)
    return jc.reshape(len(advs), B).amax(0)


class PlantSource:
    """Next states from the MuJoCo plant (Monte-Carlo targets): the policies run in closed loop on the plant.

    ``first`` starts an episode (the plant reset at x0, one step); ``rollout`` continues it from the state that
    step reached: the plant is never reset mid-episode, where a real operator could not put it. Never ``given``:
    J_c comes from the J_c network, the buffer's successors from the data."""

    given = False
    name = "the plant"

    def __init__(self, plant: Plant):
        self.plant = plant

    def first(self, x0, u0, w0):
        x1 = self.plant.transition(x0.numpy(), u0.numpy(), w0.numpy())
        return torch.from_numpy(x1).to(x0.dtype)

    def rollout(self, x1, steps, actor, disturbance):
        if not np.array_equal(self.plant.state, x1.numpy()):
            raise ValueError("PlantSource.rollout continues the episode that first() started, from its x_1 only")
        xs = [x1]
        x = x1
        for _ in range(steps - 1):
            u, w = actor(x), disturbance(x)
            x = torch.from_numpy(self.plant.step(u.numpy(), w.numpy())).to(x1.dtype)
            xs.append(x)
        return torch.stack(xs, 1)


def make_source(mode: str, targets: str, dynamics: nn.Module | None, plant: Plant | None):
    """The learner's source of next states, where the mode is resolved once: model_based, ``dynamics`` given
    (eq. (67)); model_free, ``dynamics`` learned (targets: learned_dynamics) or the ``plant`` itself (targets:
    monte_carlo, no model of any kind)."""
    if mode == "model_free" and targets == "monte_carlo":
        if plant is None:
            raise ValueError("monte_carlo targets need the plant")
        if dynamics is not None:
            raise ValueError("monte_carlo targets use no dynamics model")
        return PlantSource(plant)
    if dynamics is None:
        raise ValueError("a dynamics model is needed (eq. 67 or the learned one)")
    if mode == "model_based":
        return ModelSource(rollout_model(dynamics), given=True, name=getattr(dynamics, "name", "the given model"))
    return ModelSource(rollout_model(dynamics))


@torch.no_grad()
def rollout_targets(
    source,
    x0: torch.Tensor,
    u0: torch.Tensor,
    w0: torch.Tensor,
    x1: torch.Tensor | None,
    *,
    actor: nn.Module,
    disturbance: nn.Module,
    utility: Utility,
    box: StateBox,
    gamma: float,
    n_p: int,
    n_c: int,
    monte_carlo: bool,
) -> Rollouts:
    """Roll the policy pair from x1 for max(N_p, N_c) steps and collect the sums of (40) and h of (64).

    x1 is the given first next state (the buffer's x_next) or None to take it from the source.
    """
    if x1 is None:
        x1 = source.first(x0, u0, w0)
    K = max(n_p, n_c)
    xs = source.rollout(x1, K, actor, disturbance)  # x_1 .. x_K, (B, K, n)
    B, _, n = xs.shape
    flat = xs[:, : n_p - 1].reshape(-1, n) if n_p > 1 else xs[:, :0].reshape(-1, n)
    U_tail = utility(flat, actor(flat), disturbance(flat)).reshape(B, -1)  # U_1 .. U_{N_p - 1}
    disc = gamma ** torch.arange(1, n_p, dtype=x0.dtype)
    ret = utility(x0, u0, w0) + (U_tail * disc).sum(-1)  # eq. (40): sum_{l < N_p} gamma^l U_l
    x_boot = None if monte_carlo else xs[:, n_p - 1]  # x_{N_p}
    h_seq = box.h(xs[:, :n_c])
    return Rollouts(x0, u0, w0, ret, x_boot, box.h(x0), h_seq, xs.reshape(-1, n))


def concat_rollouts(rolls: list[Rollouts]) -> Rollouts:
    """Stack the samples of several batches of rollouts (same N_p, N_c) into one."""
    if len(rolls) == 1:
        return rolls[0]
    cat = lambda name: torch.cat([getattr(r, name) for r in rolls])  # noqa: E731
    x_boot = None if rolls[0].x_boot is None else cat("x_boot")
    return Rollouts(cat("x0"), cat("u0"), cat("w0"), cat("ret"), x_boot, cat("h0"), cat("h_seq"), cat("visited"))


def mc_horizon(gamma: float, tolerance: float) -> int:
    """Smallest T with gamma^T < tolerance (the Monte-Carlo horizon of N_p -> infinity)."""
    if gamma >= 1.0:
        return 1000
    return int(np.ceil(np.log(tolerance) / np.log(gamma)))
