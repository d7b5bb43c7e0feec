"""Open-loop optimal trajectories through the learner's model from many initial states (beyond the paper).

For each start x_0^b, the inputs u_0..u_{T-1} of

    min_u  sum_{t < T} gamma^t U(x_t, u_t, 0)  +  penalty sum_{t=1..T} relu(h(x_t) - level_b)^2     (eqs. (2)-(3))
    s.t.   |u_t| <= u_max,     x_{t+1} = f(x_t, u_t, 0)

with f the learner's model (eq. (67) model-based, the learned ensemble model-free; never the plant); the state
constraint h(x_t) <= level_b is held by the quadratic penalty. The B problems are solved side by side by a
control-limited iterative LQR (Gauss-Newton DDP, as in Tassa, Mansard & Todorov 2014): each iteration linearises f
along the B trajectories (one batched forward pass, n backward ones), runs the Riccati recursion backwards for all
of them at once,
and tries a few step lengths forwards, each start keeping its own best step, its own Levenberg-Marquardt
regularisation and its own stopping test. A start that has converged leaves the batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from sadp_mf.plants.base import StateBox
from sadp_mf.problem import Utility

STEP_LENGTHS = (1.0, 0.5, 0.2, 0.05)  # tried at once in each forward pass; a start keeps its best
MU_MIN, MU_MAX = 1e-8, 1e8  # the regularisation's range; a start whose step fails once it has reached MU_MAX stops


@dataclass
class Trajectories:
    """Optimal open-loop trajectories from B starts over T steps.

    Attributes:
        x: x_0 .. x_{T-1}, (B, T, n).
        u: u_0 .. u_{T-1}, (B, T, m).
        cost: sum_t gamma^t U_t, (B,).
        max_h: max_{1 <= t <= T} h(x_t), (B,): a little above the start's level where the level binds (by about
            the multiplier / (2 penalty), e.g. 3e-4), more where the problem is infeasible (the penalty then gives
            the trajectory of least violation).
        iterations: iLQR iterations until every start had converged (or the limit).
    """

    x: torch.Tensor
    u: torch.Tensor
    cost: torch.Tensor
    max_h: torch.Tensor
    iterations: int = 0


def _roll(model: nn.Module, x0: torch.Tensor, u: torch.Tensor, w_dim: int) -> torch.Tensor:
    """States under the inputs u (B, T, m) with w = 0: x_0 .. x_T, (B, T + 1, n)."""
    calm = torch.zeros(x0.shape[0], w_dim, dtype=x0.dtype)
    xs = [x0]
    for t in range(u.shape[1]):
        xs.append(model(xs[-1], u[:, t], calm))
    return torch.stack(xs, 1)


class _Problem:
    """The objective of the module docstring and its derivatives along trajectories, for any subset of starts."""

    def __init__(self, model, utility, box, gamma, u_bound, w_dim, penalty, T, dtype):
        self.model, self.utility, self.box = model, utility, box
        self.u_bound, self.w_dim, self.penalty = u_bound, w_dim, penalty
        self.discount = gamma ** torch.arange(T, dtype=dtype)

    def cost(self, x: torch.Tensor, u: torch.Tensor, level: torch.Tensor):
        """x (N, T+1, n), u (N, T, m), level (N,) -> penalised objective (N,), discounted cost (N,), h(x_1..x_T)."""
        N, T = u.shape[:2]
        calm = torch.zeros(N * T, self.w_dim, dtype=x.dtype)
        U = self.utility(x[:, :T].reshape(N * T, -1), u.reshape(N * T, -1), calm).reshape(N, T)  # eq. (3)
        h = self.box.h(x[:, 1:])
        c = U @ self.discount  # eq. (2), discounted
        return c + self.penalty * (torch.relu(h - level[:, None]) ** 2).sum(1), c, h

    def expansion(self, x: torch.Tensor, u: torch.Tensor, level: torch.Tensor):
        """The LQ model along (x, u): f's Jacobians A (N, T, n, n), B (N, T, n, m); the objective's gradients
        l_x (N, T+1, n), l_u (N, T, m) and Gauss-Newton Hessians l_xx (N, T+1, n, n), l_uu (N, T, m, m),
        l_ux (N, T, m, n) (U's exact, the penalty's as 2 penalty grad h grad h' where it is active)."""
        N, T = u.shape[:2]
        n, m = x.shape[-1], u.shape[-1]
        xf = x[:, :T].reshape(N * T, n).detach().requires_grad_()
        uf = u.reshape(N * T, m).detach().requires_grad_()
        y = self.model(xf, uf, torch.zeros(N * T, self.w_dim, dtype=x.dtype))
        rows = [torch.autograd.grad(y[:, j].sum(), (xf, uf), retain_graph=j < n - 1) for j in range(n)]
        # row j of every sample's Jacobian at once: the model maps each sample on its own (no batch coupling)
        A = torch.stack([g[0] for g in rows], 1).reshape(N, T, n, n)
        B = torch.stack([g[1] for g in rows], 1).reshape(N, T, n, m)
        # U's derivatives (discounted), exact: U is a function of one (x_t, u_t) at a time
        calm = torch.zeros(self.w_dim, dtype=x.dtype)

        def stage(z: torch.Tensor) -> torch.Tensor:
            return self.utility(z[:n], z[n:], calm)

        z = torch.cat([x[:, :T].reshape(N * T, n), u.reshape(N * T, m)], -1).detach()
        grad = torch.func.vmap(torch.func.grad(stage))(z).reshape(N, T, n + m)
        hess = torch.func.vmap(torch.func.hessian(stage))(z).reshape(N, T, n + m, n + m)
        d = self.discount[None, :, None]
        lx = torch.zeros(N, T + 1, n, dtype=x.dtype)
        lxx = torch.zeros(N, T + 1, n, n, dtype=x.dtype)
        lx[:, :T] = grad[..., :n] * d
        lxx[:, :T] = hess[..., :n, :n] * d[..., None]
        lu, luu, lux = grad[..., n:] * d, hess[..., n:, n:] * d[..., None], hess[..., n:, :n] * d[..., None]
        # the penalty on h(x_1) .. h(x_T)
        xs = x[:, 1:].detach().requires_grad_()
        h = self.box.h(xs)
        (gh,) = torch.autograd.grad(h.sum(), xs)
        excess = torch.relu(h.detach() - level[:, None])
        lx[:, 1:] += (2 * self.penalty * excess)[..., None] * gh
        on = (2 * self.penalty * (excess > 0).to(x.dtype))[..., None, None]
        lxx[:, 1:] += on * gh[..., :, None] * gh[..., None, :]
        return A, B, lx, lxx, lu, luu, lux


def _backward(A, B, lx, lxx, lu, luu, lux, u, u_bound, mu):
    """The Riccati recursion of control-limited DDP over all starts at once, in float64: the feedforward steps
    k (N, T, m) and gains K (N, T, m, n). The regularisation mu (N,) is added to V_xx (so that it acts in the state's
    units, whatever the input's scale). A step that would take an input beyond its bound is clamped there and that
    input gets no feedback (the box QP's solution for m = 1, the case ``optimal_trajectories`` accepts). Also returns
    the decrease the LQ model predicts for the full step, (N,)."""
    f64 = torch.float64
    A, B, lx, lxx, lu, luu, lux, u = (z.to(f64) for z in (A, B, lx, lxx, lu, luu, lux, u))
    ub, mu = u_bound.to(f64), mu.to(f64)
    N, T, n, m = B.shape
    eye = torch.eye(n, dtype=f64)
    k = torch.empty(N, T, m, dtype=f64)
    K = torch.empty(N, T, m, n, dtype=f64)
    Vx, Vxx = lx[:, T], lxx[:, T]
    predicted = torch.zeros(N, dtype=f64)
    for t in range(T - 1, -1, -1):
        At, Bt = A[:, t], B[:, t]
        AT, BT = At.transpose(1, 2), Bt.transpose(1, 2)
        Qx = lx[:, t] + (AT @ Vx[..., None])[..., 0]
        Qu = lu[:, t] + (BT @ Vx[..., None])[..., 0]
        Qxx = lxx[:, t] + AT @ Vxx @ At
        Quu = luu[:, t] + BT @ Vxx @ Bt
        Qux = lux[:, t] + BT @ Vxx @ At
        Vreg = Vxx + mu[:, None, None] * eye
        Quu_r = luu[:, t] + BT @ Vreg @ Bt + 1e-12 * torch.eye(m, dtype=f64)
        Qux_r = lux[:, t] + BT @ Vreg @ At
        chol = torch.linalg.cholesky(Quu_r)
        newton = -torch.cholesky_solve(Qu[..., None], chol)[..., 0]
        kt = torch.maximum(torch.minimum(newton, ub - u[:, t]), -ub - u[:, t])  # |u + k| <= u_max
        free = (kt == newton).to(f64)  # the inputs the bound does not hold
        Kt = -torch.cholesky_solve(Qux_r, chol) * free[..., None]
        k[:, t], K[:, t] = kt, Kt
        predicted -= (kt * Qu).sum(-1) + 0.5 * (kt[:, None] @ Quu @ kt[..., None])[:, 0, 0]
        KT = Kt.transpose(1, 2)
        Vx = Qx + (KT @ (Quu @ kt[..., None] + Qu[..., None]))[..., 0] + (Qux.transpose(1, 2) @ kt[..., None])[..., 0]
        Vxx = Qxx + KT @ Quu @ Kt + KT @ Qux + Qux.transpose(1, 2) @ Kt
        Vxx = 0.5 * (Vxx + Vxx.transpose(1, 2))
    return k, K, predicted


def _forward(problem: _Problem, x0, x, u, k, K, level):
    """Roll u + alpha k + K (x' - x) from x0 for every step length alpha of STEP_LENGTHS at once. Returns for each
    start its best (objective (N,), x (N, T+1, n), u (N, T, m))."""
    N, T = u.shape[:2]
    a = torch.tensor(STEP_LENGTHS, dtype=u.dtype).repeat_interleave(N)[:, None]  # alpha-major, (S N, 1)
    S = len(STEP_LENGTHS)
    xr, ur, kr, Kr = x.repeat(S, 1, 1), u.repeat(S, 1, 1), k.repeat(S, 1, 1), K.repeat(S, 1, 1, 1)
    calm = torch.zeros(S * N, problem.w_dim, dtype=u.dtype)
    xn, xs, us = x0.repeat(S, 1), [x0.repeat(S, 1)], []
    for t in range(T):
        ut = ur[:, t] + a * kr[:, t] + (Kr[:, t] @ (xn - xr[:, t])[..., None])[..., 0]
        ut = torch.maximum(torch.minimum(ut, problem.u_bound), -problem.u_bound)
        xn = problem.model(xn, ut, calm)
        us.append(ut)
        xs.append(xn)
    xc, uc = torch.stack(xs, 1), torch.stack(us, 1)
    J = problem.cost(xc, uc, level.repeat(S))[0].reshape(S, N)
    best = J.argmin(0)
    pick = best * N + torch.arange(N)
    return J.gather(0, best[None])[0], xc[pick], uc[pick]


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
    rtol: float = 1e-6,
) -> Trajectories:
    """Solve the module docstring's problems from the starts ``x0`` (B, n), warm-started at ``u_init`` (B, T, 1)
    (clamped to the bound), each start with its own ``level`` (B,) (h units, <= 0 inside the box), by at most
    ``iterations`` iLQR iterations. A start has converged when its step lowers its objective by less than ``rtol``
    relative, or fails where the LQ model predicts less than that or at the largest regularisation. ``u_bound``
    (m,), ``w_dim`` the disturbance's dimension (w = 0). ``model`` must map each sample on its own (its Jacobians
    are taken for the whole batch at once). Runs in x0's dtype (the backward recursion in float64);
    returns detached tensors."""
    B, T, m = u_init.shape
    if m != 1:  # clamping the Newton step solves the box QP for one input only (more: a projected Newton QP)
        raise ValueError(f"optimal_trajectories: one input only (m = 1), got m = {m}")
    problem = _Problem(model, utility, box, gamma, u_bound, w_dim, penalty, T, x0.dtype)
    with torch.no_grad():
        u = torch.maximum(torch.minimum(u_init, u_bound), -u_bound)
        x = _roll(model, x0, u, w_dim)
        J = problem.cost(x, u, level)[0]
    mu = torch.full((B,), 1e-6, dtype=torch.float64)
    live = torch.ones(B, dtype=torch.bool)
    done = 0
    while done < iterations and live.any():
        done += 1
        i = live.nonzero()[:, 0]
        k, K, predicted = _backward(*problem.expansion(x[i], u[i], level[i]), u[i], u_bound, mu[i])
        with torch.no_grad():
            Jn, xn, un = _forward(problem, x0[i], x[i], u[i], k.to(x.dtype), K.to(x.dtype), level[i])
            better = Jn < J[i]
            x[i] = torch.where(better[:, None, None], xn, x[i])
            u[i] = torch.where(better[:, None, None], un, u[i])
            small = (J[i] - Jn) <= rtol * J[i].abs()
            gain = predicted.to(J.dtype)
            flat = (gain >= 0) & (gain <= rtol * J[i].abs())  # the LQ model sees nothing left to gain
            J[i] = torch.where(better, Jn, J[i])
            mu[i] = torch.where(better, mu[i] / 3, mu[i] * 10).clamp(MU_MIN, MU_MAX)
            live[i] = ~((better & small) | (~better & (flat | (mu[i] >= MU_MAX))))
    with torch.no_grad():
        _, cost, h = problem.cost(x, u, level)
    return Trajectories(x=x[:, :T], u=u, cost=cost, max_h=h.amax(1), iterations=done)
