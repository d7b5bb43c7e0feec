"""The constraint set of eq. (12): the constraint states and each one's bound on J_c.

The PIM keeps c = max_k (J_c(x_k) - bound_k) <= 0 over the constraint states x_k (eq. (12) as one inequality).
The states are fixed at initialisation: a pool drawn inside the box (``draw_pool``), of which those where the
initial policy's J_c is at most the admission level are admitted (``admit``); none is ever dropped. A state's
bound (``bounds``) is the tolerance, or with the ratchet, for a state whose current J_c is above the tolerance,
that J_c plus a slack: such a state may not get worse by more than the slack per PIM. An optional ceiling stops
the slack at the state's initial J_c (at least the tolerance) plus ``ceiling``, checked on the current J_c
(``ceiling_by: network``) or on N_c-step rollouts of the current policy (``rollouts``, which also push a state
above its ceiling back down).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from sadp_mf.config import ConstraintConfig, ProblemConfig, TrainingConfig
from sadp_mf.errors import UserError
from sadp_mf.plants.base import StateBox


@dataclass(frozen=True)
class PoolSpec:
    """How the pool of candidate constraint states is drawn (training.constraint_pool, pool_states,
    pool_edge_fraction, pool_edge_width; problem.omega_low/high for pool_states: omega)."""

    size: int  # states in the pool
    states: str  # "buffer": among the buffer's inside states; "omega": uniformly over Omega's part of the box
    edge_fraction: float  # the share drawn from the boundary layer h > -edge_width
    edge_width: float  # the boundary layer's width, h units
    omega_low: tuple[float, ...]
    omega_high: tuple[float, ...]

    @classmethod
    def from_config(cls, t: TrainingConfig, p: ProblemConfig) -> PoolSpec:
        omega = tuple(p.omega_low), tuple(p.omega_high)
        return cls(t.constraint_pool, t.pool_states, t.pool_edge_fraction, t.pool_edge_width, *omega)


@dataclass(frozen=True)
class BoundRule:
    """How each constraint state's bound is set (constraint.tolerance, ratchet, ratchet_slack, ratchet_ceiling,
    ceiling_by); J_c and bounds in h units."""

    tolerance: float  # the bound of a state at or below it
    ratchet: bool = True  # a state above the tolerance is held at its current J_c (+ slack)
    slack: float = 0.0  # how far such a state may rise per PIM
    ceiling: float | None = None  # the rise stops at the initial J_c (at least the tolerance) + ceiling
    ceiling_by: str = "network"  # the ceiling checked on the current J_c ("network") or on rollouts ("rollouts")

    @classmethod
    def from_config(cls, c: ConstraintConfig) -> BoundRule:
        return cls(c.tolerance, c.ratchet, c.ratchet_slack, c.ratchet_ceiling, c.ceiling_by)

    @property
    def reads_current(self) -> bool:
        """Whether ``bounds`` reads the current J_c (``now``)."""
        return self.ratchet

    @property
    def reads_rollouts(self) -> bool:
        """Whether ``bounds`` reads the current policy's J_c by rollouts (``rollouts``)."""
        return self.ratchet and self.ceiling is not None and self.ceiling_by == "rollouts"


def bounds(
    rule: BoundRule,
    initial: torch.Tensor,
    now: torch.Tensor | None = None,
    rollouts: torch.Tensor | None = None,
) -> torch.Tensor:
    """Each constraint state's bound on J_c for the next PIM, (S,).

    Args:
        rule: the tolerance and the ratchet.
        initial: the initial policy's J_c at the constraint states (rollouts), (S,); for the ceiling.
        now: the current policy's J_c there as the PIM's constraint reads it (model or network), (S,); needed
            with the ratchet.
        rollouts: the current policy's J_c there by rollouts, (S,); needed with ``ceiling_by: rollouts``.

    Without the ratchet, or without states: the tolerance everywhere. With it, the tolerance for a state with
    J_c now at most the tolerance, else J_c now + slack, the slack cut to the room left below the ceiling (never
    below zero: a state already above the ceiling is held). With ``ceiling_by: rollouts`` the room is measured
    by the rollouts, and a state they put above its ceiling gets a bound of at most J_c now - min(slack, its
    excess), whatever J_c now says (even below the tolerance: the network under-estimates there).
    """
    tol = rule.tolerance
    if not rule.ratchet or initial.numel() == 0:
        return torch.full_like(initial, tol)
    slack = torch.full_like(now, rule.slack)
    room = None
    if rule.ceiling is not None:  # the rise stops at the ceiling
        ceiling = initial.clamp(min=tol) + rule.ceiling
        if rule.ceiling_by == "rollouts":
            room = ceiling - rollouts
            slack = torch.minimum(slack, room.clamp(min=0.0))
        else:
            slack = torch.minimum(slack, (ceiling - now).clamp(min=0.0))
    bound = torch.where(now > tol, now + slack, torch.full_like(now, tol))
    if room is not None:  # above its ceiling by the rollouts: pushed back by at most the slack per PIM
        push = room.clamp(min=-rule.slack)
        bound = torch.where(room < 0, torch.minimum(bound, now + push), bound)
    return bound


def draw_pool(candidates: torch.Tensor, box: StateBox, gen: torch.Generator, spec: PoolSpec) -> torch.Tensor:
    """spec.size states inside the box: a share spec.edge_fraction from the boundary layer h > -spec.edge_width,
    the rest uniformly over the candidates: ``candidates`` (the buffer's inside states, (N, n)), or as many (at
    least twice the pool) drawn uniformly over Omega's part of the box (spec.states: omega). (size, n)."""
    x = candidates
    if spec.states == "omega":  # uniform in the rectangle Omega and the box have in common
        lo, hi = (torch.tensor(b, dtype=x.dtype) for b in (spec.omega_low, spec.omega_high))
        idx = list(box.hard_index)
        bound = torch.tensor(box.hard_bound, dtype=x.dtype)
        lo[idx], hi[idx] = torch.maximum(lo[idx], -bound), torch.minimum(hi[idx], bound)
        if bool((hi <= lo).any()):
            raise UserError("training.pool_states: omega: Omega and the state box do not overlap")
        n = max(x.shape[0], 2 * spec.size)
        x = lo + (hi - lo) * torch.rand((n, lo.shape[0]), generator=gen, dtype=x.dtype)
    edge = box.h(x) > -spec.edge_width
    n_edge = min(int(round(spec.edge_fraction * spec.size)), int(edge.sum()))  # the rest uniform
    parts = []
    if n_edge:
        layer = x[edge]
        parts.append(layer[torch.randperm(layer.shape[0], generator=gen)[:n_edge]])
        x = x[~edge]
    parts.append(x[torch.randperm(x.shape[0], generator=gen)[: spec.size - n_edge]])
    return torch.cat(parts)


def robust(jc: torch.Tensor, n: int) -> torch.Tensor:
    """Per-state max over the adversaries of J_c given adversary-major, (S * n,) -> (n,)."""
    return jc.reshape(-1, n).amax(0)


def admit(pool: torch.Tensor, jc: torch.Tensor, level: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The constraint states: the pool states (N, n) where the initial policy's robust J_c (N,) is at most
    ``level`` (constraint.admission, default the tolerance). Returns (states (S, n), their J_c (S,))."""
    keep = jc <= level
    return pool[keep], jc[keep]


def fit_picks(n_states: int, margin: torch.Tensor | None, n: int, share: float, gen: torch.Generator) -> torch.Tensor:
    """Which constraint states the next J_c fit samples, n indices into the S = ``n_states`` states: uniformly,
    but the first share * n the states nearest their bound at the last PIM (largest ``margin`` = J_c - bound,
    (S,); constraint.fit_active_share). (n,)."""
    pick = torch.randint(n_states, (n,), generator=gen)
    k = min(int(share * n), n_states)
    if k and margin is not None:  # the states nearest their bound at the last PIM
        pick[:k] = torch.topk(margin, k).indices
    return pick
