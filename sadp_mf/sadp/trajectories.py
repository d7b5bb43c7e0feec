"""Open-loop optimal trajectories through the learner's model from many initial states (beyond the paper).

For each start x_0^b, the inputs u_0..u_{T-1} of

    min_u  sum_{t < T} gamma^t U(x_t, u_t, 0)                  (eq. (3), discounted as eq. (2))
    s.t.   h(x_t) <= level_b,  t = 1..T,   |u_t| <= u_max,     x_{t+1} = f(x_t, u_t, 0)

with f the learner's model (eq. (67) model-based, the learned ensemble model-free; never the plant). The input
bound is kept by u = u_max tanh(v); the state constraint by a quadratic penalty. The B problems are independent;
they are solved as one sum by L-BFGS, whose line search then takes one step length for all of them (the batch
is what makes it fast: one model call per time step for every start).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from sadp_mf.plants.base import StateBox
from sadp_mf.problem import Utility


@dataclass
class Trajectories:
    """Optimal open-loop trajectories from B starts over T steps.

    Attributes:
        x: x_0 .. x_{T-1}, (B, T, n).
        u: u_0 .. u_{T-1}, (B, T, m).
        cost: sum_t gamma^t U_t, (B,).
        max_h: max_{1 <= t <= T} h(x_t), (B,): above the start's level where its problem is infeasible (the
            penalty then gives the trajectory of least violation).
    """

    x: torch.Tensor
    u: torch.Tensor
    cost: torch.Tensor
    max_h: torch.Tensor


def _roll(model: nn.Module, x0: torch.Tensor, u: torch.Tensor, w_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """States under the inputs u (B, T, m) with w = 0: x_0 .. x_{T-1} (B, T, n) and x_T (B, n)."""
    calm = torch.zeros(x0.shape[0], w_dim, dtype=x0.dtype)
    x, xs = x0, []
    for t in range(u.shape[1]):
        xs.append(x)
        x = model(x, u[:, t], calm)
    return torch.stack(xs, 1), x


def optimal_trajectories(
    model: nn.Module,
    utility: Utility,
    box: StateBox,
    x0: torch.Tensor,
    u_init: torch.Tensor,
    level: torch.Tensor,
    *,
    gamma: float,
    u_bound: torch.Tensor,
    w_dim: int,
    iterations: int,
    penalty: float,
) -> Trajectories:
    """Solve the module docstring's problems from the starts ``x0`` (B, n), warm-started at ``u_init`` (B, T, m),
    each start with its own ``level`` (B,) (h units, <= 0 inside the box), by ``iterations`` L-BFGS iterations
    (strong-Wolfe line search) on cost + ``penalty`` * sum relu(h - level)^2. ``u_bound`` (m,), ``w_dim`` the
    disturbance's dimension (w = 0). Runs in x0's dtype; returns detached tensors."""
    B, T = u_init.shape[:2]
    discount = gamma ** torch.arange(T, dtype=x0.dtype)
    calm = torch.zeros(B * T, w_dim, dtype=x0.dtype)
    v = torch.atanh((u_init / u_bound).clamp(-0.999, 0.999)).detach().requires_grad_()

    def parts(v: torch.Tensor):
        u = u_bound * torch.tanh(v)  # |u| <= u_max
        x, x_end = _roll(model, x0, u, w_dim)
        U = utility(x.reshape(B * T, -1), u.reshape(B * T, -1), calm).reshape(B, T)  # eq. (3)
        h = box.h(torch.cat([x[:, 1:], x_end[:, None]], 1))  # h(x_1) .. h(x_T)
        return x, u, discount @ U.T, h  # eq. (2), discounted

    opt = torch.optim.LBFGS([v], lr=1.0, max_iter=iterations, history_size=20, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad(set_to_none=True)
        _, _, cost, h = parts(v)
        loss = cost.sum() + penalty * (torch.relu(h - level[:, None]) ** 2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        x, u, cost, h = parts(v)
    return Trajectories(x=x, u=u, cost=cost, max_h=h.amax(1))
