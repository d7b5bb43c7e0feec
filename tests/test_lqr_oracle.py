"""Algorithm 1 against its analytic answer: on the linear part of eq. (67), with the box far away and no
disturbance player, the discounted LQR is the optimum; the policy iteration (PEV, the trust-region PIM, the
Newton step length) must converge to its gain and its critic to x'Px.

The critic is a quadratic form here (no hidden layer on the quadratic features), a class that holds the answer:
what is tested is the policy iteration, not an approximator's error."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from sadp_mf.config import load_config
from sadp_mf.lqr import discounted_lqr
from sadp_mf.plants.auv_model import linearisation
from sadp_mf.sadp.algorithm import SADP

from .conftest import ROOT

pytestmark = pytest.mark.slow  # a policy iteration of 30 steps

A, B, E = linearisation()


class LinearPlant(torch.nn.Module):
    """x' = A x + B u + E w: (N, 2), (N, 1), (N, 1) -> (N, 2)."""

    def forward(self, x, u, w):
        return x @ torch.as_tensor(A.T) + u @ torch.as_tensor(B.T) + w @ torch.as_tensor(E.T)


FAR = "[{name: psi, index: 0, bound: 10.0, kind: hard}, {name: r, index: 1, bound: 10.0, kind: hard}]"


def _learner(newton: bool, method: str = "trust_region") -> SADP:
    cfg = load_config(
        ROOT / "experiments" / "auv_model_based.yaml",
        [
            f"problem.state_constraints={FAR}",  # the box far away: the constraint never binds
            "problem.omega_max=1e-9",  # no disturbance player to speak of
            "networks.critic=[]",  # V a quadratic form of (x, u, w)
            "training.initial_gain=[[0.9, 2.4]]",  # three times the LQR gain: a brake to relax
            "training.constraint_pool=64",
            "training.threads=1",
            "training.batch=1024",  # a quarter of the file's: gain within 0.8 / 0.5 %, 39 s for both against 61 s
            f"pim.newton={str(newton).lower()}",
            f"pim.method={method}",
            *(["networks.actor=[16]"] if method == "trust_region" else []),  # the trust region's oracle as it was
        ],
    )
    g = torch.Generator().manual_seed(0)
    M = 8192  # D_M: uniform states and inputs over Omega and the input bound, through the linear plant
    x = (torch.rand(M, 2, generator=g, dtype=torch.float64) * 2 - 1) * 0.348
    u = (torch.rand(M, 1, generator=g, dtype=torch.float64) * 2 - 1) * 0.79
    w = torch.zeros(M, 1, dtype=torch.float64)
    U = x**2 @ torch.tensor(cfg.problem.Q, dtype=torch.float64) + (u**2).sum(-1)
    data = TensorDict(
        {"x": x, "u": u, "w": w, "U": U, "x_next": LinearPlant()(x, u, w), "h_next": torch.zeros(M)}, batch_size=[M]
    )
    learner = SADP(cfg, data, dynamics=LinearPlant())
    learner.initialise()
    return learner


def _gain(actor) -> np.ndarray:
    """-du/dx at the origin, (2,)."""
    jac = torch.autograd.functional.jacobian(actor, torch.zeros(1, 2, dtype=torch.float64))
    return -jac.reshape(2).numpy()


@pytest.mark.parametrize(
    "method, iterations", [("trust_region", 30), ("lagrangian", 30)]
)  # the paper's PIM with the Newton length; the model-based file's (its actor, its Adam steps)
def test_policy_iteration_converges_to_the_discounted_lqr(method, iterations):
    torch.set_num_threads(1)
    learner = _learner(newton=True, method=method)
    cfg = learner.cfg
    P, K = discounted_lqr(A, B, np.diag(cfg.problem.Q), np.diag(cfg.problem.R), cfg.problem.gamma)
    for _ in range(iterations):
        learner.step()
    np.testing.assert_allclose(_gain(learner.actor), K[0], rtol=0.02)
    g = torch.Generator().manual_seed(1)
    x = (torch.rand(512, 2, generator=g, dtype=torch.float64) * 2 - 1) * 0.25
    x = x[x.norm(dim=-1) > 0.1]  # relative errors away from V = 0 (the form's constant is ~1e-4)
    with torch.no_grad():
        v = learner.critic(x, learner.actor(x), torch.zeros(x.shape[0], 1, dtype=torch.float64))
    v_star = ((x @ torch.as_tensor(P)) * x).sum(-1)
    assert float(((v - v_star).abs() / v_star).max()) < 0.02
