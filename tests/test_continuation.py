"""The PIM's J_c with the continuation (sadp/continuation.py, (C1)) on a linear plant whose sequence network is
exact: (C1) errs at second order in the policy's move, the plain J_c(x_0, u'(x_0)) at first order."""

import torch

from sadp_mf.sadp.constraint import safe_cost
from sadp_mf.sadp.continuation import Continuation

A = torch.tensor([[1.0, 0.2], [0.0, 0.9]], dtype=torch.float64)
B = torch.tensor([[0.0], [0.2]], dtype=torch.float64)
E = torch.tensor([[0.0], [0.1]], dtype=torch.float64)
C = torch.tensor([1.0, 0.3], dtype=torch.float64)  # the observable the sequence predicts
K0 = torch.tensor([[1.0, 1.5]], dtype=torch.float64)  # u_i = -K0 x
N, TAU = 6, 0.05


class _Box:
    def h(self, x):
        return x[..., 0]


class LinearSequence:
    """y_l(x, u, w) = C (M^l x_1 + sum_{k<l} M^k E w), x_1 = A x + B u + E w, M = A - B K0: the exact sequence
    of C x_{l+1} under u_i and the held w."""

    scale = torch.ones(1, dtype=torch.float64)
    box, gamma_c, temperature, level = _Box(), 1.0, TAU, 0.0

    def __init__(self):
        M = A - B @ K0
        self.rows = torch.stack([C @ torch.linalg.matrix_power(M, k) for k in range(N)])  # (N, n)
        self.held = torch.cumsum(torch.cat([torch.zeros(1, 1, dtype=torch.float64), self.rows[:-1] @ E]), 0)

    def features(self, x, u, w):
        return torch.cat([x @ A.T + u @ B.T + w @ E.T, w], -1)  # x_1, w

    def head(self, z):
        return z[:, :2] @ self.rows.T + z[:, 2:] @ self.held.T

    def sequence_slopes(self, x, u, w):
        return (self.rows @ B).expand(x.shape[0], N, 1)


def _rollout(x0, gain, w, steps):
    xs, x = [], x0
    for _ in range(steps):
        x = x @ A.T - (x @ gain.T) @ B.T + w @ E.T
        xs.append(x)
    return torch.stack(xs, 1)  # (B, steps, n)


def test_the_continuation_errs_at_second_order_in_the_move_where_the_plain_j_c_errs_at_first():
    gen = torch.Generator().manual_seed(0)
    x0 = 0.3 * torch.rand((5, 2), generator=gen, dtype=torch.float64)
    ws = [torch.full((1,), 0.05, dtype=torch.float64), torch.full((1,), -0.05, dtype=torch.float64)]
    advs = [lambda x, w=w: w.expand(x.shape[0], 1) for w in ws]
    net = LinearSequence()
    paths = torch.stack([_rollout(x0, K0, w.expand(5, 1), N - 1) for w in ws])  # (S, C, K, n) under u_i
    cont = Continuation(paths)
    cont.freeze(net, lambda x: -x @ K0.T, advs)
    direction = torch.tensor([[0.6, -0.8]], dtype=torch.float64)
    errors = {}
    for delta in (0.1, 0.05, 0.025):
        gain = K0 + delta * direction
        actor = lambda x, g=gain: -x @ g.T  # noqa: E731
        truth = torch.stack(
            [safe_cost(x0[:, 0], _rollout(x0, gain, w.expand(5, 1), N) @ C, 1.0, TAU) for w in ws]
        ).amax(0)
        plain = torch.stack(
            [safe_cost(x0[:, 0], net.head(net.features(x0, actor(x0), adv(x0))), 1.0, TAU) for adv in advs]
        ).amax(0)
        errors[delta] = (cont.safe_cost(net, actor, x0, advs, None) - truth).abs().max(), (plain - truth).abs().max()
    (c1, p1), (c2, p2), (c3, p3) = errors.values()
    assert c1 < 0.2 * p1  # the continuation is most of the plain constraint's error
    assert 3.0 < c1 / c2 < 5.0 and 3.0 < c2 / c3 < 5.0  # second order: a half move, a quarter of the error
    assert 1.6 < p1 / p2 < 2.4 and 1.6 < p2 / p3 < 2.4  # first order


def test_the_continuation_at_the_current_policy_is_the_plain_j_c_and_follows_new_episodes():
    net = LinearSequence()
    x0 = torch.tensor([[0.1, 0.2], [0.3, -0.1]], dtype=torch.float64)
    w = torch.full((1,), 0.05, dtype=torch.float64)
    advs = [lambda x: w.expand(x.shape[0], 1)]
    actor = lambda x: -x @ K0.T  # noqa: E731
    cont = Continuation(_rollout(x0, K0, w.expand(2, 1), 3).unsqueeze(0))
    cont.freeze(net, actor, advs)
    plain = safe_cost(x0[:, 0], net.head(net.features(x0, actor(x0), advs[0](x0))), 1.0, TAU)
    torch.testing.assert_close(cont.safe_cost(net, actor, x0, advs, None), plain, rtol=0, atol=0)
    torch.testing.assert_close(cont.safe_cost(net, actor, x0[1:], advs, torch.tensor([1])), plain[1:])
    new = torch.full((1, 1, 5, 2), 7.0, dtype=torch.float64)  # a new episode of state 1, longer than K
    cont.update(torch.tensor([1]), new)
    assert cont.paths.shape == (1, 2, 3, 2) and bool((cont.paths[0, 1] == 7.0).all())
    assert not bool((cont.paths[0, 0] == 7.0).any())


def test_the_pims_float32_screen_and_objective_are_the_learners_float64_ones_to_rounding():
    # the Monte-Carlo learner after one PI iteration (its PIM in mixed precision, pim.objective_dtype float32): the
    # screen (float32 copies, the actor's weights taken at each call) agrees with (C1)'s float64 pieces at u_i and
    # after a move of the actor, far within SCREEN_TOL; the float32 objective E V_i(x, u, w_i(x)) agrees with the
    # float64 critic's, in value and in its gradient in the actions, to float32's rounding
    import numpy as np

    from sadp_mf.config import load_config
    from sadp_mf.data.collect import collect
    from sadp_mf.plants.auv import make_plant
    from sadp_mf.sadp.algorithm import SADP
    from sadp_mf.sadp.improvement import SCREEN_TOL

    from .conftest import SMOKE
    from .test_constraint_fit import MC_SETS

    cfg = load_config(SMOKE, [*MC_SETS, "training.constraint_worker=false", "pim.objective_dtype=float32"])
    plant = make_plant(cfg)
    data = collect(plant, cfg.data, np.random.default_rng(0), problem=cfg.problem)
    sadp = SADP(cfg, data, plant=plant)
    try:
        sadp.initialise()
        sadp.step()
        states = sadp.returns.pim_states(cfg.training.batch)
        with torch.no_grad():
            w = sadp.disturbance(states)
        u = sadp.actor(states).detach().requires_grad_(True)
        exact = sadp.critic(states, u, w).mean()
        (g,) = torch.autograd.grad(exact, u)
        u32 = u.detach().float().requires_grad_(True)
        fast = sadp._float32_objective(states, w)(u32)
        (g32,) = torch.autograd.grad(fast, u32)
        assert fast.dtype == torch.float32 and g32.dtype == torch.float32
        assert abs(float(fast) - float(exact)) < 1e-5 * abs(float(exact))
        assert float((g32.double() - g).abs().max()) < 1e-5 * float(g.abs().max())

        cont = sadp.returns.continuation
        bound, _ = sadp._constraint_bounds()
        screen = sadp._float32_pieces(cont, bound)
        index = torch.arange(sadp.cstates.shape[0])
        for _ in range(2):  # at u_i, then moved
            with torch.no_grad():
                exact = cont.safe_cost(sadp.jc_net, sadp.actor, sadp.cstates, sadp._adversaries(sadp.actor), None)
                fast = screen(sadp.actor, index)
                assert fast.dtype == torch.float32
                assert float((fast.double() - (exact - bound)).abs().max()) < SCREEN_TOL / 10
                for p in sadp.actor.parameters():
                    p.add_(0.01 * torch.randn(p.shape, generator=torch.Generator().manual_seed(1), dtype=p.dtype))
    finally:
        sadp.close()
        plant.close()
