"""The PIM's trust-region pieces against brute force: CG, the dual solver in every case, the line search."""

import math

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from sadp_mf.sadp.trust_region import conjugate_gradient, line_search, solve_bundle, solve_dual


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


def _brute_pieces(H, g, B, c, delta, starts, ftol=1e-12):
    """min g'x s.t. c_k + b_k'x <= 0 for every column b_k of B (P, K), x'Hx/2 <= delta, by SLSQP from each of
    ``starts``; the best feasible answer (None if none is)."""
    Hn, gn, Bn, cn = H.numpy(), g.numpy(), B.numpy(), np.asarray(c, dtype=float)
    cons = [
        {"type": "ineq", "fun": lambda x: -(cn + Bn.T @ x)},
        {"type": "ineq", "fun": lambda x: delta - 0.5 * x @ Hn @ x},
    ]
    best = None
    for x0 in starts:
        r = minimize(lambda x: gn @ x, x0, constraints=cons, method="SLSQP", options={"ftol": ftol, "maxiter": 500})
        ok = (cn + Bn.T @ r.x).max() <= 1e-7 and 0.5 * r.x @ Hn @ r.x <= delta + 1e-7
        if ok and (best is None or r.fun < best.fun):
            best = r
    return best


def _brute(H, g, b, c, delta):
    """min g'x s.t. c + b'x <= 0, x'Hx/2 <= delta, by SLSQP from many starts."""
    starts = [np.random.default_rng(s).normal(size=g.shape[0]) * 0.1 for s in range(20)]
    return _brute_pieces(H, g, b[:, None], [c], delta, starts)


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


def _bundle(H, g, B, c, delta):
    hvp = lambda v: H @ v  # noqa: E731
    Hinv_B = torch.stack([conjugate_gradient(hvp, B[:, k], 50) for k in range(B.shape[1])], 1)
    return solve_bundle(g, B, c, delta, conjugate_gradient(hvp, g, 50), Hinv_B)


@pytest.mark.parametrize("seed", [4, 5, 6])
def test_bundle_of_pieces_matches_brute_force_with_several_constraints(seed):
    # min g'x s.t. c_k + b_k'x <= 0 (K = 3 pieces of a max), x'Hx/2 <= delta: the aggregated analytic step must
    # satisfy every piece and reach the brute-force optimum
    H, g, _ = _problem(seed, n=5)
    rng = np.random.default_rng(seed)
    B = torch.tensor(rng.normal(size=(5, 3)))
    B[:, 0] = -g + 0.2 * B[:, 0]  # the objective's descent raises the pieces: they bind
    B[:, 1] = -g + 0.2 * B[:, 1]
    c = torch.tensor([-0.01, -0.02, -0.5])
    delta = 0.01
    sol, weights = _bundle(H, g, B, c, delta)
    Hn, gn, Bn, cn = H.numpy(), g.numpy(), B.numpy(), c.numpy()
    ref = _brute_pieces(H, g, B, cn, delta, [np.random.default_rng(s).normal(size=5) * 0.05 for s in range(10)])
    x = sol.step.numpy()
    assert (cn + Bn.T @ x).max() <= 1e-6  # every piece, not just the maximiser's
    assert 0.5 * x @ Hn @ x <= delta * (1 + 1e-6)
    assert gn @ x == pytest.approx(ref.fun, abs=1e-5)
    assert sol.case == "active" and float(weights.sum()) == pytest.approx(1.0)
    # the single-gradient step of the maximiser alone violates the other binding piece
    single = _solve(H, g, B[:, 0], float(c[0]), delta).step.numpy()
    assert (cn + Bn.T @ single).max() > 1e-4


@pytest.mark.parametrize("shift", [0.0, 0.02])
def test_bundle_with_the_optimum_inside_the_trust_region_and_more_pieces_than_parameters(shift):
    # g = -(b_1 + b_2) lies in -cone(B): the linearised optimum sits inside the trust region (the optimal
    # multiplier of the trust region is 0); K = 8 > P = 3 makes S singular. The step must still keep every row
    # and reach the brute-force optimum (the aggregated closed form would divide by a vanishing multiplier)
    H, _, _ = _problem(7, n=3)
    rng = np.random.default_rng(7)
    B = torch.tensor(rng.normal(size=(3, 8)))
    g = -(B[:, 0] + B[:, 1])
    c = torch.tensor(-0.05 + 0.01 * rng.random(8)) + torch.tensor([shift] + [0.0] * 7)
    delta = 1.0
    sol, _ = _bundle(H, g, B, c, delta)
    Hn, gn, Bn, cn = H.numpy(), g.numpy(), B.numpy(), c.numpy()
    ref = _brute_pieces(H, g, B, cn, delta, [np.zeros(3)], ftol=1e-14)
    x = sol.step.numpy()
    assert (cn + Bn.T @ x).max() <= 1e-7
    assert 0.5 * x @ Hn @ x <= delta * (1 + 1e-9)
    assert gn @ x == pytest.approx(ref.fun, abs=1e-6)


def test_bundle_is_the_single_dual_for_one_piece_and_recovers_when_no_point_is_feasible():
    H, g, b = _problem(7)
    delta = 0.01
    one, _ = _bundle(H, g, b[:, None], torch.tensor([-0.05]), delta)
    torch.testing.assert_close(one.step, _solve(H, g, b, -0.05, delta).step)
    # two opposed pieces that no step in the trust region can both satisfy: recovery lowers the max of them
    B = torch.stack([b, -b], 1)
    c = torch.tensor([0.5, 0.5])
    sol, w = _bundle(H, g, B, c, delta)
    assert sol.case == "recovery"
    assert float((c + B.T @ sol.step).max()) <= 0.5 + 1e-9


def test_batched_conjugate_gradient_matches_column_by_column():
    H, g, b = _problem(8, n=6)
    rhs = torch.stack([g, b, g - 2 * b], 1)
    X = conjugate_gradient(lambda V: H @ V, rhs, iters=50)
    for k in range(3):
        torch.testing.assert_close(X[:, k], conjugate_gradient(lambda v: H @ v, rhs[:, k], iters=50))


def _pim_step(actor, states, objective, constraint, constraint_now=None, **kw):
    """One PIM on a toy actor: delta = damping = 1e-3, 30 CG iterations, backtracking by 0.7."""
    from sadp_mf.sadp.improvement import TrustRegion, improve_policy

    settings = TrustRegion(delta=1e-3, damping=1e-3, cg_iters=30, backtrack_ratio=0.7, **kw)
    return improve_policy(
        actor, states, objective=objective, constraint=constraint, settings=settings, constraint_now=constraint_now
    )


def test_pim_step_keeps_every_piece_of_the_max_and_the_trust_region():
    # a small actor; the objective pulls u(x) up everywhere, three pieces forbid u(x_k) > u_0(x_k) + 0.01: every
    # accepted step lowers the objective, keeps every piece <= 0 (not only the maximiser's) and D <= delta
    from sadp_mf.nets import Actor

    torch.manual_seed(0)
    actor = Actor(torch.ones(2), torch.tensor([0.79]), [8], "tanh").double()
    states = torch.rand(256, 2, dtype=torch.float64) * 2 - 1
    xk = states[:3]
    with torch.no_grad():
        u_ref = actor(xk)[:, 0].clone()

    def objective(a):
        return -a(states).mean()

    def constraint(a, index):
        v = a(xk)[:, 0] - u_ref - 0.01
        return v if index is None else v[index]

    for _ in range(5):
        log = _pim_step(actor, states, objective, constraint, backtracks=15, margin=0.002, pieces=3, window=0.05)
        with torch.no_grad():
            assert float(constraint(actor, None).max()) <= 1e-12
        assert log.distance <= 1e-3 * (1 + 1e-9)
        assert log.accepted and log.objective_after < log.objective_before


def test_gauss_newton_products_equal_the_hessian_of_the_distance():
    # H of D(theta) = mean ||u_theta(x) - u_0(x)||^2 at theta0, by double backward, against (2/N) J'J v
    from sadp_mf.nets import Actor
    from sadp_mf.sadp.improvement import _output_jacobian

    torch.manual_seed(1)
    actor = Actor(torch.ones(2), torch.tensor([0.79]), [8], "relu").double()
    x = torch.rand(64, 2, dtype=torch.float64) * 2 - 1
    params = list(actor.parameters())
    with torch.no_grad():
        u0 = actor(x)
    d = ((actor(x) - u0) ** 2).sum(-1).mean()
    grad = torch.cat([g.reshape(-1) for g in torch.autograd.grad(d, params, create_graph=True)])
    v = torch.randn(grad.shape[0], dtype=torch.float64)
    hv = torch.cat([h.reshape(-1) for h in torch.autograd.grad(grad @ v, params)])
    J = _output_jacobian(actor, x)
    assert J.shape == (64, grad.shape[0])
    torch.testing.assert_close((2.0 / 64) * (J.T @ (J @ v)), hv)


def test_cutting_planes_add_the_pieces_that_rise_outside_the_bundle():
    # 40 pieces u(x_k) <= u_0(x_k) + 0.01..0.014 and a bundle of the one nearest its bound: the single-gradient
    # step raises the other pieces at first order; with cutting planes the pieces that end above the bound at the
    # proposed step join the bundle; either way the accepted step keeps every piece
    from sadp_mf.nets import Actor

    torch.manual_seed(0)
    states = torch.rand(256, 2, dtype=torch.float64) * 2 - 1
    xk = states[:40]
    for cuts in (0, 3):
        torch.manual_seed(0)
        actor = Actor(torch.ones(2), torch.tensor([0.79]), [8], "tanh").double()
        with torch.no_grad():
            u_ref = actor(xk)[:, 0].clone()

        def constraint(a, index, u_ref=u_ref):
            v = a(xk)[:, 0] - u_ref - 0.01 - 0.004 * torch.arange(40, dtype=torch.float64) / 40
            return v if index is None else v[index]

        log = _pim_step(
            actor, states, lambda a: -a(states).mean(), constraint, backtracks=20, pieces=8, window=0.0, cut_rounds=cuts
        )
        with torch.no_grad():
            assert float(constraint(actor, None).max()) <= 1e-12
        assert log.accepted
        if cuts:
            assert log.pieces > 1


def test_nonnegative_qp_of_a_slightly_indefinite_matrix_stays_finite():
    import warnings

    import scipy.optimize

    from sadp_mf.sadp.trust_region import _nnqp

    # S from conjugate-gradient products can be slightly indefinite: here -1e-10 along e_2, where p < 0, so the
    # problem with S itself is unbounded below; the solve answers the clipped problem (eigenvalues floored at
    # 1e-12 of the largest) that its NNLS solves, finite and without overflow (the fallback overflowed before),
    # and NNLS's answer passes the clipped problem's conditions without the fallback
    S = np.array([[1.0, 0.0], [0.0, -1e-10]])

    def no_fallback(*args, **kwargs):
        raise AssertionError("NNLS's answer of the clipped problem passes its own optimality conditions")

    with warnings.catch_warnings(), pytest.MonkeyPatch.context() as mp:
        warnings.simplefilter("error")
        mp.setattr(scipy.optimize, "minimize", no_fallback)
        lam = _nnqp(S)(np.array([-1.0, -1e-3]))
    np.testing.assert_allclose(lam, [1.0, 1e-3 / 1e-12], rtol=1e-6)  # the clipped optimum, -p_2 / floor
    lam = _nnqp(np.array([[2.0, 1.0], [1.0, 2.0]]))(np.array([-1.0, 1.0]))  # positive definite: the exact optimum
    np.testing.assert_allclose(lam, [0.5, 0.0], atol=1e-9)


@pytest.mark.parametrize("newton", [False, True])
def test_newton_length_lands_on_a_quadratic_objectives_minimum_inside_the_trust_region(newton):
    # u(x) = theta'x (linear in its weights) and J = E (u(x) - u*(x))^2 with u* reachable: J is quadratic with the
    # Hessian of D itself, so the trust-region direction is Newton's and its minimum is u*, well inside a large
    # trust region. The Newton length stops there; the plain step runs to the boundary and the line search takes
    # whatever first lowers J (here: overshoots to the far side of u*).
    torch.manual_seed(0)
    actor = torch.nn.Linear(2, 1, bias=False).double()
    states = torch.rand(256, 2, dtype=torch.float64) * 2 - 1
    target = states @ torch.tensor([[0.3], [-0.2]], dtype=torch.float64) + actor(states).detach()

    def objective(a):
        return ((a(states) - target) ** 2).mean()

    def constraint(a, index):  # one piece, far from its bound
        v = 0.0 * a(states[:1])[:, 0] - 1.0
        return v if index is None else v[index]

    from sadp_mf.sadp.improvement import TrustRegion, improve_policy

    settings = TrustRegion(delta=1.0, damping=1e-6, cg_iters=10, backtracks=15, backtrack_ratio=0.7, newton=newton)
    log = improve_policy(actor, states, objective=objective, constraint=constraint, settings=settings)
    assert log.accepted
    if newton:
        assert log.objective_after < 1e-6 * log.objective_before
    else:
        assert log.objective_after > 1e-2 * log.objective_before
