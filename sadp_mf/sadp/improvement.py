"""Constrained policy improvement (PIM), eqs. (24)-(29) and (47)-(59), and the disturbance update, eq. (61).

The objective and the constraint enter as callables of the actor, so that both modes share this code:
    objective(actor) -> mean_x V_i(x, u(x), w_i(x))     (the action-dependent critic, both modes)
    constraint(actor, index) -> (S,) the constraint pieces J_c(x_k) - tolerance at the constraint states x_k (all
                         of them, or those of ``index``); the aggregated constraint of eq. (12) is their max,
                         c = max_k (J_c(x_k) - tolerance) <= 0 (model-free: J_c from the learned network;
                         model-based: from N_c-step rollouts through eq. (67)).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.func import functional_call, jacrev, vmap

from sadp_mf.nets import flat_params, set_flat_params
from sadp_mf.sadp.trust_region import conjugate_gradient, line_search, solve_bundle

Scalar = Callable[[nn.Module], torch.Tensor]
Pieces = Callable[[nn.Module, torch.Tensor | None], torch.Tensor]
SCREEN_TOL = 1e-4  # the screen's allowance for its float32 error in a piece g_k (h units; it measured under 4e-7)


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
    pieces: int = 1
    """Pieces of the max over states in the linearisation (the nearly active constraint states)."""

    def as_dict(self) -> dict:
        return asdict(self)


def _flat_grad(y: torch.Tensor, params, batched: bool = False, **kw) -> torch.Tensor:
    """d y / d params as one flat vector (P,); batched: the gradients of each entry of y (K,), (P, K)."""
    if batched:
        kw["grad_outputs"] = torch.eye(y.shape[0], dtype=y.dtype)
    grads = torch.autograd.grad(y, params, allow_unused=True, is_grads_batched=batched, **kw)
    lead = (y.shape[0],) if batched else ()
    flat = torch.cat(
        [
            (g if g is not None else p.new_zeros(*lead, *p.shape)).reshape(*lead, -1)
            for g, p in zip(grads, params, strict=True)
        ],
        -1,
    )
    return flat.T if batched else flat


def _output_jacobian(actor: nn.Module, states: torch.Tensor) -> torch.Tensor:
    """Jacobian of the actor's outputs at the states w.r.t. its parameters, (N * m, P), in parameter order."""
    theta = {k: v.detach() for k, v in actor.named_parameters()}

    def u_of(th, x):
        return functional_call(actor, th, (x.unsqueeze(0),))[0]

    jac = vmap(jacrev(u_of), in_dims=(None, 0))(theta, states)  # name -> (N, m, *shape)
    return torch.cat([jac[k].flatten(0, 1).flatten(1) for k in theta], 1)


@dataclass(frozen=True)
class TrustRegion:
    """The settings of the constrained trust-region PIM (``improve_policy``), the config's pim section.

    Attributes:
        delta: trust-region size of D(u, u_i) <= delta (eq. 27).
        damping: added to H so that it is positive definite.
        cg_iters: conjugate-gradient iterations of H^-1 g and H^-1 B.
        backtracks, backtrack_ratio: the line search's step shortenings at most, and their ratio.
        margin: the linearised subproblem asks c_k + b_k'Delta <= -margin_k of each piece, margin_k = min(margin,
            a quarter of what the trust region can do to piece k), so that a step along an active constraint aims
            slightly inside it and its second-order rise is absorbed; the line search checks the actual c <= 0.
        pieces, window: the max over states is linearised by the pieces within `window` of it, at most `pieces`
            of them (1: by its maximiser alone, the single-gradient CPO step; see ``solve_bundle``).
        cut_rounds: rounds of cutting planes: the pieces that end above their bound at the proposed step are added
            to the bundle (up to `pieces` per round) and the subproblem is solved again.
        newton: from a feasible point, the step is shortened to the minimum of the objective's quadratic model
            along it (``newton_fraction``) before the line search: the trust region bounds the step instead of
            fixing its length, so that the iterates converge instead of circling the optimum at distance delta.
    """

    delta: float
    damping: float
    cg_iters: int
    backtracks: int
    backtrack_ratio: float
    margin: float = 0.0
    pieces: int = 1
    window: float = 0.0
    cut_rounds: int = 0
    newton: bool = False

    @classmethod
    def from_config(cls, p) -> TrustRegion:
        """From a PIMConfig (pim.*)."""
        return cls(
            delta=p.delta, damping=p.damping, cg_iters=p.cg_iters, backtracks=p.backtracks,
            backtrack_ratio=p.backtrack_ratio, margin=p.constraint_margin, pieces=p.pieces, window=p.piece_window,
            cut_rounds=p.cut_rounds, newton=p.newton,
        )  # fmt: skip


def improve_policy(
    actor: nn.Module,
    states: torch.Tensor,
    *,
    objective: Scalar,
    constraint: Pieces,
    settings: TrustRegion,
    constraint_now: torch.Tensor | None = None,
) -> PIMLog:
    """One constrained trust-region step of the actor's parameters (problem (47), dual (55)/(58)).

    Args:
        actor: the policy u_i; updated in place to u_{i+1} (eq. 52) if the line search accepts a step.
        states: x ~ theta_x, the states of the distance D (eq. 26), uniformly weighted, (B, n).
        objective, constraint: see the module docstring; the line search checks the actual c <= 0.
        settings: the step's (``TrustRegion``).
        constraint_now: ``constraint(actor, None)`` at u_i if the caller has already computed it.
    """
    delta, damping, cg_iters, margin = settings.delta, settings.damping, settings.cg_iters, settings.margin
    pieces, window, cut_rounds, newton = settings.pieces, settings.window, settings.cut_rounds, settings.newton
    backtracks, backtrack_ratio = settings.backtracks, settings.backtrack_ratio
    params = [p for p in actor.parameters()]
    theta0 = flat_params(actor)
    with torch.no_grad():
        u_old = actor(states)

    obj = objective(actor)
    g = _flat_grad(obj, params)  # eq. (48): gradient of the linearised objective (24)
    if constraint_now is None:
        with torch.no_grad():
            constraint_now = constraint(actor, None)
    values = constraint_now
    if values.numel() == 0:  # no constraint states: a constant, inactive constraint
        c, index = -1.0, None
    else:
        c = float(values.max())  # eq. (50): the aggregated constraint, max over the states
        order = torch.argsort(values, descending=True)[:pieces]
        index = order[values[order] >= c - window]
    J = _output_jacobian(actor, states)  # (N m, P): d u(x_j) / d theta at theta0
    N = states.shape[0]

    def hvp(V: torch.Tensor) -> torch.Tensor:  # eq. (51): H V with H the Hessian of D (eq. 26) at theta0
        # D = 1/N sum_j ||u(x_j) - u_i(x_j)||^2 vanishes at theta0 with its residuals, so its Hessian there is
        # the Gauss-Newton matrix 2 J'J / N: products J'(J V), never H itself
        return (2.0 / N) * (J.T @ (J @ V)) + damping * V

    Hinv_g = conjugate_gradient(hvp, g, cg_iters)

    def bundle(index):
        """Linearise the pieces `index` at theta0 and solve the dual: (solution, B)."""
        if index is None:
            cvec, B = torch.tensor([c], dtype=g.dtype), torch.zeros(g.shape[0], 1, dtype=g.dtype)
        else:
            vals = constraint(actor, index)
            cvec = vals.detach()
            B = _flat_grad(vals, params, batched=True)  # eq. (49): the gradient of each piece, (P, K), one pass
        Hinv_B = conjugate_gradient(hvp, B, cg_iters)  # H^-1 b_1..b_K by one batched CG
        # per piece at most a quarter of the decrease the trust region allows it (sqrt(2 delta b'H^-1 b)), so that
        # a piece the actor cannot move (e.g. a state at full rudder) does not make the subproblem infeasible
        reach = torch.sqrt(2 * delta * (B * Hinv_B).sum(0).clamp(min=0.0))
        sol, _ = solve_bundle(g, B, cvec + torch.clamp(0.25 * reach, max=margin), delta, Hinv_g, Hinv_B)  # (55)-(59)
        if sol.case == "recovery" and c <= 0:  # feasible, only the margins conflict: solve without them
            sol, _ = solve_bundle(g, B, cvec, delta, Hinv_g, Hinv_B)
        return sol, B

    sol, B = bundle(index)
    # cutting planes: a state outside the bundle can rise above the bound along the step at first order (the
    # pieces just below the window); evaluate every piece at the proposed step, add those that end above the
    # bound to the bundle, and solve again (at most `cut_rounds` times, `pieces` new ones each)
    for _ in range(cut_rounds if index is not None else 0):
        if sol.case == "degenerate" or not torch.isfinite(sol.step).all():
            break
        set_flat_params(actor, theta0 + sol.step)
        try:
            with torch.no_grad():
                after = constraint(actor, None)
        finally:
            set_flat_params(actor, theta0)
        rising = torch.nonzero(after > 0).squeeze(-1)
        rising = rising[~torch.isin(rising, index)]
        if rising.numel() == 0:
            break
        index = torch.cat([index, rising[torch.argsort(after[rising], descending=True)[:pieces]]])
        sol, B = bundle(index)

    def evaluate(step: torch.Tensor) -> tuple[float, float, float]:
        set_flat_params(actor, theta0 + step)
        with torch.no_grad():
            d = float(((actor(states) - u_old) ** 2).sum(-1).mean())  # actual D (26), not 1/2 D'HD
            values = constraint(actor, None)
            return float(objective(actor)), float(values.max()) if values.numel() else -1.0, d

    step, newton_frac = sol.step, 1.0
    if newton and sol.case in ("unconstrained", "active") and c <= 0 and torch.isfinite(step).all():
        newton_frac = newton_fraction(objective, actor, params, g, step)
        step = newton_frac * step
    if sol.case == "degenerate" or not torch.isfinite(step).all():
        ls_ok, frac, k, obj1, con1, d1 = False, 0.0, 0, float(obj.detach()), c, 0.0
    else:
        res = line_search(
            step,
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
    set_flat_params(actor, theta0 + frac * step if ls_ok else theta0)  # eq. (52)
    return PIMLog(
        sol.case,
        sol.lambda1,
        sol.lambda2,
        sol.q,
        sol.r,
        sol.s,
        c,
        frac * newton_frac,
        k,
        ls_ok,
        float(obj.detach()),
        obj1,
        con1,
        d1,
        B.shape[1] if index is not None else 0,
    )


def improve_by_lagrangian(
    actor: nn.Module,
    opt: torch.optim.Optimizer,
    states: torch.Tensor,
    *,
    objective: Scalar,
    constraint: Pieces,
    multipliers: torch.Tensor,
    steps: int,
    penalty: float,
    proximal: float,
    settings: TrustRegion,
    reach: float = 0.02,
    constraint_now: torch.Tensor | None = None,
    descent: bool = True,
    edge_states: torch.Tensor | None = None,
    edge_proximal: float = 0.0,
    objective_of_actions: Callable[[torch.Tensor], torch.Tensor] | None = None,
    max_rise: float | None = None,
    screen: Pieces | None = None,
    objective32: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> tuple[PIMLog, torch.Tensor]:
    """Problem (47) with one constraint per constraint state, g_k = J_c(x_k) - bound_k <= 0, by its augmented
    Lagrangian (Powell-Hestenes-Rockafellar) with the trust region (27) as the penalty `proximal` * D(u, u_i),
    instead of the dual step of one aggregated constraint:

        L(theta) = E_x V_i(x, u(x), w_i(x)) + proximal * D(u, u_i)
                   + 1 / (2 rho) sum_k [max(0, lambda_k + rho g_k)^2 - lambda_k^2],

    `steps` Adam steps on theta, then lambda_k <- max(0, lambda_k + rho g_k). Each state's multiplier stays with it
    across PIMs and prices its own constraint: no step is refused because some state's J_c rises at second order
    (the aggregated constraint's line search stalls once many pieces bind: docs/experiments.md), and a state
    that stays above its bound is pushed back by a growing lambda_k.

    Args:
        actor: u_i, updated in place to u_{i+1}; opt: its Adam optimiser (its state kept across PIMs).
        states: the PIM's states, (N, n); objective, constraint: as ``improve_policy``'s.
        multipliers: lambda at the constraint states, (S,) (>= 0); penalty: rho (1 / h units^2); proximal: the
            weight of D (1 / rad^2); settings: the trust region's delta, backtracks and ratio (the move is
            shortened until D <= delta, eq. 27); reach: the states more than `reach` below their bound with
            lambda_k = 0 are left out of the Adam steps (h units); constraint_now: ``constraint(actor, None)`` at
            u_i if the caller has already computed it; descent: the move is shortened also until L without
            the proximal term is below its value at u_i (else u_i is kept; off only to test it); edge_states: the
            constraint states, (S, n), and edge_proximal: the weight of D over those of them in the Adam steps;
            objective_of_actions: the objective as a function of the actions u(states) (N, m), if the caller has
            it: the Adam steps then run the actor on the states once for it and D (the same loss, a third faster);
        max_rise: the move is also shortened until every piece is at most max(0, its value at u_i) + max_rise
            (None: not checked), so that no state the Adam steps left out, or overshot, rises far above its bound;
        screen: the pieces of ``constraint`` computed more cheaply, without the graph and to within SCREEN_TOL
            (in float32); each Adam step then differentiates only the pieces it puts within SCREEN_TOL of a
            non-zero term, lambda_k + rho g_k > 0 (the others' gradient is zero): the same step to rounding, for
            pieces that are costly to differentiate (the (C1) successors, sadp/continuation.py). None: every
            piece of the Adam steps' states is differentiated.
        objective32: the objective of actions in float32 (float32 actions (N, m) -> scalar, on float32 copies of the
            critic and the states): each Adam step then takes the gradient of it and D on a float32 copy of the
            actor (mixed precision), only the pieces' in the actor's dtype; the multipliers, Adam's update, the
            merit and the trust region stay in it. None: the whole step in the actor's dtype.

    Returns:
        the log (pieces: the states with lambda > 0 after the update), and the updated multipliers (S,).
    """
    params = [p for p in actor.parameters()]
    delta, backtracks, backtrack_ratio = settings.delta, settings.backtracks, settings.backtrack_ratio
    theta0 = flat_params(actor)
    with torch.no_grad():
        u_old = actor(states)
        objective0 = float(objective(actor))
        g0 = multipliers if not multipliers.numel() else constraint_now
        if g0 is None:
            g0 = constraint(actor, None)
    c0 = float(g0.max()) if g0.numel() else -1.0
    # the states whose term can be non-zero within this PIM: lambda_k > 0, or g_k within `reach` of the bound (a
    # term is zero while lambda_k + rho g_k <= 0); the others' J_c is not evaluated in the Adam steps
    index = torch.nonzero((multipliers > 0) | (g0 > -reach)).squeeze(-1)
    lam = multipliers[index]

    def penalty_terms(g: torch.Tensor, lam: torch.Tensor = lam) -> torch.Tensor:  # PHR's terms of the pieces g
        return ((lam + penalty * g).clamp(min=0.0) ** 2 - lam**2).sum() / (2 * penalty)  # (of `index`, or lam's)

    def penalised(value: torch.Tensor) -> torch.Tensor:  # value + the PHR terms of the actor's pieces now
        return value + penalty_terms(constraint(actor, index)) if index.numel() else value

    def merit(actor: nn.Module) -> torch.Tensor:  # the augmented Lagrangian without the proximal term
        return penalised(objective(actor))  # eq. (24)

    def stepped(value: torch.Tensor) -> torch.Tensor:  # penalised's value for an Adam step's gradient
        if screen is None or not index.numel():
            return penalised(value)
        with torch.no_grad():
            g = screen(actor, index).to(lam.dtype)
        live = torch.nonzero(lam + penalty * (g + SCREEN_TOL) > 0).squeeze(-1)
        if not live.numel():
            return value
        return value + penalty_terms(constraint(actor, index[live]), lam[live])  # the others: constant at this theta

    merit0 = objective0 + (float(penalty_terms(g0[index])) if index.numel() else 0.0)  # at u_i, from g0
    edge = edge_states[index] if edge_proximal and edge_states is not None and index.numel() else None
    if edge is not None:  # D at the constraint states in the Adam steps: their successors' actions move little
        with torch.no_grad():
            u_edge = actor(edge)
    shadow = None
    if objective32 is not None:  # the objective's and D's gradient on a float32 copy of the actor
        shadow = copy.deepcopy(actor).to(torch.float32)
        x32, u_old32 = states.to(torch.float32), u_old.to(torch.float32)
    for _ in range(steps):
        grads32 = None
        if shadow is not None:  # the objective and D on the float32 copy; the live pieces' terms in float64 below
            with torch.no_grad():
                for p, q in zip(shadow.parameters(), params, strict=True):
                    p.copy_(q)
            u32 = shadow(x32)
            loss32 = objective32(u32) + proximal * ((u32 - u_old32) ** 2).sum(-1).mean()  # eq. (24) + (26)'s D
            grads32 = torch.autograd.grad(loss32, list(shadow.parameters()))
            loss = stepped(torch.zeros((), dtype=theta0.dtype))
        elif objective_of_actions is None:
            loss = stepped(objective(actor)) + proximal * ((actor(states) - u_old) ** 2).sum(-1).mean()  # eq. (26)'s D
        else:  # the same loss, the actor run on the states once
            u = actor(states)
            loss = stepped(objective_of_actions(u) + proximal * ((u - u_old) ** 2).sum(-1).mean())
        if edge is not None:
            loss = loss + edge_proximal * ((actor(edge) - u_edge) ** 2).sum(-1).mean()
        # the actor's only: the critic and the J_c network stay as they are
        grads = torch.autograd.grad(loss, params) if loss.requires_grad else [torch.zeros_like(p) for p in params]
        if grads32 is not None:
            grads = [g + g32.to(g.dtype) for g, g32 in zip(grads, grads32, strict=True)]
        for p, gp in zip(params, grads, strict=True):
            p.grad = gp
        opt.step()
    # the trust region (27) as the paper's: the Adam steps' move theta - theta_0 shortened until D <= delta and
    # until the augmented Lagrangian is below its value at u_i (Adam's path may end uphill: docs/experiments.md)
    theta1 = flat_params(actor)
    fraction, shortened, g1 = 1.0, 0, None
    with torch.no_grad():
        while True:
            set_flat_params(actor, theta0 + fraction * (theta1 - theta0))
            d = float(((actor(states) - u_old) ** 2).sum(-1).mean())
            if d <= delta and not (descent and float(merit(actor)) > merit0):
                g1 = _pieces_within(max_rise, g0, constraint, actor)
                if g1 is not False:  # the pieces at the accepted point (None: not computed)
                    break
            if shortened == backtracks:  # none within the trust region: u_i kept
                set_flat_params(actor, theta0)
                fraction, d, g1 = 0.0, 0.0, None
                break
            fraction, shortened = fraction * backtrack_ratio, shortened + 1
        if g1 is None:
            g1 = constraint(actor, None) if multipliers.numel() else multipliers
        objective1 = float(objective(actor))
    new = (multipliers + penalty * g1).clamp(min=0.0)  # the multipliers' update
    c1 = float(g1.max()) if g1.numel() else -1.0
    log = PIMLog(
        "lagrangian", float(new.sum()), 0.0, 0.0, 0.0, 0.0, c0, fraction, shortened, fraction > 0, objective0,
        objective1, c1, d, int((new > 0).sum()),
    )  # fmt: skip
    return log, new


def _pieces_within(
    max_rise: float | None, g0: torch.Tensor, constraint: Pieces, actor: nn.Module
) -> torch.Tensor | bool | None:
    """The pieces of ``constraint`` (S,) if every one is at most max(0, g0) + max_rise, else False; None without a
    check or pieces (then nothing is computed)."""
    if max_rise is None or not g0.numel():
        return None
    g = constraint(actor, None)
    return g if bool((g <= g0.clamp(min=0.0) + max_rise).all()) else False


def newton_fraction(objective: Scalar, actor: nn.Module, params: list, g: torch.Tensor, step: torch.Tensor) -> float:
    """min(1, t*) with t* = -g'd / d'(grad^2 J)d the minimiser of the objective's quadratic model J(theta0 + t d)
    ~ J + t g'd + t^2 / 2 d'(grad^2 J)d along the step d (its curvature by one double-backward pass); 1 where the
    model has no minimum along d (g'd >= 0 or curvature <= 0): the trust region alone bounds the step. The actor
    is at theta0; its gradient is taken again with a graph (the first one's graph would not survive the cutting
    planes, which write the parameters in place)."""
    slope = float(g @ step)
    if slope >= 0:
        return 1.0
    grad = _flat_grad(objective(actor), params, create_graph=True)
    curvature = float(_flat_grad(grad @ step, params) @ step)  # d' (grad^2 J) d
    return min(1.0, -slope / curvature) if curvature > 0 else 1.0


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
    return PIMLog("gradient", nan, nan, nan, nan, nan, nan, 1.0, 0, True, before, after, nan, nan, 0)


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
