"""The PIM's trust-region pieces against brute force: CG, the dual solver in every case, the line search."""

import math

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from sadp_mf.sadp.trust_region import conjugate_gradient, line_search, solve_dual


@pytest.fixture(autouse=True)
def _float64():
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def _problem(seed, n=4):
    g_ = np.random.default_rng(seed)
    M = g_.normal(size=(n, n))
    H = M @ M.T + 0.5 * np.eye(n)
    return torch.tensor(H), torch.tensor(g_.normal(size=n)), torch.tensor(g_.normal(size=n))


def _solve(H, g, b, c, delta):
    hvp = lambda v: H @ v  # noqa: E731
    return solve_dual(g, b, c, delta, conjugate_gradient(hvp, g, 50), conjugate_gradient(hvp, b, 50))


def _brute(H, g, b, c, delta):
    """min g'x s.t. c + b'x <= 0, x'Hx/2 <= delta, by SLSQP from many starts."""
    Hn, gn, bn = H.numpy(), g.numpy(), b.numpy()
    cons = [
        {"type": "ineq", "fun": lambda x: -(c + bn @ x)},
        {"type": "ineq", "fun": lambda x: delta - 0.5 * x @ Hn @ x},
    ]
    best = None
    for s in range(20):
        x0 = np.random.default_rng(s).normal(size=len(gn)) * 0.1
        r = minimize(lambda x: gn @ x, x0, constraints=cons, method="SLSQP", options={"ftol": 1e-12, "maxiter": 500})
        ok = c + bn @ r.x <= 1e-7 and 0.5 * r.x @ Hn @ r.x <= delta + 1e-7
        if ok and (best is None or r.fun < best.fun):
            best = r
    return best


def test_conjugate_gradient_solves_spd_system():
    H, g, _ = _problem(0, n=6)
    x = conjugate_gradient(lambda v: H @ v, g, iters=50)
    torch.testing.assert_close(H @ x, g, atol=1e-9, rtol=0)


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("c", [-50.0, -0.05, 0.0, 0.05])
def test_dual_matches_brute_force_when_feasible(seed, c):
    H, g, b = _problem(seed)
    delta = 0.01
    sol = _solve(H, g, b, c, delta)
    ref = _brute(H, g, b, c, delta)
    assert ref is not None
    x = sol.step
    assert c + float(b @ x) <= 1e-7
    assert 0.5 * float(x @ H @ x) <= delta * (1 + 1e-7)
    assert float(g @ x) == pytest.approx(ref.fun, abs=1e-6)
    if c == -50.0:
        assert sol.case == "unconstrained" and sol.lambda1 == 0.0


def test_active_case_has_positive_multiplier_and_tight_constraint():
    H, g, b = _problem(4)
    b = -g + 0.1 * b  # the objective's descent direction raises the constraint
    sol = _solve(H, g, b, 0.0, 0.01)
    assert sol.case == "active" and sol.lambda1 > 0
    assert float(b @ sol.step) == pytest.approx(0.0, abs=1e-9)


def test_infeasible_case_takes_the_recovery_step():
    H, g, b = _problem(5)
    delta = 0.01
    s = float(b @ torch.linalg.solve(H, b))
    c = 2.0 * math.sqrt(2 * delta * s)  # farther than the trust region reaches
    sol = _solve(H, g, b, c, delta)
    assert sol.case == "recovery"
    # the best a trust-region step can do for the constraint: argmin b'x s.t. x'Hx/2 <= delta
    expected = -math.sqrt(2 * delta / s) * torch.linalg.solve(H, b)
    torch.testing.assert_close(sol.step, expected, atol=1e-8, rtol=1e-6)
    assert c + float(b @ sol.step) < c


def test_line_search_never_leaves_the_trust_region_nor_raises_the_constraint():
    step = torch.ones(3)
    # objective improves along the step, constraint rises quadratically, distance grows quadratically
    ev = lambda s: (-float(s.sum()), -0.01 + float((s**2).sum()), float((s**2).sum()))  # noqa: E731
    res = line_search(
        step, ev, objective0=0.0, constraint0=-0.01, delta=0.005, recovery=False, ratio=0.8, max_backtracks=30
    )
    assert res.accepted
    obj, con, dist = ev(res.fraction * step)
    assert dist <= 0.005 and con <= 0.0
    full = ev(step)
    assert full[2] > 0.005  # the full step was outside the trust region and was refused
    # a constraint that only rises is never accepted
    ev2 = lambda s: (-float(s.sum()), 0.001 + float(s.abs().sum()), float((s**2).sum()) * 1e-6)  # noqa: E731
    assert not line_search(step, ev2, objective0=0.0, constraint0=0.0, delta=1.0, recovery=False).accepted
    # recovery: accepted only if the constraint decreases
    ev3 = lambda s: (float(s.sum()), 0.1 - float(s.sum()), 0.0)  # noqa: E731
    res3 = line_search(step, ev3, objective0=0.0, constraint0=0.1, delta=1.0, recovery=True)
    assert res3.accepted and ev3(res3.fraction * step)[1] < 0.1
    ev4 = lambda s: (float(s.sum()), 0.1 + float(s.sum()), 0.0)  # noqa: E731
    assert not line_search(step, ev4, objective0=0.0, constraint0=0.1, delta=1.0, recovery=True).accepted


def test_infeasible_start_accepts_the_active_step_that_restores_the_constraint():
    """c > 0 with a reachable feasible set: the dual's step trades objective for feasibility (CPO); the line
    search must accept it although the objective rises."""
    H = torch.eye(2)
    g, b = torch.tensor([-1.0, 0.3]), torch.tensor([1.0, 0.0])
    c, delta = 0.10, 0.01
    sol = _solve(H, g, b, c, delta)
    assert sol.case == "active"
    ev = lambda s: (float(g @ s), c + float(b @ s), 0.5 * float(s @ s))  # noqa: E731 - exact linear model
    res = line_search(sol.step, ev, objective0=0.0, constraint0=c, delta=delta * (1 + 1e-9), recovery=False)
    assert res.accepted and res.constraint < c and res.objective > 0
