"""The open-loop optimal trajectories (sadp/trajectories.py) against analytic answers: the finite-horizon discounted
LQR where the box is far (reached in the few iterations Newton's method needs on a quadratic), the box's level
kept where it binds, and a binding input bound against scipy's L-BFGS-B on the same problem."""

import numpy as np
import pytest
import torch
from scipy.optimize import minimize
from torch import nn

from sadp_mf.plants.base import StateBox
from sadp_mf.problem import Utility
from sadp_mf.sadp.trajectories import optimal_trajectories

A = torch.tensor([[1.0, 0.1], [0.0, 0.9]], dtype=torch.float64)
Bu = torch.tensor([[0.0], [0.1]], dtype=torch.float64)


class Linear(nn.Module):
    """x' = A x + B u (w ignored)."""

    def forward(self, x, u, w):
        return x @ A.T + u @ Bu.T


def riccati_cost(x0: np.ndarray, q, r, gamma: float, T: int) -> np.ndarray:
    """min sum_{t<T} gamma^t (x'Qx + u'Ru) by the backward Riccati recursion with the discount: x0' P_0 x0."""
    a, b = A.numpy() * np.sqrt(gamma), Bu.numpy() * np.sqrt(gamma)  # the discount folded into the dynamics
    Q, R, P = np.diag(q), np.diag(r), np.zeros((2, 2))
    for _ in range(T):
        K = np.linalg.solve(R + b.T @ P @ b, b.T @ P @ a)
        P = Q + a.T @ P @ (a - b @ K)
    return np.einsum("bi,ij,bj->b", x0, P, x0)


def solve(box: StateBox, x0: torch.Tensor, level: float, u_bound: float = 10.0, T: int = 40):
    return optimal_trajectories(
        Linear(), Utility(q=(1.0, 0.5), r=(1.0,), beta=0.0, box=box), box, x0,
        torch.zeros(x0.shape[0], T, 1, dtype=x0.dtype),
        torch.full((x0.shape[0],), level, dtype=x0.dtype),
        gamma=0.95, u_bound=torch.tensor([u_bound], dtype=x0.dtype), w_dim=1, iterations=150, penalty=1e4,
    )  # fmt: skip


def test_far_box_gives_the_discounted_lqr_cost():
    x0 = torch.tensor([[1.0, 0.0], [0.5, -1.0], [-0.3, 0.8]], dtype=torch.float64)
    traj = solve(StateBox(hard_index=(0,), hard_bound=(100.0,)), x0, level=0.0)
    expected = riccati_cost(x0.numpy(), (1.0, 0.5), (1.0,), 0.95, 40)
    assert traj.cost.numpy() == pytest.approx(expected, rel=1e-6)
    assert traj.iterations <= 3  # a quadratic problem: one Newton step, one to see that nothing is left
    assert traj.x.shape == (3, 40, 2) and traj.u.shape == (3, 40, 1)
    assert torch.all(traj.max_h < 0)


def test_binding_box_is_kept_at_each_starts_level():
    # moving fast towards the bound: the free optimum overshoots it, a constrained one brakes earlier
    x0 = torch.tensor([[0.2, 1.0], [-0.2, -1.0]], dtype=torch.float64)
    box = StateBox(hard_index=(0,), hard_bound=(0.6,))
    free = solve(StateBox(hard_index=(0,), hard_bound=(100.0,)), x0, level=0.0)
    assert torch.all(box.h(free.x).amax(1) > 0.05)  # the unconstrained optimum leaves the box: the box binds
    for level in (0.0, -0.05):
        traj = solve(box, x0, level=level)
        assert torch.all(traj.max_h <= level + 2e-3), (level, traj.max_h)
        assert torch.all(traj.max_h >= level - 2e-2)  # the constraint is active: riding it, not far inside
        assert torch.all(traj.cost > free.cost)


def test_binding_input_bound_matches_lbfgsb():
    # far from the origin with |u| <= 0.5 the first inputs saturate; the box is far
    x0 = torch.tensor([[3.0, 1.0], [-2.0, 2.0]], dtype=torch.float64)
    box, T = StateBox(hard_index=(0,), hard_bound=(100.0,)), 40
    traj = solve(box, x0, level=0.0, u_bound=0.5, T=T)
    assert torch.all(traj.u.abs() <= 0.5 + 1e-12)
    assert torch.any(traj.u.abs() > 0.5 - 1e-9)  # the bound binds
    a, b, disc = A.numpy(), Bu.numpy()[:, 0], 0.95 ** np.arange(T)

    def cost_and_grad(u: np.ndarray, x: np.ndarray):
        xs = [x]
        for t in range(T - 1):
            xs.append(a @ xs[-1] + b * u[t])
        xs = np.array(xs)
        lam, grad = np.zeros(2), np.zeros(T)  # the adjoint recursion of sum_t disc_t (x'Qx + u^2)
        for t in range(T - 1, -1, -1):
            grad[t] = disc[t] * 2 * u[t] + (b @ lam if t < T - 1 else 0.0)
            lam = disc[t] * 2 * np.array([1.0, 0.5]) * xs[t] + (a.T @ lam if t < T - 1 else 0.0)
        return float(disc @ ((xs**2) @ np.array([1.0, 0.5]) + u**2)), grad

    for i in range(2):
        ref = minimize(cost_and_grad, np.zeros(T), args=(x0[i].numpy(),), jac=True, method="L-BFGS-B",
                       bounds=[(-0.5, 0.5)] * T, options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 5000})  # fmt: skip
        assert float(traj.cost[i]) == pytest.approx(ref.fun, rel=1e-6)


def test_more_than_one_input_is_refused():
    # the clamped Newton step solves the box QP for one input only
    box = StateBox(hard_index=(0,), hard_bound=(1.0,))
    x0 = torch.zeros(2, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="one input only"):
        optimal_trajectories(
            Linear(), Utility(q=(1.0, 0.5), r=(1.0, 1.0), beta=0.0, box=box), box, x0,
            torch.zeros(2, 10, 2, dtype=torch.float64), torch.zeros(2, dtype=torch.float64),
            gamma=0.95, u_bound=torch.tensor([1.0, 1.0], dtype=torch.float64), w_dim=1, iterations=5, penalty=1e4,
        )  # fmt: skip
