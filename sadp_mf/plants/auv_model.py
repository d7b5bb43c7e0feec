"""The analytic discrete model of the AUV, eq. (67): the model of the model-based mode.

    psi_{t+1} = psi_t + 0.2 r_t
    r_{t+1}   = 0.958 r_t - 0.0316 r_t |r_t| + 0.0216 u_t + 0.01 w_t

These are the paper's printed coefficients (explicit Euler of eq. (66) with Delta_t = 0.2 s), kept as the paper
states them: they are the *model* the model-based learner trusts, not the plant, which lives in the MJCF.
(Euler of Table 1 gives 0.0140 for the disturbance gain; the paper prints 0.01.)
Batched and differentiable: works on torch tensors (autograd) and numpy arrays.
"""

from __future__ import annotations

import numpy as np
import torch

A_PSI_R = 0.2  # eq. (67): psi gain of r
A_R = 0.958  # eq. (67): linear decay of r
A_RR = -0.0316  # eq. (67): quadratic damping of r
B_U = 0.0216  # eq. (67): rudder gain
B_W = 0.01  # eq. (67): disturbance gain


def eq67(x, u, w):
    """One step of eq. (67). x: (..., 2), u: (..., 1), w: (..., 1) -> x_next: (..., 2); tensors or arrays."""
    psi, r = x[..., 0:1], x[..., 1:2]
    psi_next = psi + A_PSI_R * r  # eq. (67), first row
    r_next = A_R * r + A_RR * r * abs(r) + B_U * u + B_W * w  # eq. (67), second row
    if isinstance(x, torch.Tensor):
        return torch.cat([psi_next, r_next], dim=-1)
    return np.concatenate([psi_next, r_next], axis=-1)


def linearisation() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A, B, E of eq. (67) linearised at the origin: x_{t+1} = A x + B u + E w."""
    A = np.array([[1.0, A_PSI_R], [0.0, A_R]])
    B = np.array([[0.0], [B_U]])
    E = np.array([[0.0], [B_W]])
    return A, B, E


class AnalyticModel(torch.nn.Module):
    """Eq. (67) as a dynamics module with the same call signature as the learned model."""

    name = "eq. (67)"

    @staticmethod
    def linearisation() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A, B, E of eq. (67) at the origin (the module's ``linearisation``)."""
        return linearisation()

    def forward(self, x: torch.Tensor, u: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        return eq67(x, u, w)
