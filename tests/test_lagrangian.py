"""The state-wise augmented-Lagrangian PIM (pim.method: lagrangian) against KKT answers."""

import torch
from torch import nn

from sadp_mf.sadp.improvement import TrustRegion, improve_by_lagrangian


class _Gain(nn.Module):
    """u = theta * x_0: one parameter, so that the constrained optimum and its multiplier are known in closed form."""

    def __init__(self, theta: float):
        super().__init__()
        self.theta = nn.Parameter(torch.tensor([theta], dtype=torch.float64))

    def forward(self, x):
        return self.theta * x[:, :1]


def _settings(delta=1e-2):
    return TrustRegion(delta=delta, damping=1e-3, cg_iters=10, backtracks=12, backtrack_ratio=0.7)


def _solve(seed: int, states: int, bound: float, pims: int):
    """min mean (theta x - 1)^2 over x uniform in [0.5, 1.5] s.t. u(1) - bound <= 0 (theta <= bound), by `pims`
    PIMs from theta = 0. Returns (theta, lambda, the last log, x)."""
    torch.manual_seed(seed)
    x = 0.5 + torch.rand(states, 1, dtype=torch.float64)
    actor = _Gain(0.0)
    opt = torch.optim.Adam(actor.parameters(), lr=0.02)
    xk = torch.ones(1, 1, dtype=torch.float64)

    def objective(a):
        return ((a(x) - 1.0) ** 2).mean()

    def constraint(a, index):
        g = a(xk)[:, 0] - bound
        return g if index is None else g[index]

    lam = torch.zeros(1, dtype=torch.float64)
    for _ in range(pims):
        log, lam = improve_by_lagrangian(
            actor, opt, x, objective=objective, constraint=constraint, multipliers=lam, steps=20, penalty=10.0,
            proximal=0.0, settings=_settings(),
        )  # fmt: skip
        assert log.distance <= 1e-2 * (1 + 1e-9)  # eq. (27) every PIM
    return float(actor.theta), float(lam), log, x[:, 0]


def test_converges_to_the_kkt_point_with_its_multiplier():
    # the unconstrained optimum theta = mean x / mean x^2 ~ 0.92, so theta <= 0.5 binds; at theta = 0.5
    # stationarity gives lambda* = -f'(0.5) = -2 mean(x (0.5 x - 1))
    theta, lam, _, x = _solve(0, 512, 0.5, 150)
    lam_star = float(-2 * (x * (0.5 * x - 1.0)).mean())
    assert abs(theta - 0.5) < 2e-3
    assert abs(lam - lam_star) < 0.05 * lam_star


def test_inactive_constraint_keeps_a_zero_multiplier_and_the_unconstrained_optimum():
    theta, lam, log, x = _solve(1, 256, 2.0, 100)  # theta <= 2: never binding
    assert lam == 0.0 and log.pieces == 0
    assert abs(theta - float(x.mean() / (x**2).mean())) < 1e-3


def test_multiplier_update_and_trust_region_of_one_pim():
    # the returned multipliers are max(0, lambda + rho g(theta_{i+1})) at every state, the move is shortened into
    # D <= delta, and a state far below its bound with lambda = 0 is left out of the Adam steps without changing
    # the update
    from sadp_mf.nets import Actor

    torch.manual_seed(2)
    actor = Actor(torch.ones(2), torch.tensor([0.79]), [8], "tanh").double()
    states = torch.rand(128, 2, dtype=torch.float64) * 2 - 1
    xk = states[:4]
    with torch.no_grad():
        u_ref = actor(xk)[:, 0].clone()
    offsets = torch.tensor([0.01, 0.0, -0.01, -1.0], dtype=torch.float64)  # the last piece is far below its bound

    def objective(a):
        return -a(states).mean()

    def constraint(a, index):
        g = a(xk)[:, 0] - u_ref + offsets
        return g if index is None else g[index]

    lam = torch.tensor([0.0, 0.3, 0.0, 0.0], dtype=torch.float64)
    delta = 2e-5  # the 30 Adam steps move D ~ 1.7e-4: shortened
    opt = torch.optim.Adam(actor.parameters(), lr=0.05)
    log, new = improve_by_lagrangian(
        actor, opt, states, objective=objective, constraint=constraint, multipliers=lam, steps=30, penalty=50.0,
        proximal=0.0, settings=_settings(delta),
    )  # fmt: skip
    with torch.no_grad():
        g1 = constraint(actor, None)
    torch.testing.assert_close(new, (lam + 50.0 * g1).clamp(min=0.0))
    assert 0 < log.distance <= delta * (1 + 1e-9) and log.step_size < 1.0  # shortened into the trust region
    assert float(new[3]) == 0.0


def test_descent_shortens_a_move_that_ends_uphill_until_the_lagrangian_falls():
    # min (theta - 1)^2 from theta = 0.9 by one Adam step of lr 0.5: it overshoots to theta = 1.4, uphill of the
    # start; without descent the move is kept (D within a loose trust region), with it shortened to a theta
    # where the objective is below its start (no constraint piece: the augmented Lagrangian is the objective)
    x = torch.ones(4, 1, dtype=torch.float64)

    def objective(a):
        return ((a(x) - 1.0) ** 2).mean()

    def constraint(a, index):
        return torch.zeros(0, dtype=torch.float64)

    thetas = {}
    for descent in (False, True):
        actor = _Gain(0.9)
        opt = torch.optim.Adam(actor.parameters(), lr=0.5)
        log, _ = improve_by_lagrangian(
            actor, opt, x, objective=objective, constraint=constraint, multipliers=torch.zeros(0, dtype=torch.float64),
            steps=1, penalty=10.0, proximal=0.0, settings=_settings(delta=10.0), descent=descent,
        )  # fmt: skip
        thetas[descent] = float(actor.theta)
        assert log.objective_after <= log.objective_before or not descent
    assert (thetas[False] - 1.0) ** 2 > 0.01  # uphill: the move as Adam left it
    assert (thetas[True] - 1.0) ** 2 < 0.01 and thetas[True] != 0.9  # shortened, not refused


def test_edge_proximal_shrinks_the_move_only_through_the_constraint_states_near_their_bound():
    # min mean (theta x - 1)^2 from theta = 0 under theta * 1 <= bound: the bound 0.01 puts the constraint state
    # within the PIM's reach (0.02 of its bound), 5.0 leaves it out; a large edge weight holds theta near 0 only in
    # the first case, and weight 0 is the plain PIM bit for bit
    x = 0.5 + torch.rand(64, 1, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    xk = torch.ones(1, 1, dtype=torch.float64)

    def pim(bound: float, weight: float, edge: bool = True) -> float:
        actor = _Gain(0.0)

        def constraint(a, index):
            g = a(xk)[:, 0] - bound
            return g if index is None else g[index]

        improve_by_lagrangian(
            actor, torch.optim.Adam(actor.parameters(), lr=0.01), x, objective=lambda a: ((a(x) - 1.0) ** 2).mean(),
            constraint=constraint, multipliers=torch.zeros(1, dtype=torch.float64), steps=10, penalty=10.0,
            proximal=0.0, settings=_settings(delta=10.0), edge_states=xk if edge else None, edge_proximal=weight,
        )  # fmt: skip
        return float(actor.theta)

    assert pim(0.01, 0.0) == pim(0.01, 0.0, edge=False)  # off: the PIM as without the option
    assert abs(pim(0.01, 1000.0)) < 0.2 * abs(pim(0.01, 0.0))  # near its bound: the move held small
    assert pim(5.0, 1000.0) == pim(5.0, 0.0)  # far from its bound: the state is not in the PIM's index


def test_the_objective_of_the_actions_gives_the_same_pim():
    # the Adam steps with objective_of_actions (the actor run once on the states for the objective and D) are the
    # same loss as with the objective of the actor, so the same PIM to rounding
    x = 0.5 + torch.rand(64, 1, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    xk = torch.ones(1, 1, dtype=torch.float64)

    def pim(shared: bool, of_actions=lambda u: ((u - 1.0) ** 2).mean()) -> tuple[float, float]:
        actor = _Gain(0.0)

        def constraint(a, index):
            g = a(xk)[:, 0] - 0.6
            return g if index is None else g[index]

        _, lam = improve_by_lagrangian(
            actor, torch.optim.Adam(actor.parameters(), lr=0.05), x, objective=lambda a: ((a(x) - 1.0) ** 2).mean(),
            constraint=constraint, multipliers=torch.ones(1, dtype=torch.float64), steps=15, penalty=10.0,
            proximal=0.5, settings=_settings(delta=10.0),
            objective_of_actions=of_actions if shared else None,
        )  # fmt: skip
        return float(actor.theta), float(lam)

    (theta_a, lam_a), (theta_b, lam_b) = pim(False), pim(True)
    assert theta_a > 0.1  # it moved, against an active multiplier
    assert abs(theta_a - theta_b) < 1e-12 and abs(lam_a - lam_b) < 1e-12
    assert abs(pim(True, lambda u: ((u - 0.5) ** 2).mean())[0] - theta_a) > 1e-3  # the option is what the steps use


def test_max_rise_shortens_a_move_that_lifts_a_state_the_adam_steps_left_out():
    # min mean (theta x - 1)^2 from theta = 0 with a piece g = 2 theta - 0.5 - 1.0: at theta = 0 it is 1.5 below
    # its bound, beyond the PIM's reach, so the Adam steps ignore it and move theta to ~0.9, where g = +0.3; with
    # max_rise 0.01 the move is shortened until g <= 0.01 (theta <= 0.755), not refused
    x = 0.5 + torch.rand(64, 1, dtype=torch.float64, generator=torch.Generator().manual_seed(0))

    def objective(a):
        return ((a(x) - 1.0) ** 2).mean()

    def constraint(a, index):
        g = 2.0 * a.theta - 1.5
        return g if index is None else g[index]

    thetas = {}
    for rise in (None, 0.01):
        actor = _Gain(0.0)
        opt = torch.optim.Adam(actor.parameters(), lr=0.1)
        improve_by_lagrangian(
            actor, opt, x, objective=objective, constraint=constraint, multipliers=torch.zeros(1, dtype=torch.float64),
            steps=40, penalty=10.0, proximal=0.0, settings=_settings(delta=10.0), max_rise=rise,
        )  # fmt: skip
        thetas[rise] = float(actor.theta)
    assert 2 * thetas[None] - 1.5 > 0.1  # the piece rose far above its bound
    assert 0.5 < thetas[0.01] and 2 * thetas[0.01] - 1.5 <= 0.01  # shortened to within the rise


def test_a_screened_pim_takes_the_same_step_and_differentiates_only_the_live_pieces():
    # 64 pieces within the PIM's reach, some above their bound, some with a multiplier: with a float32 screen each
    # Adam step differentiates only those within SCREEN_TOL of a non-zero term, and the PIM ends where the one
    # that differentiates all of them ends, to rounding
    import copy

    from sadp_mf.nets import Actor

    torch.manual_seed(3)
    actor0 = Actor(torch.ones(2), torch.tensor([0.79]), [16], "tanh").double()
    states = torch.rand(256, 2, dtype=torch.float64) * 2 - 1
    xk = torch.rand(64, 2, dtype=torch.float64) * 2 - 1
    with torch.no_grad():
        u_ref = actor0(xk)[:, 0].clone()
    offsets = torch.linspace(-0.015, 0.01, 64, dtype=torch.float64)
    lam0 = torch.zeros(64, dtype=torch.float64)
    lam0[::8] = 0.2
    differentiated: list[int] = []

    def objective(a):
        return -a(states).mean()

    def constraint(a, index):
        x, u, o = (xk, u_ref, offsets) if index is None else (xk[index], u_ref[index], offsets[index])
        if torch.is_grad_enabled():
            differentiated.append(x.shape[0])
        return a(x)[:, 0] - u + o

    def screen(a, index):
        return copy.deepcopy(a).float()(xk[index].float())[:, 0] - u_ref[index].float() + offsets[index].float()

    ends = []
    for scr in (None, screen):
        actor = copy.deepcopy(actor0)
        opt = torch.optim.Adam(actor.parameters(), lr=0.02)
        differentiated.clear()
        log, new = improve_by_lagrangian(
            actor, opt, states, objective=objective, constraint=constraint, multipliers=lam0, steps=30,
            penalty=50.0, proximal=0.1, settings=_settings(1.0), screen=scr,
        )  # fmt: skip
        ends.append((torch.nn.utils.parameters_to_vector(actor.parameters()).detach(), new, list(differentiated)))
    (theta, lam, every), (theta_s, lam_s, live) = ends
    torch.testing.assert_close(theta_s, theta, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(lam_s, lam, rtol=1e-9, atol=1e-12)
    assert every == [64] * 30 and len(live) == 30 and 0 < max(live) < 64  # fewer pieces, in every step
    assert float(lam.sum()) > 0 and 0 < int((lam > 0).sum()) < 64  # live and dead pieces at the end


def test_a_mixed_precision_pim_takes_the_float64_step_to_float32_rounding():
    # objective32: the objective's and D's gradient on float32 copies, the live pieces' in float64; the PIM ends
    # where the float64 one ends, to float32's rounding of the gradient (not bit for bit), and with the same
    # multipliers; a different float32 objective moves it elsewhere (the steps use it)
    import copy

    from sadp_mf.nets import Actor

    torch.manual_seed(4)
    actor0 = Actor(torch.ones(2), torch.tensor([0.79]), [16, 16], "tanh").double()
    states = torch.rand(512, 2, dtype=torch.float64) * 2 - 1
    xk = torch.rand(32, 2, dtype=torch.float64) * 2 - 1
    target = 0.3 * torch.sin(3 * states[:, :1])
    with torch.no_grad():
        u_ref = actor0(xk)[:, 0].clone()
    offsets = torch.linspace(-0.01, 0.01, 32, dtype=torch.float64)

    def of_actions(u):
        return ((u - target.to(u.dtype)) ** 2).mean()

    def constraint(a, index):
        x, u, o = (xk, u_ref, offsets) if index is None else (xk[index], u_ref[index], offsets[index])
        return a(x)[:, 0] - u + o

    def pim(objective32):
        actor = copy.deepcopy(actor0)
        opt = torch.optim.Adam(actor.parameters(), lr=0.01)
        log, lam = improve_by_lagrangian(
            actor, opt, states, objective=lambda a: of_actions(a(states)), constraint=constraint,
            multipliers=torch.zeros(32, dtype=torch.float64), steps=40, penalty=50.0, proximal=0.1,
            settings=_settings(1.0), objective_of_actions=of_actions, objective32=objective32,
        )  # fmt: skip
        return torch.nn.utils.parameters_to_vector(actor.parameters()).detach(), lam, log

    (theta, lam, log), (theta32, lam32, log32) = pim(None), pim(of_actions)
    theta0 = torch.nn.utils.parameters_to_vector(actor0.parameters()).detach()
    move = float((theta - theta0).norm())
    assert move > 1e-2 and log.accepted and log32.accepted and float(lam.sum()) > 0  # it moved, pieces bind
    assert 0 < float((theta32 - theta).norm()) < 1e-4 * move  # float32's rounding, no more
    torch.testing.assert_close(lam32, lam, rtol=1e-3, atol=1e-6)
    other, _, _ = pim(lambda u: ((u - 0.5 * target.float()) ** 2).mean())
    assert float((other - theta).norm()) > 1e-2 * move  # a hundred times the rounding allowed above
