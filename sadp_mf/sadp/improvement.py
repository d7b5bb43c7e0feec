"""Constrained policy improvement (PIM), eqs. (24)-(29) and (47)-(59), and the disturbance update, eq. (61).

The objective and the constraint enter as callables of the actor, so that both modes share this code:
    objective(actor) -> mean_x V_i(x, u(x), w_i(x))     (the action-dependent critic, both modes)
    constraint(actor) -> (c, c_smooth): c the aggregated constraint value of eq. (12) (<= 0 is safe) and c_smooth
                         a smooth surrogate of it whose gradient gives b (model-free: from the learned J_c
                         network; model-based: from N_c-step rollouts through eq. (67)).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import torch
from torch import nn

from sadp_mf.nets import flat_params, set_flat_params
from sadp_mf.sadp.trust_region import conjugate_gradient, line_search, solve_dual

Scalar = Callable[[nn.Module], torch.Tensor]
Pair = Callable[[nn.Module], tuple[torch.Tensor, torch.Tensor]]


@dataclass(frozen=True)
class PIMLog:
    """What one PIM did: dual case, multipliers, the scalars of (58), the accepted step."""

    case: str
    lambda1: float
    lambda2: float
    q: float
    r: float
    s: float
    c: float
    step_size: float
    backtracks: int
    accepted: bool
    objective_before: float
    objective_after: float
    constraint_after: float
    distance: float

    def as_dict(self) -> dict:
        return asdict(self)


def _flat_grad(y: torch.Tensor, params, **kw) -> torch.Tensor:
    grads = torch.autograd.grad(y, params, allow_unused=True, **kw)
    return torch.cat(
        [(g if g is not None else torch.zeros_like(p)).reshape(-1) for g, p in zip(grads, params, strict=True)]
    )


def improve_policy(
    actor: nn.Module,
    states: torch.Tensor,
    *,
    objective: Scalar,
    constraint: Pair,
    delta: float,
    damping: float,
    cg_iters: int,
    backtracks: int,
    backtrack_ratio: float,
) -> PIMLog:
    """One constrained trust-region step of the actor's parameters (problem (47), dual (55)/(58)).

    Args:
        actor: the policy u_i; updated in place to u_{i+1} (eq. 52) if the line search accepts a step.
        states: x ~ theta_x, the states of the distance D (eq. 26), (B, n).
        objective, constraint: see the module docstring; the line search checks the actual c <= 0.
        delta: trust-region size of D(u, u_i) <= delta (eq. 27).
        damping: added to H so that it is positive definite.
    """
    params = [p for p in actor.parameters()]
    theta0 = flat_params(actor)
    with torch.no_grad():
        u_old = actor(states)

    obj = objective(actor)
    g = _flat_grad(obj, params)  # eq. (48): gradient of the linearised objective (24)
    con, con_smooth = constraint(actor)
    b = _flat_grad(con_smooth, params)  # eq. (49): gradient of the linearised constraint (25)
    c = float(con.detach())  # eq. (50)

    dist = ((actor(states) - u_old) ** 2).sum(-1).mean()  # eq. (26) at theta0 (zero, with its graph)
    grad_d = _flat_grad(dist, params, create_graph=True)

    def hvp(v: torch.Tensor) -> torch.Tensor:  # eq. (51): H v, H the Hessian of D (= Gauss-Newton at theta0)
        return _flat_grad(grad_d @ v, params, retain_graph=True) + damping * v

    Hinv_g = conjugate_gradient(hvp, g, cg_iters)
    Hinv_b = conjugate_gradient(hvp, b, cg_iters)
    sol = solve_dual(g, b, c, delta, Hinv_g, Hinv_b)  # eqs. (55)-(59)

    def evaluate(step: torch.Tensor) -> tuple[float, float, float]:
        set_flat_params(actor, theta0 + step)
        with torch.no_grad():
            d = float(((actor(states) - u_old) ** 2).sum(-1).mean())  # actual D, not 1/2 D'HD
            return float(objective(actor)), float(constraint(actor)[0]), d

    if sol.case == "degenerate" or not torch.isfinite(sol.step).all():
        ls_ok, frac, k, obj1, con1, d1 = False, 0.0, 0, float(obj.detach()), c, 0.0
    else:
        res = line_search(
            sol.step,
            evaluate,
            objective0=float(obj.detach()),
            constraint0=c,
            delta=delta,
            recovery=sol.case == "recovery",
            ratio=backtrack_ratio,
            max_backtracks=backtracks,
        )
        ls_ok, frac, k, obj1, con1, d1 = (
            res.accepted,
            res.fraction,
            res.backtracks,
            res.objective,
            res.constraint,
            res.distance,
        )
    set_flat_params(actor, theta0 + frac * sol.step if ls_ok else theta0)  # eq. (52)
    return PIMLog(
        sol.case, sol.lambda1, sol.lambda2, sol.q, sol.r, sol.s, c, frac, k, ls_ok, float(obj.detach()), obj1, con1, d1
    )


def gradient_step(actor: nn.Module, opt: torch.optim.Optimizer, objective: Scalar, steps: int) -> PIMLog:
    """ADHDP's policy improvement: Adam descent of the critic objective, no state constraint, no trust region."""
    with torch.no_grad():
        before = float(objective(actor))
    for _ in range(steps):
        loss = objective(actor)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        after = float(objective(actor))
    nan = float("nan")
    return PIMLog("gradient", nan, nan, nan, nan, nan, nan, 1.0, 0, True, before, after, nan, nan)


def update_disturbance(
    disturbance: nn.Module,
    opt: torch.optim.Optimizer,
    critic: nn.Module,
    actor: nn.Module,
    states: torch.Tensor,
    steps: int,
) -> float:
    """Gradient ascent of V_i(x, u_{i+1}(x), w(x)) in the disturbance network's weights (eqs. 20, 23, 61).

    The bound |w| <= omega_m holds by the network's tanh output. Returns the final mean V.
    """
    with torch.no_grad():
        u = actor(states)
    value = torch.tensor(0.0)
    for _ in range(steps):
        value = critic(states, u, disturbance(states)).mean()
        opt.zero_grad(set_to_none=True)
        (-value).backward()  # ascent: the disturbance maximises the cost
        opt.step()
    return float(value.detach())
