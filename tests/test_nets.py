"""The approximators' precision: the model-free networks may run in float32 while the learner stays float64."""

import copy
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from sadp_mf.nets import Actor, ConstraintCost, DynamicsEnsemble
from sadp_mf.sadp.pev import fit_constraint_cost, minibatches


def _tuples(n: int, gen: torch.Generator):
    x = (torch.rand(n, 2, generator=gen, dtype=torch.float64) * 2 - 1) * 0.348
    u = (torch.rand(n, 1, generator=gen, dtype=torch.float64) * 2 - 1) * 0.79
    w = (torch.rand(n, 1, generator=gen, dtype=torch.float64) * 2 - 1) * 0.05
    return x, u, w


@pytest.mark.slow  # fits a network
def test_float32_constraint_cost_keeps_float64_interfaces_and_fits_like_float64():
    torch.manual_seed(0)
    scale = torch.tensor([0.348, 0.348, 0.79, 0.05])
    net64 = ConstraintCost(scale, [32, 32], "tanh").double()
    net32 = copy.deepcopy(net64).float()
    gen = torch.Generator().manual_seed(1)
    x, u, w = _tuples(2048, gen)
    target = (x[:, 0] / 0.348) ** 2 + 0.3 * u[:, 0] * x[:, 1] - 0.5 + w[:, 0]  # a smooth J_c-like surface
    roll = SimpleNamespace(x0=x, u0=u, w0=w)  # the start tuples are all the fit reads

    errors = {}
    for name, net in (("64", net64), ("32", net32)):
        opt = torch.optim.Adam(net.parameters(), lr=5e-3)
        batches = minibatches(2048, 300, 256, torch.Generator().manual_seed(2))
        errors[name] = fit_constraint_cost(net, opt, roll, target, batches=batches)
    assert errors["32"] < 0.02  # it learns the surface (0.009 measured)
    assert abs(errors["32"] - errors["64"]) < 1e-5  # and as well as float64 from the same start and minibatches

    actor = Actor(torch.tensor([0.348, 0.348]), torch.tensor([0.79]), [16]).double()
    jc = net32(x[:8], actor(x[:8]), w[:8])
    assert jc.dtype == torch.float64 and jc.shape == (8,)
    jc.sum().backward()  # the PIM's gradient b flows through the float32 network into the float64 actor
    grads = [p.grad for p in actor.parameters()]
    assert all(g is not None and g.dtype == torch.float64 for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0


def test_float32_dynamics_ensemble_predicts_the_float64_next_state():
    torch.manual_seed(0)
    model64 = DynamicsEnsemble(torch.tensor([0.348, 0.348, 0.79, 0.05]), torch.tensor([0.01, 0.02]), [32], 3)
    model64 = model64.double()
    model32 = copy.deepcopy(model64).float()
    x, u, w = _tuples(512, torch.Generator().manual_seed(3))
    x64, x32 = model64(x, u, w), model32(x, u, w)
    assert x32.dtype == torch.float64
    step = (x64 - x).abs().max()
    assert step > 1e-3  # the model moves the state
    assert float((x32 - x64).abs().max()) < 1e-6 * float(step) * 10  # float32 resolution of the change only
    # the state itself is not rounded to float32 on the way (1e-12 is far below float32's resolution of x)
    assert torch.allclose(model32(x + 1e-12, u, w) - x32, torch.full_like(x, 1e-12), atol=1e-15, rtol=0)


@pytest.mark.slow  # fits a network
def test_expectile_fit_of_the_constraint_cost_converges_to_the_analytic_expectile():
    """Targets 0 or 1 with probability 1/2 whatever the input: the tau-expectile m solves
    tau (1 - m) = (1 - tau) m, i.e. m = tau; least squares (tau = 1/2) gives the mean."""
    gen = torch.Generator().manual_seed(0)
    x, u, w = _tuples(4096, gen)
    target = (torch.rand(4096, generator=gen) < 0.5).double()
    roll = SimpleNamespace(x0=x, u0=u, w0=w)
    for tau in (0.5, 0.8):
        torch.manual_seed(0)
        net = ConstraintCost(torch.tensor([0.348, 0.348, 0.79, 0.05]), [16], "tanh").float()
        opt = torch.optim.Adam(net.parameters(), lr=5e-3)
        batches = minibatches(4096, 600, 1024, torch.Generator().manual_seed(1))
        fit_constraint_cost(net, opt, roll, target, batches=batches, expectile=tau)
        with torch.no_grad():
            pred = net(x, u, w)
        assert abs(float(pred.mean()) - tau) < 0.03, (tau, float(pred.mean()))


@pytest.mark.slow  # fits a network
def test_sequence_head_computes_jc_from_its_h_sequence_and_learns_a_kinked_max():
    """h(x_{t+l}) linear in the inputs with a slope that changes sign over the horizon: the step of the peak moves
    with psi, so J_c (eq. (64), constraint.py) is a max with kinks. The sequence head fits the smooth sequence and
    takes the max exactly; the value head must learn the kinks (measured: mean abs error 0.004 against 0.014)."""
    from sadp_mf.plants.base import StateBox
    from sadp_mf.sadp.constraint import safe_cost

    gen = torch.Generator().manual_seed(0)
    x, u, w = _tuples(4096, gen)
    box, n_c = StateBox(hard_index=(0, 1), hard_bound=(0.348, 0.348)), 5
    steps = torch.arange(n_c, dtype=torch.float64)
    h_seq = -0.3 + 0.2 * (steps - 2) * x[:, :1] / 0.348 + 0.1 * u / 0.79  # (B, N_c)
    kw = dict(gamma_c=0.3, temperature=0.002, level=-0.02)
    jc = safe_cost(box.h(x), h_seq, kw["gamma_c"], kw["temperature"], kw["level"])
    roll = SimpleNamespace(x0=x, u0=u, w0=w, h_seq=h_seq)
    scale = torch.tensor([0.348, 0.348, 0.79, 0.05])
    err = {}
    for head in ("value", "sequence"):
        torch.manual_seed(0)
        net = ConstraintCost(scale, [32, 32], "tanh", head=head, box=box, horizon=n_c, **kw).float()
        opt = torch.optim.Adam(net.parameters(), lr=5e-3)
        batches = minibatches(4096, 600, 256, torch.Generator().manual_seed(1))
        err[head] = fit_constraint_cost(net, opt, roll, jc, batches=batches)  # the mean abs error of J_c
        with torch.no_grad():
            assert net(x, u, w).shape == (4096,) and net.head(net.features(x, u, w)).shape[1:] == (
                (n_c,) if head == "sequence" else ()
            )
    assert err["sequence"] < 0.008 and err["sequence"] < 0.5 * err["value"], err


def test_dynamics_ensemble_loads_a_checkpoint_of_one_layer_per_member():
    """Runs written before the members' weights were stacked keep loading (and resuming) with the same model."""
    torch.manual_seed(0)
    scale = torch.tensor([0.348, 0.348, 0.79, 0.05])
    model = DynamicsEnsemble(scale, torch.tensor([0.01, 0.02]), [32, 32], 3).double()
    legacy = {k: v for k, v in model.state_dict().items() if k in ("in_scale", "dx_scale")}
    for e in range(3):  # the old layout: linear.E.*, nets.E.L.* (Linear, Tanh, Linear, Tanh, Linear)
        legacy[f"linear.{e}.weight"], legacy[f"linear.{e}.bias"] = model.skip_weight[e], model.skip_bias[e, 0]
        for k in range(3):
            legacy[f"nets.{e}.{2 * k}.weight"] = model.weights[k][e]
            legacy[f"nets.{e}.{2 * k}.bias"] = model.biases[k][e, 0]
    fresh = DynamicsEnsemble(scale, torch.tensor([0.01, 0.02]), [32, 32], 3).double()
    fresh.load_state_dict({k: v.detach().clone() for k, v in legacy.items()})
    x, u, w = _tuples(64, torch.Generator().manual_seed(1))
    assert torch.equal(fresh(x, u, w), model(x, u, w))


def test_actor_offset_once_gives_the_same_actions_and_gradients():
    """The centring net(0) shared over a block: the same values and gradients as computed per call, in nested
    blocks and across grad modes."""
    torch.manual_seed(0)
    actor = Actor(torch.tensor([0.348, 0.348]), torch.tensor([0.79]), [16], "relu").double()
    x = torch.rand(32, 2, dtype=torch.float64) - 0.5

    def grads(loss):
        actor.zero_grad()
        loss.backward()
        return [p.grad.clone() for p in actor.parameters()]

    plain = grads((actor(x) ** 2).sum() + actor(x[:4]).sum())
    with actor.offset_once():
        with actor.offset_once():
            inner = actor(x)
        shared = grads((inner**2).sum() + actor(x[:4]).sum())  # the outer block's offset again after the inner
    assert all(torch.allclose(a, b, rtol=1e-12, atol=1e-14) for a, b in zip(plain, shared, strict=True))
    with torch.no_grad(), actor.offset_once():  # a block entered without grad ...
        with torch.enable_grad():
            late = grads((actor(x) ** 2).sum() + actor(x[:4]).sum())  # ... still gives the full gradient
    assert all(torch.allclose(a, b, rtol=1e-12, atol=1e-14) for a, b in zip(plain, late, strict=True))
    assert actor._offset is None


@pytest.mark.parametrize("hidden", [[32], [16, 8], []])
def test_ensemble_mean_is_the_ensembles_prediction_as_one_wide_net(hidden):
    """EnsembleMean (the members side by side, block-diagonal deeper layers, scalings folded in) predicts what
    the ensemble's mean does, to rounding in float64 and to float32's resolution in float32, and passes the
    gradient to the state and the action (the refinement differentiates through it)."""
    torch.manual_seed(0)
    model = DynamicsEnsemble(torch.tensor([0.348, 0.348, 0.79, 0.05]), torch.tensor([0.01, 0.02]), hidden, 3)
    model = model.double()
    x, u, w = _tuples(256, torch.Generator().manual_seed(1))
    x, u = x.clone().requires_grad_(True), u.clone().requires_grad_(True)
    exact = model(x, u, w)
    gx, gu = torch.autograd.grad(exact.square().sum(), (x, u))
    wide = model.mean_model()
    folded = wide(x, u, w)
    fx, fu = torch.autograd.grad(folded.square().sum(), (x, u))
    assert float((folded - exact).detach().abs().max()) < 1e-12
    assert torch.allclose(fx, gx, atol=1e-10) and torch.allclose(fu, gu, atol=1e-10)
    single = model.mean_model(torch.float32)(x.float(), u.float(), w.float())
    assert single.dtype == torch.float32 and float((single.double() - exact).detach().abs().max()) < 1e-5
    assert not any(W.requires_grad for W in wide.hidden_weights + [wide.out_weight])  # a snapshot, fixed


@pytest.mark.parametrize("hidden", [[16], [32, 32], []])
def test_the_odd_actor_is_odd_and_deploys_as_one_mlp(hidden, tmp_path):
    from sadp_mf.policy import load_file_policy, save_module

    torch.manual_seed(0)
    actor = Actor(torch.tensor([0.348, 0.348]), torch.tensor([0.79]), hidden, "relu", odd=True).double()
    x = (torch.rand(500, 2, dtype=torch.float64) - 0.5) * 0.7
    with torch.no_grad():
        u = actor(x)
        assert torch.equal(u, -actor(-x)) and float(u.abs().max()) > 1e-3
    save_module(actor, tmp_path / "p.safetensors", "actor")
    deployed = load_file_policy(tmp_path / "p.safetensors")
    np.testing.assert_allclose(deployed(x.numpy()), u.numpy(), atol=1e-14)
    np.testing.assert_allclose(deployed(x.numpy()[:1]), u.numpy()[:1], atol=1e-14)  # the batch-1 path


def test_a_saturated_actor_never_asks_for_more_than_the_input_bound(tmp_path):
    """The bound is kept in float64 (0.79 rounded to float32 is 0.79000002, which the requested-input check of
    evaluate.violations counts as a violation at every saturated step), and so is the exported file's."""
    from sadp_mf.policy import load_file_policy, save_module

    actor = Actor(torch.tensor([0.348, 0.348]), torch.tensor([0.79], dtype=torch.float64), [8]).double()
    with torch.no_grad():
        actor.net[-1].weight.mul_(1e3)  # saturates away from the origin
    assert float(actor.bound[0]) == 0.79
    save_module(actor, tmp_path / "p.safetensors", "actor")
    x = np.random.default_rng(0).uniform(-0.348, 0.348, (2000, 2))
    u = load_file_policy(tmp_path / "p.safetensors")(x)
    assert np.abs(u).max() <= 0.79
    assert np.isclose(np.abs(u).max(), 0.79)  # it does saturate
