"""The control problem built from a config: the utility eq. (3), the state box h(x) <= 0, the set Omega.

Sign conventions (see the package docstring): U is minimised by the controller and maximised by the disturbance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from sadp_mf.config import ProblemConfig
from sadp_mf.plants.base import StateBox


@dataclass(frozen=True)
class Utility:
    """U(x, u, w) = x'Qx + u'Ru - beta w'w (eq. 3), plus the penalties of soft state constraints.

    Q, R are diagonal (the paper's case). Works on numpy arrays and torch tensors alike.
    """

    q: tuple[float, ...]
    r: tuple[float, ...]
    beta: float
    box: StateBox

    def __call__(self, x, u, w):
        """x: (..., n), u: (..., m), w: (..., k) -> U: (...,)."""
        if isinstance(x, torch.Tensor):
            q = torch.as_tensor(self.q, dtype=x.dtype)
            r = torch.as_tensor(self.r, dtype=x.dtype)
        else:
            q, r = np.asarray(self.q), np.asarray(self.r)
        U = (q * x * x).sum(-1) + (r * u * u).sum(-1) - self.beta * (w * w).sum(-1)  # eq. (3)
        if self.box.soft_index:
            U = U + self.box.soft_penalty(x)
        return U


def make_box(problem: ProblemConfig) -> StateBox:
    """The state box of ``problem.state_constraints`` (hard ones enter h, soft ones the utility)."""
    hard = [c for c in problem.state_constraints if c.kind == "hard"]
    soft = [c for c in problem.state_constraints if c.kind == "soft"]
    return StateBox(
        hard_index=tuple(c.index for c in hard),
        hard_bound=tuple(c.bound for c in hard),
        soft_index=tuple(c.index for c in soft),
        soft_bound=tuple(c.bound for c in soft),
        soft_weight=tuple(c.weight for c in soft),
    )


def make_utility(problem: ProblemConfig) -> Utility:
    """The utility eq. (3) of ``problem.Q``, ``R`` and ``beta``, with the penalties of its soft state constraints."""
    return Utility(q=tuple(problem.Q), r=tuple(problem.R), beta=problem.beta, box=make_box(problem))


def sample_omega(problem: ProblemConfig, n: int, rng: np.random.Generator) -> np.ndarray:
    """n states drawn uniformly in the box Omega [problem.omega_low, problem.omega_high]. Returns (n, state_dim)."""
    lo, hi = np.asarray(problem.omega_low), np.asarray(problem.omega_high)
    return rng.uniform(lo, hi, size=(n, len(lo)))
