"""Discounted LQR, shared by the MPC terminal cost, the initial admissible policy and the PEV test oracle."""

from __future__ import annotations

import numpy as np
import scipy.linalg


def discounted_lqr(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, gamma: float
) -> tuple[np.ndarray, np.ndarray]:
    """Discounted LQR: min sum_t gamma^t (x'Qx + u'Ru) subject to x_{t+1} = A x + B u.

    Solves the discounted Riccati equation
    P = Q + gamma A'PA - gamma^2 A'PB (R + gamma B'PB)^-1 B'PA
    as the ordinary DARE of the sqrt(gamma)-scaled pair (sqrt(gamma) A, sqrt(gamma) B).

    Args:
        A: (n, n), B: (n, m), Q: (n, n), R: (m, m), gamma in (0, 1].

    Returns:
        P: (n, n) symmetric positive definite value matrix, V(x) = x'Px;
        K: (m, n) gain of the optimal policy u = -K x, K = gamma (R + gamma B'PB)^-1 B'PA.
    """
    s = np.sqrt(gamma)
    P = scipy.linalg.solve_discrete_are(s * A, s * B, Q, R)
    P = 0.5 * (P + P.T)
    K = gamma * np.linalg.solve(R + gamma * B.T @ P @ B, B.T @ P @ A)
    return P, K
