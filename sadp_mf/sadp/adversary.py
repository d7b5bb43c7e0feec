"""The disturbance policies of the J_c rollouts (eq. 62): J_c is the max over them (the disturbance maximises)."""

from __future__ import annotations

import torch
from torch import nn


class ConstantDisturbance(nn.Module):
    """w(x) = w for every state: a disturbance held at one value. (B, n) -> (B, k)."""

    def __init__(self, w: torch.Tensor):
        super().__init__()
        self.register_buffer("w", w)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.w.expand(x.shape[0], -1)


class Detached(nn.Module):
    """A disturbance policy evaluated without gradient."""

    def __init__(self, fn):
        super().__init__()
        self.fn = fn

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.fn(x)


class Blocks(nn.Module):
    """Several disturbance policies on stacked blocks of B states, one policy per block (rows k B .. (k + 1) B - 1
    get the k-th): S rollouts as one batch of S * B rows. (S * B, n) -> (S * B, k)."""

    def __init__(self, parts: list[nn.Module], block: int):
        super().__init__()
        self.parts, self.block = nn.ModuleList(parts), block

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B = self.block
        return torch.cat([p(x[k * B : (k + 1) * B]) for k, p in enumerate(self.parts)])


def extremes(w_bound: torch.Tensor) -> list[nn.Module]:
    """The disturbance held at +omega_m and at -omega_m. w_bound: (k,)."""
    return [ConstantDisturbance(w_bound), ConstantDisturbance(-w_bound)]


def adversaries(kind: str, actor: nn.Module, disturbance: nn.Module, w_bound: torch.Tensor) -> list[nn.Module]:
    """The adversaries of ``constraint.adversary``, their outputs detached.

    ``extremes`` (default) rolls out twice, with w = +omega_m and w = -omega_m held for the whole horizon: the
    disturbances that push the state furthest to either side of the box for a fixed input sequence (the plant is
    cooperative in w). With the policy in the loop this is a heuristic, not a bound: a sign-switching disturbance
    could do worse (``sadp-mf verify`` measures the result); ``opposing``: w = -omega_m sign(u(x)), fighting the
    rudder; ``learned``: the disturbance policy (eq. 60).
    """
    if kind == "extremes":
        return extremes(w_bound)
    if kind == "opposing":
        return [Detached(lambda x: -w_bound * torch.sign(actor(x)))]
    return [Detached(disturbance)]
