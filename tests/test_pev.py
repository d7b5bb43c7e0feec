"""PEV against an analytic oracle: the value of a linear policy on a linear plant is the discounted Lyapunov
solution x'Px; the multi-step target (40) and Monte Carlo both recover it."""

import numpy as np
import pytest
import scipy.linalg
import torch
from torch import nn

from sadp_mf.nets import Critic
from sadp_mf.plants.auv_model import linearisation
from sadp_mf.plants.base import StateBox
from sadp_mf.problem import Utility
from sadp_mf.sadp.pev import evaluate_policy
from sadp_mf.sadp.rollout import ModelSource, rollout_targets

GAMMA = 0.95
A, B, _ = linearisation()
K = np.array([[0.6, 1.9]])
Q, R = np.diag([0.5, 1.0]), np.eye(1)


class Linear(nn.Module):
    def __init__(self, M):
        super().__init__()
        self.register_buffer("M", torch.as_tensor(M, dtype=torch.float64))

    def forward(self, x, *args):
        if args:  # dynamics x' = A x + B u
            return x @ self.M.T + args[0] @ torch.as_tensor(B.T)
        return x @ self.M.T


class Zero(nn.Module):
    def forward(self, x):
        return torch.zeros(x.shape[0], 1, dtype=x.dtype)


def lyapunov_value():
    Acl = A - B @ K
    # P = Q + K'RK + gamma Acl' P Acl
    return scipy.linalg.solve_discrete_lyapunov(np.sqrt(GAMMA) * Acl.T, Q + K.T @ R @ K)


@pytest.mark.slow  # fits a critic
@pytest.mark.parametrize("n_p, mc", [(20, False), (200, True)])
def test_pev_recovers_the_lqr_value_of_a_linear_policy(n_p, mc):
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    P = lyapunov_value()
    actor, dist, model = Linear(-K), Zero(), Linear(A)
    box = StateBox(hard_index=(0, 1), hard_bound=(0.348, 0.348))
    util = Utility(q=(0.5, 1.0), r=(1.0,), beta=0.014, box=box)
    x0 = (torch.rand(4096, 2, generator=gen, dtype=torch.float64) * 2 - 1) * 0.3
    u0 = actor(x0) + 0.05 * torch.randn(4096, 1, generator=gen, dtype=torch.float64)
    w0 = torch.zeros(4096, 1, dtype=torch.float64)
    roll = rollout_targets(
        ModelSource(model),
        x0,
        u0,
        w0,
        None,
        actor=actor,
        disturbance=dist,
        utility=util,
        box=box,
        gamma=GAMMA,
        n_p=n_p,
        n_c=5,
        monte_carlo=mc,
    )
    critic = Critic(torch.tensor([0.348, 0.348, 0.79, 0.05]), [16], "tanh", "quadratic").double()
    opt = torch.optim.Adam(critic.parameters(), lr=5e-3)
    for _ in range(4):
        evaluate_policy(
            critic,
            opt,
            roll,
            actor=actor,
            disturbance=dist,
            gamma=GAMMA,
            n_p=n_p,
            eps=1e-9,
            max_iters=10,
            steps_per_iter=100,
            minibatch=1024,
            gen=gen,
        )
    xt = (torch.rand(512, 2, generator=gen, dtype=torch.float64) * 2 - 1) * 0.25
    with torch.no_grad():
        v = critic(xt, actor(xt), torch.zeros(512, 1, dtype=torch.float64)).numpy()
    exact = np.einsum("bi,ij,bj->b", xt.numpy(), P, xt.numpy())
    rel = np.abs(v - exact).mean() / exact.mean()
    assert rel < 0.03, rel
