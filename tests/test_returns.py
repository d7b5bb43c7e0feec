"""The Monte-Carlo-return mode's parts (sadp/returns.py): the returns against hand-computed sums, the episode
buffer's capacity and drop order, episodes that start only where an operator can start them, the plant meter."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from sadp_mf.config import load_config
from sadp_mf.errors import UserError
from sadp_mf.plants.base import StateBox
from sadp_mf.plants.meter import PlantMeter
from sadp_mf.problem import Utility
from sadp_mf.sadp.constraint import safe_cost
from sadp_mf.sadp.returns import (
    EpisodeBuffer,
    MonteCarloReturns,
    bootstrapped_steps,
    constraint_windows,
    lambda_returns,
    run_episodes,
    sequence_lambda_targets,
)
from sadp_mf.sadp.rollout import PlantSource

from .conftest import SMOKE

GAMMA = 0.95
BOX = StateBox(hard_index=(0, 1), hard_bound=(0.348, 0.348))


def test_returns_are_the_discounted_sum_with_the_bootstrapped_tail():
    U = torch.tensor([[1.0, 2.0, 3.0, 4.0]], dtype=torch.float64)
    v_next = torch.tensor(
        [[10.0, 20.0, 30.0, 5.0]], dtype=torch.float64
    )  # V(x_1) .. V(x_4); V(x_4) = 5 bootstraps the tail
    G = lambda_returns(U, v_next, GAMMA, 1.0)
    g = GAMMA
    by_hand = [
        1 + g * 2 + g**2 * 3 + g**3 * 4 + g**4 * 5,
        2 + g * 3 + g**2 * 4 + g**3 * 5,
        3 + g * 4 + g**2 * 5,
        4 + g * 5,
    ]
    torch.testing.assert_close(G[0], torch.tensor(by_hand, dtype=torch.float64), rtol=0, atol=1e-12)
    # lambda = 0: one-step TD targets U_t + gamma V(x_{t+1})
    torch.testing.assert_close(lambda_returns(U, v_next, GAMMA, 0.0), U + GAMMA * v_next, rtol=0, atol=1e-12)


def test_lambda_returns_weigh_the_n_step_returns_geometrically():
    gen = torch.Generator().manual_seed(0)
    U, v = (
        torch.rand((3, 6), generator=gen, dtype=torch.float64),
        torch.rand((3, 6), generator=gen, dtype=torch.float64),
    )
    lam, T = 0.7, 6
    G = lambda_returns(U, v, GAMMA, lam)

    def n_step(t, n):  # sum_{l<n} gamma^l U_{t+l} + gamma^n V(x_{t+n})
        return sum(GAMMA**k * U[:, t + k] for k in range(n)) + GAMMA**n * v[:, t + n - 1]

    for t in range(T):
        m = T - t  # n-step returns up to the episode's end; the last one carries the rest of the weight
        want = sum((1 - lam) * lam ** (n - 1) * n_step(t, n) for n in range(1, m)) + lam ** (m - 1) * n_step(t, m)
        torch.testing.assert_close(G[:, t], want, rtol=0, atol=1e-12)


def _episodes(iteration: int, n: int = 2) -> TensorDict:
    return TensorDict(
        {"x": torch.full((n, 4, 2), float(iteration)), "iteration": torch.full((n,), iteration)}, batch_size=[n]
    )


def test_episode_buffer_keeps_the_newest_and_drops_the_oldest_first():
    buf = EpisodeBuffer(5)
    buf.extend(_episodes(0))
    buf.extend(_episodes(1))
    assert len(buf) == 4 and sorted(buf.all()["iteration"].tolist()) == [0, 0, 1, 1]
    buf.extend(_episodes(2))  # 6 > 5: the first episode of iteration 0 goes first
    assert len(buf) == 5 and sorted(buf.all()["iteration"].tolist()) == [0, 1, 1, 2, 2]
    buf.extend(_episodes(3))
    assert sorted(buf.all()["iteration"].tolist()) == [1, 2, 2, 3, 3]
    buf.extend(_episodes(4, n=7))  # more than the capacity at once: only its newest 5
    assert sorted(buf.all()["iteration"].tolist()) == [4] * 5
    # a checkpoint's round trip keeps the contents and the slot the next episode overwrites
    buf.extend(_episodes(5, n=1))
    again = EpisodeBuffer(5)
    again.load_state_dict(buf.state_dict())
    for b in (buf, again):
        b.extend(_episodes(6, n=1))
    torch.testing.assert_close(again.all()["iteration"], buf.all()["iteration"])


class _Plant:
    """A linear plant x' = 0.9 x + [0, u + w] that records its resets."""

    box = BOX

    def __init__(self):
        self.resets = 0

    def reset(self, x):
        self.resets += 1
        self.state = np.array(x, dtype=np.float64)
        return self.state.copy()

    def step(self, u, w):
        self.state = 0.9 * self.state + np.concatenate([np.zeros_like(u), u + w], 1)
        return self.state.copy()

    def transition(self, x, u, w):
        self.reset(x)
        return self.step(u, w)


def test_episodes_reset_once_and_follow_the_policy_after_the_first_input():
    plant = _Plant()
    utility = Utility(q=(0.5, 1.0), r=(1.0,), beta=0.014, box=BOX)
    x0 = torch.tensor([[0.1, -0.2], [0.0, 0.3]], dtype=torch.float64)
    u0 = torch.tensor([[0.5], [-0.5]], dtype=torch.float64)
    w0 = torch.tensor([[0.01], [0.02]], dtype=torch.float64)
    actor = lambda x: -x[:, 1:]  # noqa: E731
    dist = lambda x: torch.zeros(x.shape[0], 1, dtype=x.dtype)  # noqa: E731
    ep = run_episodes(plant, x0, u0, w0, 5, actor=actor, disturbance=dist, utility=utility)
    assert plant.resets == 1  # at the episodes' start only
    assert ep["x"].shape == (2, 6, 2) and ep["u"].shape == (2, 5, 1) and ep["U"].shape == (2, 5)
    torch.testing.assert_close(ep["u"][:, 0], u0)
    torch.testing.assert_close(ep["u"][:, 1:], -ep["x"][:, 1:-1, 1:])
    torch.testing.assert_close(ep["U"], utility(ep["x"][:, :-1], ep["u"], ep["w"]))
    x = x0.numpy()
    for t in range(5):  # the same by hand
        x = 0.9 * x + np.concatenate([np.zeros((2, 1)), ep["u"][:, t].numpy() + ep["w"][:, t].numpy()], 1)
        np.testing.assert_allclose(ep["x"][:, t + 1].numpy(), x, atol=1e-15)


def test_constraint_windows_give_the_cbf_aggregate_of_every_window():
    gen = torch.Generator().manual_seed(1)
    E, T, n_c = 3, 7, 4
    x = 0.4 * (2 * torch.rand((E, T + 1, 2), generator=gen, dtype=torch.float64) - 1)
    ep = TensorDict({"x": x, "u": torch.zeros(E, T, 1), "w": torch.zeros(E, T, 1)}, batch_size=[E])
    roll = constraint_windows(ep, BOX, n_c)
    assert roll.x0.shape == (E * (T - n_c + 1), 2)
    jc = safe_cost(roll.h0, roll.h_seq, 0.3, 0.002, -0.02).reshape(T - n_c + 1, E)
    h = BOX.h(x)
    for t in range(T - n_c + 1):
        w = (1 - 0.3) ** torch.arange(1, n_c + 1, dtype=torch.float64)
        by_hand = 0.002 * torch.logsumexp((h[:, t + 1 : t + 1 + n_c] - w * (h[:, t : t + 1] + 0.02)) / 0.002, -1)
        torch.testing.assert_close(jc[t], by_hand)
    with pytest.raises(ValueError, match="shorter than N_c"):
        constraint_windows(ep, BOX, T + 1)


def test_plant_source_never_resets_mid_episode():
    source = PlantSource(_Plant())
    x0 = torch.tensor([[0.1, 0.1]], dtype=torch.float64)
    x1 = source.first(x0, torch.zeros(1, 1, dtype=torch.float64), torch.zeros(1, 1, dtype=torch.float64))
    pol = lambda x: torch.zeros(1, 1, dtype=x.dtype)  # noqa: E731
    assert source.rollout(x1, 3, pol, pol).shape == (1, 3, 2)  # continues from x_1
    with pytest.raises(ValueError, match="continues the episode"):
        source.rollout(x1 + 0.01, 3, pol, pol)  # a state the plant is not in: it would have to be put there


def test_plant_meter_counts_transitions_and_seconds_per_phase():
    meter = PlantMeter(_Plant())
    with meter.phase("buffer"):
        meter.reset(np.zeros((4, 2)))
        meter.step(np.zeros((4, 1)), np.zeros((4, 1)))
    meter.transition(np.zeros((3, 2)), np.zeros((3, 1)), np.zeros((3, 1)))
    assert meter.count("buffer")["transitions"] == 4 and meter.count("rollouts")["transitions"] == 3
    assert meter.count("buffer")["seconds"] >= 0 and meter.count("evaluation") == {"transitions": 0, "seconds": 0.0}
    assert meter.box is BOX  # the plant's attributes


def test_monte_carlo_config_needs_a_given_gain_and_startable_pool():
    ok = ["training.targets=monte_carlo", "training.initial_gain=[[5.0, 10.0]]", "training.pool_states=omega"]
    load_config(SMOKE, ok)
    with pytest.raises(UserError, match="initial_gain"):
        load_config(SMOKE, ok[::2])
    with pytest.raises(UserError, match="pool_states: omega"):
        load_config(SMOKE, ok[:2])
    with pytest.raises(UserError, match="1 row"):
        load_config(SMOKE, [*ok[::2], "training.initial_gain=[[5.0]]"])
    with pytest.raises(UserError, match="refine.steps"):
        load_config(SMOKE, [*ok, "refine.steps=10"])


def test_paired_constraint_episodes_give_the_plants_action_slope_of_j_c():
    """With constraint.slope_weight the constraint episodes store dJ_c/du_0 of the plant (paired episodes, the
    input moved inwards at its bound): against autograd through the same linear plant written in torch."""
    cfg = load_config(SMOKE, ["training.targets=monte_carlo", "training.initial_gain=[[5.0,10.0]]",
                              "training.pool_states=omega", "constraint.slope_weight=0.05", "constraint.n_c=6",
                              "constraint.gamma_c=1.0", "constraint.temperature=0.1"])  # fmt: skip
    c, u_bound, w_bound = cfg.constraint, torch.tensor([0.79], dtype=torch.float64), torch.tensor([0.05])
    utility = Utility(q=(0.5, 1.0), r=(1.0,), beta=0.014, box=BOX)
    mc = MonteCarloReturns(
        cfg.returns, _Plant(), utility, BOX, constraint=c, pev=cfg.pev, problem=cfg.problem,
        u_bound=u_bound, w_bound=w_bound.to(torch.float64), gen=torch.Generator().manual_seed(0),
    )  # fmt: skip
    actor = lambda x: (-3.0 * x[:, 1:]).clamp(-0.79, 0.79)  # noqa: E731  (at its bound from the second state)
    x0 = torch.tensor([[0.05, 0.2], [0.0, -0.3], [0.1, 0.1]], dtype=torch.float64)
    ep, jc = mc.constraint_episodes(x0, actor, actor, 1, noise=False)
    assert ep["slope"].shape == (6, 1) and len(mc.constraints) == 6  # 2 adversaries x 3 states, unmoved only

    u0 = actor(x0.repeat(2, 1)).requires_grad_()
    w = torch.cat([torch.full((3, 1), 0.05), torch.full((3, 1), -0.05)]).to(torch.float64)  # held, adversary-major
    x, hs = x0.repeat(2, 1), []
    for t in range(c.n_c):  # the plant of _Plant, differentiable
        u = u0 if t == 0 else actor(x)
        x = 0.9 * x + torch.cat([torch.zeros_like(u), u + w], 1)
        hs.append(BOX.h(x))
    by_autograd = safe_cost(BOX.h(x0.repeat(2, 1)), torch.stack(hs, 1), c.gamma_c, c.temperature, c.tolerance)
    torch.testing.assert_close(jc, by_autograd.detach())
    (grad,) = torch.autograd.grad(by_autograd.sum(), u0)
    assert grad.abs().min() > 0.1  # every row's peak moves with its first input
    torch.testing.assert_close(ep["slope"], grad, rtol=0, atol=5e-4)  # a forward difference (SLOPE_STEP)


def test_sequence_lambda_targets_are_the_episodes_h_and_the_bootstraps_mixed_geometrically():
    """(R2): lam = 1 gives each step's own h sequence along the episode, its tail beyond the end the last
    bootstrap's; lam = 0 one step of h and the successor's bootstrap; in between the n-step sequences' geometric
    mixture, by hand."""
    gen = torch.Generator().manual_seed(2)
    E, T, N = 2, 4, 4
    h = torch.rand((E, T), generator=gen, dtype=torch.float64)  # h(x_1) .. h(x_T)
    b = torch.rand((E, T, N), generator=gen, dtype=torch.float64)  # b_1 .. b_T
    mc = sequence_lambda_targets(h, b, 1.0)
    for t in range(T):
        own = h[:, t:]  # h(x_{t+1}) .. h(x_T)
        torch.testing.assert_close(mc[:, t], torch.cat([own, b[:, -1, : N - own.shape[1]]], 1), rtol=0, atol=0)
    td = sequence_lambda_targets(h, b, 0.0)
    torch.testing.assert_close(td, torch.cat([h.unsqueeze(-1), b[..., :-1]], -1), rtol=0, atol=0)

    lam = 0.6

    def n_step(t: int, k: int) -> torch.Tensor:  # k steps of h from x_{t+1}, then the bootstrap b_{t+k}
        seq = torch.cat([h[:, t : t + k], b[:, t + k - 1]], 1)
        return seq[:, :N]

    y = sequence_lambda_targets(h, b, lam)
    for t in range(T):
        m = T - t  # the episode holds m steps after x_t; the longest sequence carries the rest of the weight
        want = sum((1 - lam) * lam ** (k - 1) * n_step(t, k) for k in range(1, m)) + lam ** (m - 1) * n_step(t, m)
        torch.testing.assert_close(y[:, t], want, rtol=0, atol=1e-12)


def test_bootstrapped_steps_lay_every_step_out_start_first_with_the_held_disturbance():
    class Seq(torch.nn.Module):  # a sequence head: b = (x_psi + u + w) * (1, 2, ..., N)
        def features(self, x, u, w):
            self.seen_w = w
            return x[:, :1] + u + w

        def head(self, z):
            return z * torch.arange(1, 4, dtype=z.dtype)

    gen = torch.Generator().manual_seed(3)
    E, T = 2, 3
    x = 0.3 * torch.rand((E, T + 1, 2), generator=gen, dtype=torch.float64)
    u = torch.rand((E, T, 1), generator=gen, dtype=torch.float64)
    w = torch.tensor([0.05, -0.05], dtype=torch.float64).reshape(E, 1, 1).expand(E, T, 1).clone()
    ep = TensorDict({"x": x, "u": u, "w": w}, batch_size=[E])
    net, actor = Seq(), lambda z: -z[:, 1:]  # noqa: E731
    roll = bootstrapped_steps(ep, BOX, net, actor, 0.0)
    assert roll.x0.shape == (E * T, 2) and roll.h_seq.shape == (E * T, 3)
    torch.testing.assert_close(roll.x0[:E], x[:, 0])  # the starts first
    torch.testing.assert_close(roll.x0[E : 2 * E], x[:, 1])
    torch.testing.assert_close(roll.w0, w.transpose(0, 1).reshape(-1, 1))
    # lam = 0, step 1 of episode 1: h(x_2) then b(x_2, u(x_2), w)[:2]
    xn = x[1, 2]
    b = (xn[0] - xn[1] + w[1, 0, 0]) * torch.tensor([1.0, 2.0], dtype=torch.float64)
    torch.testing.assert_close(roll.h_seq[E + 1], torch.cat([BOX.h(xn.unsqueeze(0)), b]))


def test_constraint_lam_needs_the_sequence_head():
    ok = ["training.targets=monte_carlo", "training.initial_gain=[[5.0, 10.0]]", "training.pool_states=omega"]
    load_config(SMOKE, [*ok, "returns.constraint_lam=0.5", "networks.constraint_head=sequence"])
    with pytest.raises(UserError, match="returns.constraint_lam needs networks.constraint_head: sequence"):
        load_config(SMOKE, [*ok, "returns.constraint_lam=0.5"])


def test_paired_value_episodes_give_the_plants_cost_slope_and_the_critic_matches_it():
    """With returns.value_slope_weight each value episode runs again with its first input moved: the pair's
    discounted cost difference is the plant's d(sum_t gamma^t U_t)/du_0 (autograd through the same linear plant in
    torch), and PEV with the slope term fits the critic's action slope at the starts far closer than without."""
    cfg = load_config(SMOKE, ["training.targets=monte_carlo", "training.initial_gain=[[5.0,10.0]]",
                              "training.pool_states=omega", "returns.value_slope_weight=1.0", "returns.episodes=64",
                              "returns.episode_steps=5"])  # fmt: skip
    utility = Utility(q=(0.5, 1.0), r=(1.0,), beta=0.014, box=BOX)
    u_bound, w_bound = torch.tensor([0.79], dtype=torch.float64), torch.tensor([0.05], dtype=torch.float64)
    mc = MonteCarloReturns(
        cfg.returns, _Plant(), utility, BOX, constraint=cfg.constraint, pev=cfg.pev, problem=cfg.problem,
        u_bound=u_bound, w_bound=w_bound, gen=torch.Generator().manual_seed(0),
    )  # fmt: skip
    actor = lambda x: (-0.5 * x[:, 1:] - 0.2 * x[:, :1]).clamp(-0.79, 0.79)  # noqa: E731  (a stable closed loop)
    dist = lambda x: 0.02 * torch.tanh(x[:, :1])  # noqa: E731
    ep = mc.value_episodes(actor, dist, 1)
    assert ep["cost_slope"].shape == (64, 1) and len(mc.values) == 64  # the unmoved episodes only

    u0 = ep["u"][:, 0].clone().requires_grad_()
    x, w0, total = ep["x"][:, 0], ep["w"][:, 0], 0.0
    for t in range(5):  # the plant of _Plant, differentiable
        u, w = (u0, w0) if t == 0 else (actor(x), dist(x))
        total = total + cfg.problem.gamma**t * utility(x, u, w)
        x = 0.9 * x + torch.cat([torch.zeros_like(u), u + w], 1)
    (grad,) = torch.autograd.grad(total.sum(), u0)
    torch.testing.assert_close(ep["cost_slope"], grad, rtol=0, atol=1e-4)  # a forward difference (SLOPE_STEP)
    torch.testing.assert_close(ep["x_moved"][:, 0], ep["x"][:, -1], rtol=0, atol=1e-5)  # a tiny move

    from sadp_mf.nets import Critic

    errors = {}
    for weight in (0.0, 1.0):
        torch.manual_seed(0)
        critic = Critic(torch.tensor([0.348, 0.348, 0.79, 0.05]), [16], "tanh", "quadratic").double()
        opt = torch.optim.Adam(critic.parameters(), lr=3e-3)
        mc.settings = cfg.returns.model_copy(update={"value_slope_weight": weight})
        for _ in range(6):
            mc.evaluate(critic, opt, actor, dist)
        start = (ep["x"][:, 0], ep["u"][:, 0], ep["w"][:, 0])
        with torch.no_grad():
            tail = critic(ep["x_moved"][:, 0], actor(ep["x_moved"][:, 0]), dist(ep["x_moved"][:, 0]))
            tail = tail - critic(ep["x"][:, -1], actor(ep["x"][:, -1]), dist(ep["x"][:, -1]))
            want = ep["cost_slope"][:, 0] + cfg.problem.gamma**5 * tail / ep["step"][:, 0]
            errors[weight] = float((critic.action_slope(*start)[:, 0].to(want.dtype) - want).abs().mean())
    assert errors[1.0] < 0.5 * errors[0.0]
