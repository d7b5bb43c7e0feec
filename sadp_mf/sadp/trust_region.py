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

import numpy as np
import torch
from scipy.optimize import minimize, nnls

Hvp = Callable[[torch.Tensor], torch.Tensor]


def conjugate_gradient(hvp: Hvp, rhs: torch.Tensor, iters: int = 20, tol: float = 1e-12) -> torch.Tensor:
    """Solve H x = rhs for a symmetric positive-definite H given only products H v.

    rhs is (P,) or (P, K): K independent systems solved together (one batched product per iteration, each column
    with its own step sizes; a converged column stops moving). ``hvp`` maps (P,) -> (P,) or (P, K) -> (P, K).
    """
    single = rhs.dim() == 1
    R = rhs.reshape(rhs.shape[0], -1).clone()
    X = torch.zeros_like(R)
    Pd = R.clone()
    rr = (R * R).sum(0)
    for _ in range(iters):
        live = rr > tol
        if not bool(live.any()):
            break
        HP = hvp(Pd[:, 0]).reshape(-1, 1) if single else hvp(Pd)
        pHp = (Pd * HP).sum(0)
        alpha = torch.where(live, rr / torch.where(live, pHp, torch.ones_like(pHp)), torch.zeros_like(rr))
        X += alpha * Pd
        R -= alpha * HP
        rr_new = (R * R).sum(0)
        beta = torch.where(live, rr_new / torch.where(live, rr, torch.ones_like(rr)), torch.zeros_like(rr))
        Pd = R + beta * Pd
        rr = rr_new
    return X[:, 0] if single else X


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


def _nnqp(S: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """p -> argmin_{lam >= 0} 1/2 lam'S lam + p'lam for a symmetric PSD S (K, K): the non-negative least squares
    min ||A lam - y|| with A = E^1/2 V', y = -E^-1/2 V'p from S = V E V', factorised once (eigenvalues below
    1e-12 of the largest clipped: S from conjugate-gradient products can be slightly indefinite). The answer is
    checked against the optimality conditions of that clipped problem (S_c lam + p >= 0, = 0 where lam > 0) and
    refined by a bounded quasi-Newton solve of it if they fail (some SciPy versions' NNLS can stop short). Both
    are the clipped problem's: with S itself, slightly indefinite, the problem can be unbounded below (the
    fallback overflowed to NaN), and NNLS's exact answer would fail S's conditions and run the fallback every
    time (test)."""
    e, V = np.linalg.eigh(S)
    root = np.sqrt(np.maximum(e, 1e-12 * max(float(e[-1]), 1e-300)))
    A, P = root[:, None] * V.T, V.T / root[:, None]
    S_clipped = A.T @ A  # V max(E, floor) V', positive definite

    def solve(p: np.ndarray) -> np.ndarray:
        lam = nnls(A, -(P @ p), maxiter=50 * S.shape[0])[0]
        grad = S_clipped @ lam + p
        tol = 1e-7 * max(float(np.abs(p).max()), float(np.abs(S_clipped @ lam).max()), 1e-300)
        if grad.min() >= -tol and float(np.abs(lam * grad).max()) <= tol * max(float(lam.max()), 1.0):
            return lam
        res = minimize(
            lambda x: (0.5 * x @ S_clipped @ x + p @ x, S_clipped @ x + p),
            lam,
            jac=True,
            method="L-BFGS-B",
            bounds=[(0.0, None)] * S.shape[0],
            options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 1000},
        )
        return np.maximum(res.x, 0.0)

    return solve


def _bundle_multipliers(
    q: float, r: np.ndarray, S: np.ndarray, c: np.ndarray, delta: float, solve=None
) -> tuple[np.ndarray, float | None]:
    """argmax_{lam >= 0} lam'c - sqrt(2 delta (q + 2 lam'r + lam'S lam)), the dual of the K-row problem.

    sqrt(2 delta Q) = min_{nu > 0} Q / (2 nu) + nu delta turns it into max_nu max_lam, jointly concave: for fixed
    nu the inner problem is the non-negative QP min 1/2 lam'S lam + lam'(r - nu c), and the outer optimum solves
    Q(lam(nu)) = 2 delta nu^2 (envelope theorem), monotone in nu: bisection on log nu.

    Returns (lam, nu_inside): nu_inside is None in the regular case; if Q(lam(nu)) vanishes (g + B lam = 0 for
    some lam >= 0: the optimum is inside the trust region and the optimal nu is 0) it is the nu at which that was
    found, and the step must be the inner problem's primal -(H^-1 g + H^-1 B lam) / nu, which satisfies every
    row and the trust region there (the closed form of the aggregated row would divide by nu ~ 0).
    """

    solve = _nnqp(S) if solve is None else solve

    def phi(nu):  # > 0 below the optimum nu, < 0 above it; and whether Q(lam(nu)) is zero up to rounding
        lam = solve(r - nu * c)
        quad = float(q + 2 * lam @ r + lam @ S @ lam)
        vanishes = quad <= 1e-12 * max(q, float(lam @ S @ lam), abs(float(lam @ r)), 1e-300)
        return quad - 2 * delta * nu * nu, lam, vanishes

    nu0 = math.sqrt(max(q, 1e-300) / (2 * delta))
    lo, hi = nu0, nu0
    f_lo, lam, vanishes = phi(lo)
    for _ in range(200):  # bracket the root
        if vanishes:
            return lam, lo
        if f_lo > 0:
            break
        lo /= 2
        f_lo, lam, vanishes = phi(lo)
    f_hi, lam_hi, _ = phi(hi)
    for _ in range(200):
        if f_hi < 0:
            break
        hi *= 2
        f_hi, lam_hi, _ = phi(hi)
    if f_lo <= 0:  # no sign change found below nu0: treat as the vanishing case at the last nu tried
        return lam, lo
    if f_hi >= 0:
        return lam_hi, None
    for _ in range(100):
        mid = math.sqrt(lo * hi)
        f_mid, lam, _ = phi(mid)
        if f_mid > 0:
            lo = mid
        else:
            hi = mid
        if hi / lo - 1 < 1e-13:
            break
    return lam, None


def solve_bundle(
    g: torch.Tensor, B: torch.Tensor, c: torch.Tensor, delta: float, Hinv_g: torch.Tensor, Hinv_B: torch.Tensor
) -> tuple[DualSolution, torch.Tensor]:
    """The dual (58) for the aggregated constraint max_k (c_k + b_k' Delta) <= 0 linearised by its K nearly
    active pieces (a bundle of the non-smooth max over states), reduced to ONE inequality and its analytic dual.

    The max over thousands of constraint states is non-smooth: a single gradient linearises only the piece of the
    current maximiser, and a step along it raises the other nearly active pieces at first order. With all K
    pieces, (47) becomes  min g'Delta  s.t.  c + B'Delta <= 0 (K rows),  1/2 Delta'H Delta <= delta, whose dual
    for fixed multipliers lambda >= 0 of the rows is that of (58) with l1 b = B lambda. So (S = B'H^-1 B):
      * infeasible (Remark 7): the smallest step satisfying every row has 1/2 Delta'H Delta =
        max_{lambda >= 0} lambda'c - 1/2 lambda'S lambda (a non-negative QP); if that exceeds delta there is no
        feasible point: the recovery step of the single constraint with b = B lambda (towards the nearest point
        that satisfies every row);
      * otherwise lambda maximises the concave dual lambda'c - sqrt(2 delta (q + 2 lambda'r + lambda'S lambda))
        (r = B'H^-1 g) over lambda >= 0 (``_bundle_multipliers``); lambda = 0 is the unconstrained step; else the
        aggregated constraint b = B lambda / sum(lambda), c = lambda'c / sum(lambda) has the same dual optimum on
        the ray of lambda, and ``solve_dual`` gives the multipliers l1 = sum(lambda), l2 and the step (59) in
        closed form.
    With K = 1 this is ``solve_dual`` itself. The K-dimensional problems are solved by non-negative least squares
    (a few milliseconds for K = 32; SLSQP took 22 ms on random bundles and up to 0.17 s on the runs'
    ill-conditioned ones, measured).

    Args:
        g: (P,) objective gradient; B: (P, K) constraint pieces' gradients; c: (K,) their values.
        Hinv_g: (P,); Hinv_B: (P, K) (conjugate gradient on Hessian-vector products).

    Returns:
        (the solution, with q, r, s, c of the aggregated constraint; the weights (K,) of the pieces in b).
    """
    K = B.shape[1]
    if K == 1:
        return solve_dual(g, B[:, 0], float(c[0]), delta, Hinv_g, Hinv_B[:, 0]), torch.ones(1, dtype=g.dtype)
    S = (B.T @ Hinv_B).double().numpy()
    S = 0.5 * (S + S.T)
    r = (B.T @ Hinv_g).double().numpy()
    q = float(g @ Hinv_g)
    cv = c.double().numpy()

    solve = _nnqp(S)
    if cv.max() > 0:  # is any point of the trust region feasible for every row?
        lam_min = solve(-cv)  # the minimum-norm feasible step: 1/2 Delta'H Delta = lam'c - 1/2 lam'S lam
        if float(lam_min @ cv - 0.5 * lam_min @ S @ lam_min) > delta * (1 + 1e-9):  # no: recovery
            w = torch.as_tensor(lam_min / lam_min.sum(), dtype=g.dtype)
            return solve_dual(g, B @ w, float(w @ c), delta, Hinv_g, Hinv_B @ w), w

    lam, nu_inside = _bundle_multipliers(q, r, S, cv, delta, solve)
    total = float(lam.sum())
    if nu_inside is not None and total > 1e-12:  # the optimum inside the trust region: the inner primal step
        w = torch.as_tensor(lam / total, dtype=g.dtype)
        lam_t = torch.as_tensor(lam, dtype=g.dtype)
        agg = solve_dual(g, B @ w, float(w @ c), delta, Hinv_g, Hinv_B @ w)  # q, r, s, c of the aggregated row
        step = -(Hinv_g + Hinv_B @ lam_t) / nu_inside
        return DualSolution("active", total, nu_inside, step, agg.q, agg.r, agg.s, agg.c), w
    if total <= 1e-12:  # unconstrained: b of the current maximiser is only reported
        w = torch.zeros(K, dtype=g.dtype)
        w[int(np.argmax(cv))] = 1.0
    else:
        w = torch.as_tensor(lam / total, dtype=g.dtype)
    return solve_dual(g, B @ w, float(w @ c), delta, Hinv_g, Hinv_B @ w), w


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
