"""The PIM constraint's continuation (sadp/continuation.py) and the J_c fit's action slopes, against rollouts of
eq. (67): with the exact Q_c^{u_i} in the network's place the continuation's read of a new policy's J_c is
exact to first order, where the one-step read misses the new actions at the successor states."""

import copy

import pytest
import torch
from torch import nn

from sadp_mf.config import ConstraintConfig, load_config
from sadp_mf.plants.auv_model import AnalyticModel
from sadp_mf.problem import make_box
from sadp_mf.sadp.adversary import ConstantDisturbance
from sadp_mf.sadp.constraint import safe_cost
from sadp_mf.sadp.constraint_fit import constraint_slopes, constraint_targets
from sadp_mf.sadp.continuation import Continuation
from sadp_mf.sadp.rollout import ModelSource, model_safe_cost

from .conftest import SMOKE

DT = torch.float64
N_C, TAU, LEVEL = 25, 0.002, -0.02


class ExactQ(nn.Module):
    """Q_c^{u_i}(x, u, w) by rollouts of eq. (67): u first, then u_i, w held: the J_c network's exact answer."""

    def __init__(self, model, actor, box):
        super().__init__()
        self.model, self.actor, self.box = model, actor, box

    def forward(self, x, u, w):
        hold = ConstantDisturbance(w[0])
        x1 = self.model(x, u, w)
        hs = self.box.h(ModelSource(self.model).rollout(x1, N_C, self.actor, hold))
        return safe_cost(self.box.h(x), hs, 1.0, TAU, LEVEL)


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


def _moved(actor, step=(0.5, 0.5)):
    new = copy.deepcopy(actor)
    with torch.no_grad():
        new.gain.add_(torch.tensor([step], dtype=DT))
    return new


def test_the_continuation_reads_the_new_policys_jc_to_first_order_where_the_one_step_read_does_not():
    _, box, model, actor, advs, x = _setup()
    exact = ExactQ(model, actor, box)
    with torch.no_grad():
        jc_old = model_safe_cost(x, actor, model, advs, box, n_c=N_C, gamma_c=1.0, tau=TAU, level=LEVEL)
    x = x[jc_old > -0.15]  # the states whose peak is still ahead
    cont = Continuation(x, actor, model, exact, advs, box, n_c=N_C, gamma_c=1.0, tau=TAU, level=LEVEL)
    assert cont.terms > x.shape[0]  # the paths add reads beyond the states themselves
    new = _moved(actor)
    with torch.no_grad():
        one_step = torch.stack([exact(x, actor(x), adv(x)) for adv in advs]).amax(0)
        assert torch.allclose(cont.safe_cost(actor), one_step, atol=1e-12)  # at u_i: the one-step read itself
        true = model_safe_cost(x, new, model, advs, box, n_c=N_C, gamma_c=1.0, tau=TAU, level=LEVEL)
        read_once = torch.stack([exact(x, new(x), adv(x)) for adv in advs]).amax(0)
        read_cont = cont.safe_cost(new)
    change = (true - one_step).abs().mean()
    assert change > 1e-4  # the move is felt
    assert (true - read_once).abs().mean() > 0.3 * change  # the one-step read misses much of it
    assert (true - read_cont).abs().mean() < 0.05 * change  # the continuation's is first-order exact
    index = torch.arange(0, x.shape[0], 3)  # a subset reads the same values as the whole
    assert torch.allclose(cont.safe_cost(new, index), read_cont[index], atol=1e-12)


def test_the_continuation_is_differentiable_in_the_actor():
    _, box, model, actor, advs, x = _setup()
    cont = Continuation(x[:200], actor, model, ExactQ(model, actor, box), advs, box, n_c=N_C, gamma_c=1.0,
                        tau=TAU, level=LEVEL)  # fmt: skip
    new = _moved(actor)
    cont.safe_cost(new).sum().backward()
    assert float(new.gain.grad.abs().sum()) > 0


def test_the_fits_action_slopes_are_the_targets_derivative():
    cfg, box, model, actor, advs, x = _setup()
    c = ConstraintConfig(n_c=N_C, gamma_c=1.0, temperature=TAU, tolerance=LEVEL)
    x = x[:300]
    u = actor(x)
    w_bound = torch.tensor([0.05], dtype=DT)
    kw = dict(actor=actor, disturbance=actor, w_bound=w_bound, box=box, constraint=c)
    slopes = constraint_slopes(model, x, u, **kw)
    eps = 1e-6
    src = ModelSource(model)
    t_kw = dict(utility=None, gamma=cfg.problem.gamma, **kw)
    up = constraint_targets(src, x, u + eps, **{k: v for k, v in t_kw.items() if k != "utility"}, utility=_no_utility)
    down = constraint_targets(src, x, u - eps, **{k: v for k, v in t_kw.items() if k != "utility"}, utility=_no_utility)
    fd = (up[1] - down[1]) / (2 * eps)
    assert slopes.shape == (2 * x.shape[0], 1)
    assert torch.allclose(slopes.squeeze(-1), fd, atol=1e-5)


def _no_utility(x, u, w):
    return torch.zeros(x.shape[0], dtype=x.dtype)


@pytest.mark.parametrize("key", ["constraint.slope_weight=0.05", "pim.continuation=true"])
def test_the_slopes_and_the_continuation_need_a_learned_model(key):
    from sadp_mf.errors import UserError

    with pytest.raises(UserError, match=key.split("=")[0].replace(".", r"\.")):
        load_config(SMOKE, ["mode=model_based", key])
    with pytest.raises(UserError, match="learned_dynamics"):
        load_config(SMOKE, ["training.targets=monte_carlo", "training.initial_gain=[[5.0,10.0]]",
                            "training.pool_states=omega", key])  # fmt: skip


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
    roll, target = constraint_targets(ModelSource(model), x, u, utility=_no_utility, gamma=0.95, **kw)
    slopes = constraint_slopes(model, x, u, **kw)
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
