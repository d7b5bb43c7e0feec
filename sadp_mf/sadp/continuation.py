"""The model-free PIM's constraint with the continuation: the J_c network read along u_i's path.

The J_c network is Q_c^{u_i}(x, u, w): one step with u, then u_i for the rest of the horizon (eq. 62). The new
policy u also acts at the states it passes, which a read at x_0 alone misses (docs/experiments.md). To first order
in u - u_i, the change of the max-bounding aggregate J_c = tau log sum_l exp(r_l / tau) (constraint.py) is the sum
of the one-step changes along the path, each weighted by the chance that the peak comes after it:

    J_c^u(x_0) ~ Q_c(x_0, u(x_0)) + sum_{t=1}^{N_c-1} P_t [Q_c(y_t, u(y_t)) - Q_c(y_t, u_i(y_t))],
    P_t = sum_{l > t} softmax(r / tau)_l,

with y_t = x_t the states of u_i's path from x_0 and r_l its CBF residuals of eq. (64): dJ_c / du_t is
sum_{l > t} p_l dh_l / du_t, and dQ_c(y_t, u) / du is the same sum over y_t's own horizon, normalised by P_t.
The paths come from N_c-step rollouts of u_i through the learned model, without gradient (they say where the
network is read, as the J_c fit's targets do); the constraint's value and slope are the J_c network's only. At
u = u_i the added sum is zero: the pieces at u_i, the ratchet's bounds and the multipliers' reading are those of
the one-step read. Per adversary (the disturbance maximises), then the max over them.
"""

from __future__ import annotations

import torch
from torch import nn

from sadp_mf.plants.base import StateBox
from sadp_mf.sadp.constraint import cbf_weights
from sadp_mf.sadp.rollout import ModelSource


class Continuation:
    """The continuation terms of the constraint states x_k (S, n) for one PIM, from u_i's paths.

    Args:
        states: the constraint states, (S, n).
        actor: u_i (its paths and reference reads are taken here, once).
        model: the learned dynamics f(x, u, w) (the rollouts' folded ensemble mean).
        jc_net: the J_c network Q_c(x, u, w) -> (B,).
        advs: the adversaries' disturbance policies (sadp/adversary.py).
        box: the state box (h); n_c, gamma_c, tau, level: the J_c horizon, CBF decay, temperature and tightened
            box of eq. (64) as the network was fitted to them.
        min_weight: terms with P_t below it are dropped (after the peak they add nothing but cost).
    """

    def __init__(
        self,
        states: torch.Tensor,
        actor: nn.Module,
        model: nn.Module,
        jc_net: nn.Module,
        advs: list[nn.Module],
        box: StateBox,
        *,
        n_c: int,
        gamma_c: float,
        tau: float,
        level: float,
        min_weight: float = 1e-3,
    ):
        self.states, self.jc_net, self.advs = states, jc_net, advs
        self.paths = []  # per adversary: (y (R, n), P_t (R,), Q_c(y, u_i(y)) (R,), owner k (R,))
        with torch.no_grad():
            for adv in advs:
                x1 = model(states, actor(states), adv(states))
                xs = ModelSource(model).rollout(x1, n_c, actor, adv)  # x_1 .. x_{N_c}, (S, N_c, n)
                residual = box.h(xs) - cbf_weights(n_c, gamma_c, xs.dtype) * (box.h(states).unsqueeze(-1) - level)
                p = torch.softmax(residual / tau, dim=-1)  # the peak's distribution over l = 1..N_c
                later = (1.0 - p.cumsum(-1))[:, :-1].clamp(min=0.0)  # P_t for t = 1..N_c - 1, (S, N_c - 1)
                k, t = torch.nonzero(later > min_weight, as_tuple=True)
                y = xs[k, t]  # the path states y_t that count
                self.paths.append((y, later[k, t], jc_net(y, actor(y), adv(y)), k))
        self._cached: tuple | None = None

    @property
    def terms(self) -> int:
        """How many path reads the continuation adds over all states and adversaries."""
        return sum(int(path[0].shape[0]) for path in self.paths)

    def _rows(self, index: torch.Tensor | None) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per adversary, the path rows of the states `index` and each row's position in it (cached for the
        last index: a PIM asks for the same one at every Adam step)."""
        if self._cached is not None and self._cached[0] is index:
            return self._cached[1]
        S = self.states.shape[0]
        pick = torch.arange(S) if index is None else index
        slot = torch.full((S,), -1, dtype=torch.long)
        slot[pick] = torch.arange(pick.shape[0])
        rows = []
        for _, _, _, owner in self.paths:
            local = slot[owner]
            sel = torch.nonzero(local >= 0).squeeze(-1)
            rows.append((sel, local[sel]))
        self._cached = (index, rows)
        return rows

    def safe_cost(self, actor: nn.Module, index: torch.Tensor | None = None) -> torch.Tensor:
        """J_c^u at the constraint states `index` (all if None) with the continuation, the max over the
        adversaries; differentiable in the actor. (len(index),) or (S,)."""
        x = self.states if index is None else self.states[index]
        u = actor(x)
        per_adversary = []
        for adv, (y, weight, ref, _), (sel, local) in zip(self.advs, self.paths, self._rows(index), strict=True):
            piece = self.jc_net(x, u, adv(x))  # Q_c(x_k, u(x_k), w), eq. (62)
            if sel.numel():
                ys = y[sel]
                change = weight[sel] * (self.jc_net(ys, actor(ys), adv(ys)) - ref[sel])  # P_t dQ_c(y_t)
                piece = piece + torch.zeros_like(piece).index_add(0, local, change)
            per_adversary.append(piece)
        return torch.stack(per_adversary).amax(0)
