"""The CBF-shaped safe cost J_c (eqs. 10-12) in a form for which J_c <= 0 means no step of the horizon leaves
the box.

The paper's plain sum (11) of h over the horizon can be <= 0 while one step is > 0 (deep-inside steps offset a
violating one). We use instead the unrolled CBF condition (10), h(x_{t+l}) <= (1 - gamma_c)^l h(x_t), aggregated
by a log-sum-exp that bounds the max from above:

    J_c(x_t) = tau * log sum_{l=1..N_c} exp( (h(x_{t+l}) - (1 - gamma_c)^l h(x_t)) / tau )
             >= max_l [ h(x_{t+l}) - (1 - gamma_c)^l h(x_t) ].

So J_c <= 0 implies h(x_{t+l}) <= (1 - gamma_c)^l h(x_t) for every l, and, when x_t is in the safe set
(h(x_t) <= 0), h(x_{t+l}) <= 0: no step leaves the box. gamma_c = 1 reduces the condition to h(x_{t+l}) <= 0;
smaller gamma_c asks early steps to keep a margin proportional to the current one (the "conservativeness").
The same bound aggregates J_c over many states into the single PIM constraint c: c <= 0 implies J_c <= 0 at
every state of the set.

A margin (the constraint's tolerance, a level h <= level < 0 inside the box) tightens the box, and the CBF
condition is written for the tightened box: h(x_{t+l}) - level <= (1 - gamma_c)^l (h(x_t) - level), i.e.
J_c(x_t; level) = tau * log sum_l exp((h(x_{t+l}) - (1 - gamma_c)^l (h(x_t) - level)) / tau) <= level. Its states
approach the tightened boundary h = level. Comparing the untightened J_c with a negative level instead,
h(x_{t+l}) <= (1 - gamma_c)^l h(x_t) + level, would stop every approach at h = level / gamma_c (a fixed point of
the first step): with level -0.02 and gamma_c 0.3 at 0.067, 0.023 rad inside the box instead of 0.007, which
costs 4.2 % instead of 1.4 % on the nominal trajectory from x0 (open-loop optima, measured).
"""

from __future__ import annotations

import torch


def cbf_weights(n_c: int, gamma_c: float, dtype=torch.float64) -> torch.Tensor:
    """(1 - gamma_c)^l for l = 1..N_c. Returns (N_c,)."""
    return (1.0 - gamma_c) ** torch.arange(1, n_c + 1, dtype=dtype)


def safe_cost(h0: torch.Tensor, h_seq: torch.Tensor, gamma_c: float, tau: float, level: float = 0.0) -> torch.Tensor:
    """J_c of eqs. (10)-(11) in the max-bounding form above, for the box tightened to h <= level.

    Args:
        h0: h(x_t), (B,).
        h_seq: h(x_{t+1}), ..., h(x_{t+N_c}), (B, N_c).
        gamma_c: conservativeness, in (0, 1].
        tau: log-sum-exp temperature (> 0); the bound exceeds the max by at most tau * log N_c.
        level: the tightened box h <= level that the CBF condition approaches; J_c <= level means every step of
            the horizon has h <= level from a state with h(x_t) <= level, and h <= h(x_t) <= 0 from a state
            between the tightened box and the box (it returns towards the tightened box at the CBF rate).

    Returns:
        J_c, (B,).
    """
    w = cbf_weights(h_seq.shape[-1], gamma_c, h_seq.dtype)
    # eq. (10) unrolled for the tightened box: h_{t+l} - (1 - gamma_c)^l (h_t - level) <= level
    residual = h_seq - w * (h0.unsqueeze(-1) - level)
    return tau * torch.logsumexp(residual / tau, dim=-1)


def smooth_max(values: torch.Tensor, tau: float) -> torch.Tensor:
    """tau * log sum exp(values / tau) >= max(values): the aggregate of J_c over states (eq. 12 as one inequality)."""
    return tau * torch.logsumexp(values / tau, dim=-1)


def forward_slopes(jc: torch.Tensor, step: float | torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """dJ_c/du_0 by forward differences of rollouts laid out (adversary, input move, row): J_c (S, 1 + m, B) where
    move 0 is u_0 and move j its input j moved by ``step`` (a scalar, or signed per row and input, (S * B, m)).

    Returns J_c at u_0 (S * B,), the slopes (S * B, m), adversary-major, and the flat indices of the unmoved rows
    in the (S, 1 + m, B) layout, (S * B,)."""
    S, pairs, B = jc.shape
    slopes = (jc[:, 1:] - jc[:, :1]).permute(0, 2, 1).reshape(S * B, pairs - 1) / step
    rows = (torch.arange(S).unsqueeze(-1) * pairs * B + torch.arange(B)).reshape(-1)
    return jc[:, 0].reshape(-1), slopes, rows
