"""Policy evaluation (PEV), eqs. (40), (42)-(45), and the fit of the constraint-cost network, eqs. (62)-(65).

The rollout part of the target (40) depends on the policy pair only, so it is computed once per PI iteration;
each inner iteration j recomputes the bootstrap term with the critic V_{i,j-1} and regresses V_{i,j} on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from sadp_mf.sadp.rollout import Rollouts


@dataclass(frozen=True)
class PEVResult:
    iterations: int
    residual: float  # mean |V_{j+1} - V_j| on the samples at the last inner iteration
    loss: float  # final mean squared evaluation error, eq. (42)


def minibatches(n: int, steps: int, minibatch: int, gen: torch.Generator) -> torch.Tensor:
    """The row indices of `steps` random minibatches of min(minibatch, n) rows out of n: (steps, b). Drawn
    before the regression, so that it can run elsewhere (a worker process) on the same random numbers."""
    b = min(minibatch, n)
    return torch.stack([torch.randint(n, (b,), generator=gen) for _ in range(steps)])


def _squared_error(e: torch.Tensor, expectile: float) -> torch.Tensor:
    """Per element: 1/2 e^2 (eqs. (42), (63)), or with expectile != 1/2 the asymmetric tau e^2 where e < 0 and
    (1 - tau) e^2 above (eq. (63) with asymmetric weights)."""
    return 0.5 * e**2 if expectile == 0.5 else torch.where(e < 0, expectile, 1.0 - expectile) * e**2


def _regress(net, opt, features, target, batches: torch.Tensor, expectile: float = 0.5) -> float:
    """Adam on 1/2 (net.head(features) - target)^2, one step per row of `batches` (minibatch row indices,
    (steps, b)); features (N, F) are fixed inputs, target (N,) or (N, K) like the head's output.

    With expectile tau != 1/2 the squared error is weighted tau where the net is below its target and 1 - tau
    where above (expectile regression): tau > 1/2 fits an upper expectile, a net that errs on the high side."""
    loss = torch.tensor(0.0)
    for idx in batches:
        loss = _squared_error(net.head(features[idx]) - target[idx], expectile).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()  # Adam on eq. (45) / (65)
    return float(loss.detach())


def _regress_slopes(
    net, opt, roll: Rollouts, target, slopes, weight: float, batches: torch.Tensor, expectile: float = 0.5
) -> None:
    """``_regress``'s steps on J_c with the action slope's squared error beside the value's (Sobolev training):
    1/2 e^2 (expectile-weighted, or the sequence head's per step) + weight / 2 ||dJ_c/du - slope||^2, the
    network's slope by ``ConstraintCost.head_and_slope``. slopes (N, m) in h units per unit of u, or (R, m) for
    the first R < N rows only (the slope term then the mean over a minibatch's rows that have one); weight in
    u^2."""
    R = slopes.shape[0]
    for idx in batches:
        out, _, slope = net.head_and_slope(roll.x0[idx], roll.u0[idx], roll.w0[idx])
        if R < target.shape[0]:
            has = idx < R
            err = ((slope - slopes[idx.clamp(max=R - 1)]) ** 2).sum(-1)
            slope_loss = torch.where(has, err, 0.0).sum() / has.sum().clamp(min=1)
        else:
            slope_loss = ((slope - slopes[idx]) ** 2).sum(-1).mean()
        loss = _squared_error(out - target[idx], expectile).mean() + 0.5 * weight * slope_loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()


def regress_value_slopes(critic, opt, features, target, batches, starts, slopes, weight: float, start_batches) -> float:
    """``_regress``'s steps with the action slope's squared error at the episodes' starts beside the values
    (Sobolev training): 1/2 (V - target)^2 on the rows of `batches` + weight / 2 ||dV/du - slope||^2 on the starts
    of the same row of `start_batches`. starts: (x, u, w) of the E starts; slopes (E, m)."""
    value = torch.tensor(0.0)
    x, u, w = starts
    for idx, sidx in zip(batches, start_batches, strict=True):
        value = 0.5 * ((critic.head(features[idx]) - target[idx]) ** 2).mean()  # eq. (45)
        slope = critic.action_slope(x[sidx], u[sidx], w[sidx])
        loss = value + 0.5 * weight * ((slope - slopes[sidx].to(slope.dtype)) ** 2).sum(-1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return float(value.detach())


def evaluate_policy(
    critic: nn.Module,
    opt: torch.optim.Optimizer,
    roll: Rollouts,
    *,
    actor: nn.Module,
    disturbance: nn.Module,
    gamma: float,
    n_p: int,
    eps: float,
    max_iters: int,
    steps_per_iter: int,
    minibatch: int,
    gen: torch.Generator,
) -> PEVResult:
    """Inner loop of Algorithm 1, step 5: until mean |V_{j+1} - V_j| < eps_j or j_N iterations."""
    with torch.no_grad():  # the samples' features do not change over the inner loop: computed once
        features = critic.features(roll.x0, roll.u0, roll.w0)
        if roll.x_boot is not None:
            boot = critic.features(roll.x_boot, actor(roll.x_boot), disturbance(roll.x_boot))
        v_prev = critic.head(features)

    def target() -> torch.Tensor:
        t = roll.ret.clone()  # Monte Carlo: no bootstrap
        if roll.x_boot is not None:
            t += gamma**n_p * critic.head(boot)  # eq. (44), V_{i,j-1} at x_{t+N_p}
        return t

    return inner_loop(critic, opt, features, v_prev, target, eps, max_iters, steps_per_iter, minibatch, gen)


def inner_loop(
    critic, opt, features, v_prev, target, eps, max_iters, steps_per_iter, minibatch, gen, regress=None
) -> PEVResult:
    """The inner iterations j of PEV: ``target()`` (evaluated without gradient, with the critic V_{i,j-1}) and a
    regression of V_{i,j} on it (eqs. (43), (45)), until mean |V_{j+1} - V_j| < eps or max_iters iterations.
    features (N, F) are the samples' fixed inputs, v_prev (N,) the critic's values on them before the loop;
    ``regress(y, batches)``: the regression's steps, if not ``_regress``'s."""
    residual, loss, j = float("inf"), float("nan"), 0
    for j in range(1, max_iters + 1):  # noqa: B007 - j is reported after the loop
        with torch.no_grad():
            y = target()
        batches = minibatches(y.shape[0], steps_per_iter, minibatch, gen)
        if regress is None:
            loss = _regress(critic, opt, features, y, batches)  # eqs. (43), (45)
        else:
            loss = regress(y, batches)
        with torch.no_grad():
            v = critic.head(features)
            residual = float((v - v_prev).abs().mean())
            v_prev = v
        if residual < eps:
            break
    return PEVResult(j, residual, loss)


def fit_constraint_cost(
    net: nn.Module,
    opt: torch.optim.Optimizer,
    roll: Rollouts,
    target: torch.Tensor,
    *,
    batches: torch.Tensor,
    expectile: float = 0.5,
    slopes: torch.Tensor | None = None,
    slope_weight: float = 0.0,
) -> float:
    """Algorithm 1, step 4: regress J_c(x, u, w) on the rollout targets (eq. 64, in the form of constraint.py),
    one Adam step per row of `batches` (``minibatches``); expectile > 1/2 fits an upper expectile (see _regress).
    A sequence head (nets.ConstraintCost) regresses the rollouts' h sequences, of which J_c is computed.
    With `slopes` (the targets' dJ_c/du, (N, m)) and `slope_weight` > 0, each step also matches the network's
    action slope (``_regress_slopes``).

    Returns the mean absolute error of J_c after the fit.
    """
    with torch.no_grad():
        features = net.features(roll.x0, roll.u0, roll.w0)
        target = target.to(features.dtype)  # the network's precision
        fit_to = roll.h_seq.to(features.dtype) if net.sequence else target  # eq. (64)'s h(x_{t+l}), or J_c
        if net.sequence and net.net[-1].out_features != fit_to.shape[-1]:
            raise ValueError(f"sequence head of {net.net[-1].out_features} steps, rollouts of {fit_to.shape[-1]}")
    if slopes is not None and slope_weight > 0:
        _regress_slopes(net, opt, roll, fit_to, slopes.to(features.dtype), slope_weight, batches, expectile)
    else:
        _regress(net, opt, features, fit_to, batches, expectile)
    with torch.no_grad():
        return float((net.value(features, roll.x0) - target).abs().mean())
