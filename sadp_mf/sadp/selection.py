"""The selection of the returned iterate (training.select; beyond the paper, whose Algorithm 1 returns the last).

``last``: the last iterate is returned. Otherwise every iterate whose predicted path from x0 stays in the box and
whose score is finite (the initial policy included) is kept as a candidate, actor and disturbance player, with its
PIM's constraint violation max(0, max_k J_c(x_k) - bound_k) after the step; at the end, among the candidates no
less feasible than the last iterate (violation <= the last's: all feasible ones if the last is; the Lagrangian PIM
ends within ~1e-4 above its bounds, the trust region's on them), the one with the lowest score is loaded:
  * ``model_cost``: the predicted cost from x0 (``predicted_cost``);
  * ``state_cost``: the mean over the selection states x_k (constraint states) of J_i(x_k) / J_0(x_k), each
    state's predicted cost relative to the initial policy's (``predicted_costs``, ``state_score``): every state
    counts alike, whatever its distance from the origin, as in the gap over initial states.
With training.select_screen_steps the candidates are screened cheapest first and the first that keeps every
screening state is loaded: the constraint states the initial policy keeps in the box for T steps under each held
extreme disturbance (``screen_max_h``); if none keeps them all, the one that loses the fewest. The predictions are
the learner's source's: eq. (67), the learned model, or the plant.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn

from sadp_mf.plants.base import StateBox
from sadp_mf.problem import Utility
from sadp_mf.sadp.adversary import ConstantDisturbance, extremes


def _closed_loop(source, actor: nn.Module, utility: Utility, w_bound: torch.Tensor, x0: torch.Tensor, steps: int):
    """The actor's nominal closed loop (w = 0) from each state of x0 (B, n) through the source: the states
    x_0 .. x_T (B, T + 1, n) and the utilities U_0 .. U_{T-1} (B, T), as the evaluation sums them."""
    B, n = x0.shape
    calm = ConstantDisturbance(torch.zeros(1, w_bound.numel(), dtype=x0.dtype))
    x1 = source.first(x0, actor(x0), calm(x0))
    xs = torch.cat([x0[:, None], source.rollout(x1, steps, actor, calm)], 1)
    flat = xs[:, :-1].reshape(-1, n)
    return xs, utility(flat, actor(flat), calm(flat)).reshape(B, steps)


@torch.no_grad()
def predicted_costs(
    source,
    actor: nn.Module,
    utility: Utility,
    box: StateBox,
    w_bound: torch.Tensor,
    x0: torch.Tensor,
    steps: int,
    gamma: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The actor's discounted nominal cost sum_t gamma^t U(x_t, u_t, 0), t < steps, from each state of x0 (B, n)
    through the source (sadp/rollout.py), and the max of h over x_1 .. x_steps, the states the evaluation checks;
    w_bound (k,) gives the disturbance's size. (B,), (B,)."""
    xs, U = _closed_loop(source, actor, utility, w_bound, x0, steps)
    B, _, n = xs.shape
    cost = U @ gamma ** torch.arange(steps, dtype=x0.dtype)
    return cost, box.h(xs[:, 1:].reshape(-1, n)).reshape(B, steps).amax(1)


@torch.no_grad()
def predicted_cost(
    source,
    actor: nn.Module,
    utility: Utility,
    box: StateBox,
    w_bound: torch.Tensor,
    x0: torch.Tensor,
    steps: int,
    gamma: float,
) -> tuple[float, float]:
    """``predicted_costs`` from one state x0 (1, n), as floats (cost, max h); the sum a plain dot product, so that
    model_cost's figures round as they did before the batched form."""
    xs, U = _closed_loop(source, actor, utility, w_bound, x0, steps)
    cost = float(U[0] @ gamma ** torch.arange(steps, dtype=x0.dtype))
    return cost, float(box.h(xs[0, 1:]).max())


def state_score(cost: torch.Tensor, reference: torch.Tensor) -> float:
    """select: state_cost's score, mean_k J_i(x_k) / J_0(x_k): the costs (N,) relative to the initial policy's
    (N,), each at least 1e-12 so that a state at the origin divides by no zero."""
    return float((cost / reference.clamp_min(1e-12)).mean())


@torch.no_grad()
def screen_max_h(
    source, actor: nn.Module, box: StateBox, w_bound: torch.Tensor, x: torch.Tensor, steps: int
) -> torch.Tensor:
    """max_t h(x_t) (the box as one inequality, eq. (12)) over t = 1..steps of the actor's closed loop from each
    state x (B, n) through the source, under each extreme disturbance w = +-omega_m held; the max over both.
    (B,)."""
    worst = None
    for held in extremes(w_bound):
        xs = source.rollout(source.first(x, actor(x), held(x)), steps, actor, held)
        m = box.h(xs).amax(1)
        worst = m if worst is None else torch.maximum(worst, m)
    return worst


def _copy(net: nn.Module) -> dict:
    return {k: v.clone() for k, v in net.state_dict().items()}


class Selection:
    """The candidates of a run and the pick at its end, for the learner's actor and disturbance player.

    Args:
        actor, disturbance: the learner's policy pair (copied into a candidate, loaded from the one selected).
        by_cost: training.select is not last (else nothing is kept and ``select`` returns None).

    ``candidates`` (dicts: iteration, cost (the score), violation, actor, disturbance), ``last_violation`` (the
    last iterate's), ``screen_states`` ((N, n) or None: no screen), and for select: state_cost ``states`` (N, n)
    and ``reference`` (N,) (the selection states and the initial policy's predicted costs from them; else None)
    are checkpointed; ``screened`` records the last ``select``'s screen, cheapest first.
    """

    def __init__(self, actor: nn.Module, disturbance: nn.Module, by_cost: bool):
        self.actor, self.disturbance, self.by_cost = actor, disturbance, by_cost
        self.candidates: list[dict] = []
        self.last_violation = 0.0
        self.screen_states: torch.Tensor | None = None
        self.states: torch.Tensor | None = None
        self.reference: torch.Tensor | None = None
        self.screened: list[dict] = []

    def consider(self, iteration: int, cost: float, max_h: float, violation: float = 0.0) -> None:
        """Keep the current actor (and its disturbance player) as a candidate if its score `cost` is finite and its
        predicted path from x0 stays in the box (max_h <= 0); `violation` (>= 0) is its PIM's constraint violation,
        remembered also as the last iterate's."""
        self.last_violation = violation
        if not self.by_cost or not (max_h <= 0 and math.isfinite(cost)):
            return
        # the disturbance player of the same iteration (updated against this actor), for the worst-case runs
        self.candidates.append(
            {"iteration": iteration, "cost": cost, "violation": violation, "actor": _copy(self.actor),
             "disturbance": _copy(self.disturbance)}
        )  # fmt: skip

    def select(self, max_h: Callable[[torch.Tensor], torch.Tensor]) -> int | None:
        """Load the selected candidate into the actor and the disturbance player; ``max_h(x)`` is the screen of
        the loaded actor (``screen_max_h``), read only with screen states. Returns its iteration, or None without
        candidates (select: last, or no admissible iterate: the last iterate stays)."""

        def load(cand: dict) -> int:
            self.actor.load_state_dict(cand["actor"])
            self.disturbance.load_state_dict(cand["disturbance"])
            return int(cand["iteration"])

        self.screened = []
        # no less feasible than the last iterate (a checkpoint of 2026-12-24 or before kept feasible ones only)
        admissible = [c for c in self.candidates if c.get("violation", 0.0) <= self.last_violation]
        for cand in sorted(admissible, key=lambda c: (c["cost"], c["iteration"])):
            load(cand)
            if self.screen_states is not None:
                lost = int((max_h(self.screen_states) > 0).sum())
                self.screened.append({"iteration": cand["iteration"], "predicted_cost": cand["cost"], "lost": lost})
                if lost:
                    continue
            return int(cand["iteration"])
        if not admissible:
            return None
        # none passed (the initial policy keeps its screening states, but it is a candidate only if its predicted
        # path from x0 stays in the box): the one that loses the fewest, the cheaper on ties, said in the record
        pick = min(self.screened, key=lambda r: (r["lost"], r["predicted_cost"]))
        self.screened.append({"iteration": pick["iteration"], "fallback": "no candidate kept every screening state"})
        return load(next(c for c in admissible if c["iteration"] == pick["iteration"]))
