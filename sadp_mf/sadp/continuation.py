"""The PIM's J_c with the continuation (``returns.continuation_steps``; the Monte-Carlo-return mode, the sequence
head).

The J_c network is a Q-form: its sequence y(x, u, w) predicts h(x_{t+1}), ..., h(x_{t+N_c}) when u acts at x and
the current policy u_i after it, under the held w. The PIM moves the policy at every state, so from a constraint
state x_0 the new policy u' also acts at the successors x_1, x_2, ... The plain constraint J_c(x_0, u'(x_0)) misses
that, and near the bound the miss is what the ratchet takes as the next bound (docs/experiments.md). To first order
in the move, each successor's change of input adds its own effect on the later steps:

    y'_l = y_l(x_0, u'(x_0), w) + sum_{s=1..min(l, K)} dy_{l-s}/du (x_s, u_i(x_s), w) (u'(x_s) - u_i(x_s)),  (C1)

l = 0 .. N_c - 1 (y_l predicts h(x_{l+1})), x_1 .. x_K the successors along the constraint state's latest plant
episode under that w, and J_c' = the aggregate of eq. (64) over y'. The slopes and u_i(x_s) are fixed for one
PIM (``freeze``), so (C1) costs the actor at the K successors per evaluation, and at u' = u_i it is the plain J_c.
A successor path is as old as the state's latest episode: the first order of (C1) is in the move, not in that age.
"""

from __future__ import annotations

import torch
from torch import nn

from sadp_mf.sadp.constraint import safe_cost


class Continuation:
    """Each constraint state's successors along its latest plant episode per adversary, and (C1).

    Args:
        paths: x_1 .. x_K of the episodes, (S, C, K, n): S adversaries, C constraint states.
    """

    def __init__(self, paths: torch.Tensor):
        self.paths = paths.clone()
        self.u_ref: torch.Tensor | None = None  # u_i(x_s), (S, C, K, m)
        self.slopes: torch.Tensor | None = None  # dy_l/du at (x_s, u_i(x_s), w), (S, C, K, N_c, m)

    @property
    def steps(self) -> int:
        return self.paths.shape[2]

    def update(self, index: torch.Tensor, paths: torch.Tensor) -> None:
        """New episodes of the constraint states ``index`` (c,): their successors (S, c, K', n), K' >= K."""
        self.paths[:, index] = paths[:, :, : self.steps]

    def astype(self, dtype: torch.dtype) -> Continuation:
        """This continuation, frozen as it is, in ``dtype`` (the PIM's float32 screen)."""
        out = Continuation(self.paths.to(dtype))
        out.u_ref = None if self.u_ref is None else self.u_ref.to(dtype)
        out.slopes = None if self.slopes is None else self.slopes.to(dtype)
        return out

    @torch.no_grad()
    def freeze(self, net: nn.Module, actor: nn.Module, advs: list[nn.Module]) -> None:
        """u_i and the network's slopes along the paths, for the next PIM."""
        S, C, K, n = self.paths.shape
        x = self.paths.reshape(S * C * K, n)
        u = actor(x)
        w = torch.cat([adv(x[i * C * K : (i + 1) * C * K]) for i, adv in enumerate(advs)])
        self.u_ref = u.reshape(S, C, K, -1)
        self.slopes = net.sequence_slopes(x, u, w).to(x.dtype).reshape(S, C, K, -1, u.shape[-1])

    def safe_cost(
        self, net: nn.Module, actor: nn.Module, x0: torch.Tensor, advs: list[nn.Module], index: torch.Tensor | None
    ) -> torch.Tensor:
        """J_c' of (C1) at the constraint states x0 (``index`` of them, or all: None), max over the adversaries,
        differentiable in the actor. (c,)."""
        paths, u_ref, slopes = self.paths, self.u_ref, self.slopes
        if index is not None:
            paths, u_ref, slopes = paths[:, index], u_ref[:, index], slopes[:, index]
        S, c, K, n = paths.shape
        du = actor(paths.reshape(S * c * K, n)).reshape(S, c, K, -1) - u_ref  # u'(x_s) - u_i(x_s)
        N = slopes.shape[3]
        effect = (slopes * du.unsqueeze(3)).sum(-1)  # (S, c, K, N): successor s's effect on its own sequence
        effect = effect.to(net.scale.dtype)  # in the network's precision: at u' = u_i exactly its own J_c
        h0, u0 = net.box.h(x0).to(effect.dtype), actor(x0)
        out = []
        for a, adv in enumerate(advs):
            y = net.head(net.features(x0, u0, adv(x0)))  # (c, N)
            for s in range(1, K + 1):  # (C1): successor s shifts the steps l >= s
                y = y + torch.nn.functional.pad(effect[a, :, s - 1, : N - s], (s, 0))
            out.append(safe_cost(h0, y, net.gamma_c, net.temperature, net.level))  # eq. (64)
        return torch.stack(out).amax(0).to(x0.dtype)
