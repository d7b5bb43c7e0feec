"""The initial admissible (stabilising and safe) policy of Algorithm 1.

A given gain (``training.initial_gain``, an operator's brake; the Monte-Carlo-return mode has no model) is used as
it is. Otherwise it is obtained, in both modes without the plant: a linear model x_{t+1} = A x + B u + E w is taken
from the mode's knowledge (model-free: least squares on the D_M transitions inside the box; model-based: eq. (67)
linearised at the origin), a discounted LQR gain K is computed for it with the state weight Q scaled up by
``training.initial_q_scale`` (so that it brakes early and stays well inside the box), and the actor is fitted by
regression to the saturated law u = clip(-K x, -u_bar, u_bar) on buffer states inside the box. Its safety is then
measured, not assumed: the J_c of the first PI iteration reports how many states it keeps safe.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict
from torch import nn

from sadp_mf.config import ProblemConfig, TrainingConfig
from sadp_mf.lqr import discounted_lqr
from sadp_mf.plants.base import StateBox


def identify_linear(data: TensorDict, box: StateBox) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares A, B, E from the transitions of D_M whose start state is inside the box."""
    x, u, w, xn = (data[k].numpy() for k in ("x", "u", "w", "x_next"))
    inside = box.h(x) <= 0
    Z = np.concatenate([x[inside], u[inside], w[inside]], 1)
    theta, *_ = np.linalg.lstsq(Z, xn[inside], rcond=None)
    n, m = x.shape[1], u.shape[1]
    G = theta.T  # (n, n + m + k)
    return G[:, :n], G[:, n : n + m], G[:, n + m :]


def initial_gain(
    training: TrainingConfig, problem: ProblemConfig, data: TensorDict, box: StateBox, given=None
) -> np.ndarray:
    """K of the initial saturated LQR law, (m, n): training.initial_gain as given if set (no model used); else the
    discounted LQR (problem.Q times training.initial_q_scale, problem.R, gamma) of the ``given`` model's
    linearisation (model-based, ``given.linearisation()``) or of the linear model least squares fit to D_M."""
    if training.initial_gain is not None:
        return np.asarray(training.initial_gain, dtype=np.float64)
    A, B, _ = given.linearisation() if given is not None else identify_linear(data, box)
    Q = np.diag(problem.Q) * training.initial_q_scale
    _, K = discounted_lqr(A, B, Q, np.diag(problem.R), problem.gamma)
    return K


def fit_initial_actor(
    actor: nn.Module, K: np.ndarray, states: torch.Tensor, bound: torch.Tensor, steps: int, gen: torch.Generator
) -> float:
    """Fit the actor to u = u_bar tanh(-K x / u_bar), a smooth saturation of the LQR law.

    The regression is on the actor's pre-saturation output (-K x / u_bar, unbounded), so that states where the
    law saturates sit deep in the tanh: there u has almost no sensitivity to the weights, and later PIM steps
    cannot loosen the full braking that keeps those states safe. Returns the RMS error of u (rad).
    """
    Kt = torch.as_tensor(K, dtype=states.dtype)
    pre = -(states @ Kt.T) / bound
    target = bound * torch.tanh(pre)
    opt = torch.optim.Adam(actor.parameters(), lr=1e-2, fused=True)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(steps):
        idx = torch.randint(states.shape[0], (min(1024, states.shape[0]),), generator=gen)
        loss = ((actor.preactivation(states[idx]) - pre[idx]) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        return float(((actor(states) - target) ** 2).mean().sqrt())
