"""The J_c fit's action slopes (constraint.slope_weight), against rollouts of eq. (67): the targets' slopes are
their derivative in the first action, and a slope-weighted fit learns the slope a value fit misses."""

import pytest
import torch
from torch import nn

from sadp_mf.config import ConstraintConfig, load_config
from sadp_mf.plants.auv_model import AnalyticModel
from sadp_mf.problem import make_box
from sadp_mf.sadp.adversary import ConstantDisturbance
from sadp_mf.sadp.constraint import safe_cost
from sadp_mf.sadp.constraint_fit import constraint_targets, targets_and_slopes
from sadp_mf.sadp.rollout import ModelSource

from .conftest import SMOKE

DT = torch.float64
N_C, TAU, LEVEL = 25, 0.002, -0.02


def _setup(seed=0):
    cfg = load_config(SMOKE)
    box, model = make_box(cfg.problem), AnalyticModel()
    actor = Brake([[5.0, 10.0]], cfg.problem.input_bound[0])
    advs = [ConstantDisturbance(torch.tensor([w], dtype=DT)) for w in (0.05, -0.05)]
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(4000, 2, generator=gen, dtype=DT) * torch.tensor([0.7, 1.2], dtype=DT) - torch.tensor([0.35, 0.6])
    x = x[box.h(x) < 0]
    return cfg, box, model, actor, advs, x


class Brake(nn.Module):
    """u = -u_bar tanh(K x / u_bar) (the Monte-Carlo mode's initial law), K a parameter. (B, 2) -> (B, 1)."""

    def __init__(self, gain, u_bar):
        super().__init__()
        self.gain, self.u_bar = nn.Parameter(torch.tensor(gain, dtype=DT)), u_bar

    def forward(self, x):
        return -self.u_bar * torch.tanh(x @ self.gain.T / self.u_bar)


def test_the_fits_action_slopes_are_the_targets_derivative():
    cfg, box, model, actor, advs, x = _setup()
    c = ConstraintConfig(n_c=N_C, gamma_c=1.0, temperature=TAU, tolerance=LEVEL)
    x = x[:300]
    u = actor(x).detach()
    w_bound = torch.tensor([0.05], dtype=DT)
    kw = dict(actor=actor, disturbance=actor, w_bound=w_bound, box=box, constraint=c, utility=_no_utility, gamma=0.95)
    roll, target, slopes = targets_and_slopes(ModelSource(model), x, u, **kw)
    plain_roll, plain = constraint_targets(ModelSource(model), x, u, **kw)
    assert torch.allclose(target, plain, atol=1e-12) and torch.equal(roll.u0, plain_roll.u0)  # the rows at u_0
    assert torch.allclose(roll.h_seq, plain_roll.h_seq, atol=1e-12)
    exact = []  # reverse-mode autograd through eq. (67)'s rollouts, per adversary (+w, -w)
    for adv in advs:
        uu = u.clone().requires_grad_(True)
        hs = box.h(ModelSource(model).rollout(model(x, uu, adv(x)), N_C, actor, adv))
        (g,) = torch.autograd.grad(safe_cost(box.h(x), hs, 1.0, TAU, LEVEL).sum(), uu)
        exact.append(g)
    exact = torch.cat(exact)
    assert slopes.shape == (2 * x.shape[0], 1)
    assert float(exact.abs().max()) > 0.1  # the slopes are not trivially zero
    assert torch.allclose(slopes, exact, atol=1e-4 * float(exact.abs().max()))


def _no_utility(x, u, w):
    return torch.zeros(x.shape[0], dtype=x.dtype)


def test_the_slopes_need_a_j_c_network():
    key = "constraint.slope_weight=0.05"
    from sadp_mf.errors import UserError

    with pytest.raises(UserError, match=key.split("=")[0].replace(".", r"\.") + " needs mode: model_free"):
        load_config(SMOKE, ["mode=model_based", key])
    mc = load_config(SMOKE, ["training.targets=monte_carlo", "training.initial_gain=[[5.0,10.0]]",
                             "training.pool_states=omega", key])  # fmt: skip
    assert mc.constraint.slope_weight == 0.05  # paired plant episodes (tests/test_returns.py)


def test_a_slope_weighted_fit_learns_the_action_slope_that_a_value_fit_misses():
    from sadp_mf.config import NetworksConfig
    from sadp_mf.sadp.algorithm import constraint_cost_net
    from sadp_mf.sadp.pev import fit_constraint_cost, minibatches

    cfg, box, model, actor, advs, x = _setup()
    c = ConstraintConfig(n_c=N_C, gamma_c=1.0, temperature=0.01, tolerance=LEVEL)
    x = x[:1500]
    gen = torch.Generator().manual_seed(3)
    u = (actor(x) + 0.1 * torch.randn(x.shape[0], 1, generator=gen, dtype=DT)).clamp(-0.7, 0.7).detach()
    kw = dict(actor=actor, disturbance=actor, w_bound=torch.tensor([0.05], dtype=DT), box=box, constraint=c)
    kw.update(utility=_no_utility, gamma=0.95)
    roll, target, slopes = targets_and_slopes(ModelSource(model), x, u, **kw)
    scale = torch.tensor([0.35, 0.6, 0.7, 0.05], dtype=DT)
    errors = {}
    for weight in (0.0, 0.05):
        torch.manual_seed(0)
        net = constraint_cost_net(c, NetworksConfig(constraint=[32, 32]), scale, box)
        opt = torch.optim.Adam(net.parameters(), lr=3e-3)
        batches = minibatches(target.shape[0], 300, 256, torch.Generator().manual_seed(0))
        fit_constraint_cost(net, opt, roll, target, batches=batches, slopes=slopes, slope_weight=weight)
        uu = roll.u0.clone().requires_grad_(True)
        (slope,) = torch.autograd.grad(net(roll.x0, uu, roll.w0).sum(), uu)
        errors[weight] = float((slope - slopes).abs().mean() / slopes.abs().mean())
    assert errors[0.05] < 0.7 * errors[0.0], errors


@pytest.mark.parametrize(
    "head,features,activation",
    [
        ("value", "linear", "tanh"),
        ("sequence", "quadratic", "relu"),
        ("value", "linear", "elu"),
        ("sequence", "linear", "softplus"),
    ],
)
def test_the_networks_slope_by_hand_is_autograds(head, features, activation):
    from sadp_mf.nets import ConstraintCost

    cfg, box, *_ = _setup()
    torch.manual_seed(1)
    scale = torch.tensor([0.35, 0.6, 0.7, 0.05])
    net = ConstraintCost(scale, [16, 16], activation, features, head=head, box=box, horizon=N_C,
                         gamma_c=0.3, temperature=0.01, level=-0.02)  # fmt: skip
    gen = torch.Generator().manual_seed(2)
    x, u, w = (torch.randn(64, d, generator=gen) * s for d, s in ((2, 0.2), (1, 0.3), (1, 0.05)))
    uu = u.clone().requires_grad_(True)
    (exact,) = torch.autograd.grad(net(x, uu, w).sum(), uu)
    out, jc, slope = net.head_and_slope(x, u, w)
    assert torch.allclose(jc, net(x, u, w), atol=1e-6)
    assert out.shape == ((64, N_C) if head == "sequence" else (64,))
    assert torch.allclose(slope, exact, atol=1e-5 * float(exact.abs().max()) + 1e-7)


def test_the_slopes_of_each_input_keep_the_rows_order():
    # two inputs, x_{t+1} = A x + B u + E w, the policy u = -K x: each input's slope by forward differences is
    # autograd's through the same rollouts, per adversary (+w, -w) in the targets' row order
    from sadp_mf.plants.base import StateBox

    box = StateBox(hard_index=(0,), hard_bound=(0.35,))
    A = torch.tensor([[1.0, 0.1], [0.0, 0.9]], dtype=DT)
    Bm = torch.tensor([[0.02, 0.0], [0.1, 0.05]], dtype=DT)

    class Linear(nn.Module):
        def forward(self, x, u, w):
            return x @ A.T + u @ Bm.T + torch.cat([torch.zeros_like(w), w], -1)

    class Gain(nn.Module):
        def forward(self, x):
            return -x @ torch.tensor([[1.0, 2.0], [0.5, 1.0]], dtype=DT).T

    model, actor = Linear(), Gain()
    gen = torch.Generator().manual_seed(4)
    x = (torch.rand(50, 2, generator=gen, dtype=DT) - 0.5) * torch.tensor([0.6, 0.8], dtype=DT)
    u = torch.randn(50, 2, generator=gen, dtype=DT) * 0.2
    c = ConstraintConfig(n_c=10, gamma_c=0.3, temperature=0.01, tolerance=LEVEL)
    kw = dict(actor=actor, disturbance=actor, w_bound=torch.tensor([0.05], dtype=DT), box=box, constraint=c)
    roll, target, slopes = targets_and_slopes(ModelSource(model), x, u, utility=_no_utility, gamma=0.95, **kw)
    exact = []
    for w in (0.05, -0.05):
        hold = ConstantDisturbance(torch.tensor([w], dtype=DT))
        uu = u.clone().requires_grad_(True)
        hs = box.h(ModelSource(model).rollout(model(x, uu, hold(x)), 10, actor, hold))
        (g,) = torch.autograd.grad(safe_cost(box.h(x), hs, 0.3, 0.01, LEVEL).sum(), uu)
        exact.append(g)
    exact = torch.cat(exact)
    assert slopes.shape == (100, 2) and torch.equal(roll.u0, torch.cat([u, u]))
    assert float(exact[:, 0].abs().max()) > 1e-3 and float(exact[:, 1].abs().max()) > 1e-3
    assert torch.allclose(slopes, exact, atol=1e-3 * float(exact.abs().max()))
