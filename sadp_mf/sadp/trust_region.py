"""The trust-region pieces of the constrained PIM (eqs. 47-59): conjugate gradient on Hessian-vector products,
the analytic dual solution with every case of a CPO-style solver, and the backtracking line search.

Problem (47), with Delta the actor's parameter change:
    min_Delta  g' Delta   s.t.  c + b' Delta <= 0,   1/2 Delta' H Delta <= delta.
Dual (58): max_{l1 >= 0, l2 > 0}  -(q + 2 l1 r + l1^2 s) / (2 l2) - l2 delta + l1 c,
with q = g'H^-1 g, r = g'H^-1 b, s = b'H^-1 b; primal step (59): Delta = -(g + l1 b) H^-1 / l2.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

Hvp = Callable[[torch.Tensor], torch.Tensor]


def conjugate_gradient(hvp: Hvp, rhs: torch.Tensor, iters: int = 20, tol: float = 1e-12) -> torch.Tensor:
    """Solve H x = rhs for a symmetric positive-definite H given only products H v."""
    x = torch.zeros_like(rhs)
    r = rhs.clone()
    p = r.clone()
    rr = r @ r
    for _ in range(iters):
        if rr <= tol:
            break
        Hp = hvp(p)
        alpha = rr / (p @ Hp)
        x += alpha * p
        r -= alpha * Hp
        rr_new = r @ r
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


@dataclass(frozen=True)
class DualSolution:
    """Solution of the dual (58) and the step it gives.

    case: 'unconstrained' (the constraint is inactive over the whole trust region: a plain trust-region step),
          'active' (the dual has l1 >= 0 from the closed form), 'recovery' (infeasible: no point of the trust
          region satisfies the linearised constraint, Remark 7: step along -H^-1 b only, decreasing J_c),
          'degenerate' (g = 0 and the constraint satisfied: no step).
    """

    case: str
    lambda1: float
    lambda2: float
    step: torch.Tensor
    q: float
    r: float
    s: float
    c: float


def solve_dual(
    g: torch.Tensor, b: torch.Tensor, c: float, delta: float, Hinv_g: torch.Tensor, Hinv_b: torch.Tensor
) -> DualSolution:
    """The analytic solution of (55)/(58) given H^-1 g and H^-1 b.

    With A = q - r^2/s and B = 2 delta - c^2/s:
      * c < 0 and B <= 0: the whole trust region is feasible -> l1 = 0, l2 = sqrt(q / 2 delta);
      * c > 0 and B <= 0: infeasible -> recovery step Delta = -sqrt(2 delta / s) H^-1 b;
      * otherwise: stationarity of the dual in l1 gives (r + l1 s) = c sqrt(A / B), so
        l1 = max(0, (c sqrt(A / B) - r) / s), and l2 = sqrt((q + 2 l1 r + l1^2 s) / 2 delta).
    """
    q = float(g @ Hinv_g)
    r = float(g @ Hinv_b)
    s = float(b @ Hinv_b)
    eps = 1e-18
    if s <= eps:  # the constraint does not depend on the parameters: it is satisfied or it is not
        if c > 0:
            return DualSolution("recovery", 0.0, 0.0, torch.zeros_like(g), q, r, s, c)
        if q <= eps:
            return DualSolution("degenerate", 0.0, 0.0, torch.zeros_like(g), q, r, s, c)
        lam2 = math.sqrt(q / (2 * delta))
        return DualSolution("unconstrained", 0.0, lam2, -Hinv_g / lam2, q, r, s, c)
    B = 2 * delta - c * c / s
    if B <= 0:
        if c <= 0:
            if q <= eps:
                return DualSolution("degenerate", 0.0, 0.0, torch.zeros_like(g), q, r, s, c)
            lam2 = math.sqrt(q / (2 * delta))  # eq. (58) with l1 = 0
            return DualSolution("unconstrained", 0.0, lam2, -Hinv_g / lam2, q, r, s, c)
        step = -math.sqrt(2 * delta / s) * Hinv_b  # Remark 7: recovery, decreases c + b'Delta only
        return DualSolution("recovery", 0.0, 0.0, step, q, r, s, c)
    A = max(q - r * r / s, 0.0)
    lam1 = max(0.0, (c * math.sqrt(A / B) - r) / s)  # maximiser of the concave dual in l1
    quad = q + 2 * lam1 * r + lam1 * lam1 * s
    if quad <= eps:
        return DualSolution("degenerate", lam1, 0.0, torch.zeros_like(g), q, r, s, c)
    lam2 = math.sqrt(quad / (2 * delta))
    step = -(Hinv_g + lam1 * Hinv_b) / lam2  # eq. (59)
    case = "active" if lam1 > 0 else "unconstrained"
    return DualSolution(case, lam1, lam2, step, q, r, s, c)


@dataclass(frozen=True)
class LineSearchResult:
    accepted: bool
    fraction: float
    backtracks: int
    objective: float
    constraint: float
    distance: float


def line_search(
    step: torch.Tensor,
    evaluate: Callable[[torch.Tensor], tuple[float, float, float]],
    *,
    objective0: float,
    constraint0: float,
    delta: float,
    recovery: bool,
    bound: float = 0.0,
    ratio: float = 0.7,
    max_backtracks: int = 12,
) -> LineSearchResult:
    """Backtrack on the actual (not linearised) objective, constraint and distance.

    ``evaluate(fraction * step) -> (objective, constraint, distance D)``. A step is accepted only if
    D <= delta (never outside the trust region) and
      * from a feasible point (constraint0 <= bound): the objective decreases and the constraint stays within
        its bound;
      * from an infeasible point (constraint0 > bound, the CPO steps that restore feasibility, ``recovery`` or
        not): the constraint decreases; the objective may rise, as the dual's step trades it for feasibility.
    """
    frac = 1.0
    restoring = recovery or constraint0 > bound
    for k in range(max_backtracks + 1):
        obj, con, dist = evaluate(frac * step)
        finite = all(math.isfinite(v) for v in (obj, con, dist))
        if finite and dist <= delta:
            if restoring and con < constraint0:
                return LineSearchResult(True, frac, k, obj, con, dist)
            if not restoring and obj < objective0 and con <= bound:
                return LineSearchResult(True, frac, k, obj, con, dist)
        frac *= ratio
    return LineSearchResult(False, 0.0, max_backtracks, objective0, constraint0, 0.0)
