"""SADP end to end with short budgets: mode separation, the run directory, the deployed policy."""

import json
import sys

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import sadp_mf
from sadp_mf.config import load_config
from sadp_mf.errors import UserError
from sadp_mf.plants import auv_model
from sadp_mf.policy import load_file_policy
from sadp_mf.run import run_experiment

from .conftest import SMOKE, cli_main, smoke_learner

pytestmark = pytest.mark.slow  # trains smoke runs


def _forbid_analytic_model(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("the analytic model eq. (67) was called in model-free learning")

    monkeypatch.setattr(auv_model, "eq67", boom)
    monkeypatch.setattr(auv_model.AnalyticModel, "forward", boom)
    monkeypatch.setattr(auv_model, "linearisation", boom)


def _block_analytic_import(monkeypatch):
    """Make any import of the analytic model module fail (ImportError), even one done earlier in this process."""
    import sadp_mf.plants

    monkeypatch.setitem(sys.modules, "sadp_mf.plants.auv_model", None)
    monkeypatch.delattr(sadp_mf.plants, "auv_model", raising=False)


def _spy_on_pim(monkeypatch, record):
    """Call record(actor, states, kw) (no grad) whenever the learner calls improve_policy, then the real one."""
    from sadp_mf.sadp import algorithm

    real = algorithm.improve_policy

    def spy(actor, states, **kw):
        with torch.no_grad():
            record(actor, states, kw)
        return real(actor, states, **kw)

    monkeypatch.setattr(algorithm, "improve_policy", spy)


def _forbid_learned_models(monkeypatch):
    """Any dynamics model besides the plant fails the run: the learned ensemble (fit or call), the linear model
    of the initial policy's identification, a rollout through a torch model."""
    from sadp_mf.nets import DynamicsEnsemble, EnsembleMean
    from sadp_mf.sadp import algorithm, dynamics, initial, rollout

    def boom(*a, **k):
        raise AssertionError("a dynamics model was used in the Monte-Carlo-return mode")

    for owner, name in (
        (DynamicsEnsemble, "forward"),
        (EnsembleMean, "forward"),
        (dynamics, "fit_dynamics"),
        (initial, "identify_linear"),
        (rollout.ModelSource, "first"),
        (rollout.ModelSource, "rollout"),
        (rollout, "model_safe_cost"),
        (algorithm, "model_safe_cost"),
        (algorithm, "rollout_targets"),
    ):
        monkeypatch.setattr(owner, name, boom)


MC = ["training.initial_gain=[[5.0, 10.0]]", "training.pool_states=omega", "training.constraint_pool=256"]
MC += ["returns.episodes=32", "returns.episode_steps=6", "returns.constraint_episodes=16"]


@pytest.mark.parametrize(
    ("targets", "method"),
    [("learned_dynamics", "closed_loop"), ("learned_dynamics", "trajectories"), ("monte_carlo", None),
     ("monte_carlo", "lambda")],
)  # fmt: skip
def test_model_free_never_calls_the_analytic_model(monkeypatch, tmp_path, targets, method):
    _forbid_analytic_model(monkeypatch)  # a call of eq. (67) fails the run ...
    _block_analytic_import(monkeypatch)  # ... and so does an import of its module
    if targets == "monte_carlo":
        _forbid_learned_models(monkeypatch)  # ... and, with Monte-Carlo returns, any model but the plant
    # with the learned model, each refinement after the policy iteration runs too (through that model)
    refine = ["refine.steps=3", "refine.hidden=[16]", "refine.distil_steps=20", f"refine.method={method}"]
    refine = refine if targets == "learned_dynamics" else []
    # the J_c fit on every step by the lambda-targets (R2), with the paired episodes' slopes at the starts, the PIM
    # with the successors (C1), the critic's slopes from paired value episodes
    lam = ["returns.constraint_lam=0.5", "networks.constraint_head=sequence", "constraint.slope_weight=0.05",
           "returns.continuation_steps=3", "returns.value_slope_weight=0.3", "pim.method=lagrangian",
           "pim.max_rise=0.01"]  # fmt: skip
    cfg = load_config(
        SMOKE,
        [
            f"training.targets={targets}",
            "training.pi_iterations=2",
            "training.batch=128",
            "pev.n_p=8",
            "constraint.n_c=8",
            *refine,
            *(MC if targets == "monte_carlo" else []),
            *(lam if method == "lambda" else []),
        ],
    )
    result = run_experiment(cfg, tmp_path / "run")
    assert result["pi_iterations"] == 2 and result["mode"] == f"model_free/{targets}"
    assert (result["refine"] is not None) == bool(refine)
    budget = result["plant_budget"]
    assert budget["buffer"]["transitions"] == cfg.data.transitions and budget["buffer"]["seconds"] > 0
    if targets == "learned_dynamics":
        assert budget["rollouts"]["transitions"] == 0 and budget["transitions"] == cfg.data.transitions
    else:  # every episode counted: the pool's under the initial policy, each iteration's, the selection's
        r, runs = cfg.returns, 2 * (2 if cfg.constraint.slope_weight else 1)  # adversaries x (paired) episodes
        pool = result["initial_policy"]["constraint_pool"] * runs * cfg.constraint.n_c
        value_runs = 2 if r.value_slope_weight else 1  # the value episodes' pairs
        per_iteration = r.episodes * r.episode_steps * value_runs + r.constraint_episodes * runs * cfg.constraint.n_c
        # training.select: state_cost's closed loops: x0 and the selection states under the initial policy (the
        # reference) and under every iterate whose actor moved
        files = [tmp_path / "run" / "iterates" / f"policy_{i:03d}.safetensors" for i in range(3)]
        weights = [load_file(f) for f in files]  # the tensors (a file's metadata order varies between writes)
        moved = sum(any(not torch.equal(a[k], b[k]) for k in a) for a, b in zip(weights[:-1], weights[1:], strict=True))
        k = cfg.training.select_states
        selection = (1 + moved) * (1 + k) * cfg.eval_steps
        assert budget["rollouts"]["transitions"] == pool + 2 * per_iteration + selection
        assert budget["transitions"] == cfg.data.transitions + budget["rollouts"]["transitions"]


def test_model_based_uses_the_analytic_model(monkeypatch, tmp_path):
    _forbid_analytic_model(monkeypatch)
    cfg = load_config(SMOKE, ["mode=model_based", "training.pi_iterations=1"])
    with pytest.raises(AssertionError, match="eq. \\(67\\)"):
        run_experiment(cfg, tmp_path / "run")
    _block_analytic_import(monkeypatch)  # the guard above is one that can fail
    with pytest.raises(ImportError, match="auv_model"):
        run_experiment(cfg, tmp_path / "run2")


def test_run_directory_metrics_and_policy(capsys, smoke_run):
    out, stdout = smoke_run  # sadp-mf run smoke.yaml --out DIR, exit 0 (shared with test_verify)
    m = json.loads((out / "metrics.json").read_text())
    assert json.loads(stdout.splitlines()[0])["closed_loop_discounted"] == m["closed_loop_discounted"]
    for key in (
        "mode",
        "closed_loop_cost",
        "closed_loop_discounted",
        "violations",
        "max_abs_psi",
        "max_abs_r",
        "max_abs_u",
        "final_state",
        "pi_iterations",
        "seconds_per_pi_iteration",
        "train_seconds",
    ):
        assert key in m
    assert m["max_abs_u"] <= 0.79 + 1e-12
    for f in ("config.yaml", "log.csv", "policy.safetensors", "trajectory.png", "cost_to_go.png"):
        assert (out / f).is_file()
    policy = sadp_mf.load_policy(out)
    x = np.random.default_rng(0).uniform(-0.348, 0.348, (64, 2))
    u = policy(x)
    assert u.shape == (64, 1) and u.dtype == np.float64 and np.abs(u).max() <= 0.79
    np.testing.assert_allclose(policy(np.zeros((1, 2))), 0.0, atol=1e-12)  # u(0) = 0 by construction
    before = (out / "policy.safetensors").read_bytes()
    code, _, err = cli_main(capsys, "run", SMOKE, "--out", out)
    assert code == 2 and "--force" in err and err.strip().count("\n") == 0  # no silent overwrite
    assert (out / "policy.safetensors").read_bytes() == before


def test_deployed_policy_matches_torch_actor(tmp_path):
    from sadp_mf.nets import Actor
    from sadp_mf.policy import save_module

    torch.manual_seed(0)
    actor = Actor(torch.tensor([0.348, 0.348]), torch.tensor([0.79]), [16], "relu").double()
    save_module(actor, tmp_path / "p.safetensors", "actor")
    x = np.random.default_rng(1).uniform(-0.4, 0.4, (100, 2))
    np.testing.assert_allclose(
        load_file_policy(tmp_path / "p.safetensors")(x), actor(torch.as_tensor(x)).detach().numpy(), atol=1e-12
    )


@pytest.mark.parametrize(("hidden", "activation"), [([16], "relu"), ([64, 64], "relu"), ([8, 8], "tanh"), ([8], "elu")])
def test_deployed_policy_batch_one_path_matches_batch_path(tmp_path, hidden, activation):
    import copy
    import pickle
    import threading

    from sadp_mf.nets import Actor
    from sadp_mf.policy import save_module

    torch.manual_seed(0)
    actor = Actor(torch.tensor([0.348, 0.348]), torch.tensor([0.79]), hidden, activation).double()
    save_module(actor, tmp_path / "p.safetensors", "actor")
    policy = load_file_policy(tmp_path / "p.safetensors")
    x = np.random.default_rng(1).uniform(-0.4, 0.4, (50, 2))
    batch = policy(x)  # the general path
    assert not hasattr(policy._local, "plan")
    ones = np.vstack([policy(x[i : i + 1]) for i in range(50)])  # the batch-1 path, its buffers reused
    assert hasattr(policy._local, "plan")  # the batch-1 path was taken (its buffers exist)
    np.testing.assert_allclose(ones, batch, rtol=0, atol=1e-14)
    np.testing.assert_allclose(batch, actor(torch.as_tensor(x)).detach().numpy(), atol=1e-12)
    first = policy(x[:1])
    policy(x[1:2])
    assert first[0, 0] == ones[0, 0]  # an earlier output is not a buffer the next call overwrites
    np.testing.assert_allclose(policy(x[3]), batch[3:4], atol=1e-14)  # (n,) is a batch of one
    with pytest.raises(ValueError):
        policy(np.zeros((1, 1)))  # a wrong width is refused, not broadcast into the buffer

    out: dict[int, np.ndarray] = {}
    plans: dict[int, tuple] = {}

    def worker(k: int) -> None:
        out[k] = np.vstack([policy(x[i : i + 1]) for i in range(k, 50, 4) for _ in range(20)])
        plans[k] = policy._local.plan  # held, so that no two threads' buffers can share an address

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for k in range(4):  # threads calling one policy each get their own buffers: every call's answer is right
        np.testing.assert_allclose(out[k], np.repeat(batch[k::4], 20, axis=0), atol=1e-14)
    assert len({id(plan) for plan in [*plans.values(), policy._local.plan]}) == 5
    for clone in (copy.deepcopy(policy), pickle.loads(pickle.dumps(policy))):  # copies leave the buffers behind
        np.testing.assert_allclose(clone(x[:1]), ones[:1], atol=0)


def test_tampered_policy_is_refused(tmp_path):
    (tmp_path / "policy.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}")
    with pytest.raises(UserError, match="policy"):
        sadp_mf.load_policy(tmp_path)


def test_adhdp_baseline_runs_unconstrained(tmp_path):
    cfg = load_config(SMOKE, ["pim.method=gradient", "training.pi_iterations=2"])
    result = run_experiment(cfg, tmp_path / "adhdp")
    log = (tmp_path / "adhdp" / "log.csv").read_text()
    assert result["pi_iterations"] == 2 and ",gradient," in log


def test_selected_policy_is_the_cheapest_admissible_iterate_by_the_learners_prediction(monkeypatch):
    """training.select: model_cost keeps the iterate with the lowest predicted cost from x0 among the admissible
    ones (the initial policy included) and loads it with its disturbance player at the end; the prediction is a
    plain rollout of the model."""
    from sadp_mf.sadp import algorithm

    sadp = smoke_learner(["training.select=model_cost"])
    cfg = sadp.cfg
    with torch.no_grad():  # the prediction, by hand: eval_steps through the rollout model with w = 0
        x, cost, zero = torch.tensor([cfg.problem.x0], dtype=torch.float64), 0.0, torch.zeros(1, 1, dtype=torch.float64)
        max_h = -1.0
        for t in range(cfg.eval_steps):
            u = sadp.actor(x)
            cost += cfg.problem.gamma**t * float(sadp.utility(x, u, zero))
            x = sadp.source.model(x, u, zero)
            max_h = max(max_h, float(sadp.box.h(x)))
    assert abs(sadp.predicted_cost()[0] - cost) < 1e-9 and abs(sadp.predicted_cost()[1] - max_h) < 1e-12
    # scripted predictions for iterations 1..5: 2 is the cheapest but leaves the box, 4 the cheapest admissible
    script = iter([(3.0, -0.1), (1.0, 0.01), (2.5, -0.1), (2.0, -0.1), (2.2, -0.1)])
    monkeypatch.setattr(algorithm.SADP, "predicted_cost", lambda self: next(script))

    def params():
        return [*sadp.actor.parameters(), *sadp.disturbance.parameters()]

    nets = {}
    for _ in range(5):
        row = sadp.step()
        assert row["pim_constraint_after"] <= 0  # every PIM of this run ends feasible
        nets[row["iteration"]] = [p.detach().clone() for p in params()]
    assert sadp.select_policy() == 4
    now = params()
    assert all(torch.equal(p, q) for p, q in zip(now, nets[4], strict=True))
    assert not all(torch.equal(p, q) for p, q in zip(now, nets[5], strict=True))


def test_state_cost_selection_scores_each_iterate_over_the_selection_states_and_loads_the_lowest():
    """training.select: state_cost: the selection states are select_states constraint states, their reference the
    initial policy's predicted costs (a plain rollout of the model); each iterate's score is its mean cost ratio
    over them (the initial policy's 1), and the admissible iterate of lowest score is loaded; a checkpoint carries
    the states, the reference and the last iterate's violation."""
    sadp = smoke_learner(["training.select=state_cost", "training.select_states=8"])
    cfg, states = sadp.cfg, sadp.selection.states
    assert states.shape == (8, 2) and all(bool((sadp.cstates == x).all(1).any()) for x in states)

    def by_hand(x):  # eval_steps through the rollout model with w = 0, discounted
        cost, zero = torch.zeros(x.shape[0], dtype=torch.float64), torch.zeros(x.shape[0], 1, dtype=torch.float64)
        with torch.no_grad():
            for t in range(cfg.eval_steps):
                u = sadp.actor(x)
                cost += cfg.problem.gamma**t * sadp.utility(x, u, zero)
                x = sadp.source.model(x, u, zero)
        return cost

    assert torch.allclose(sadp.selection.reference, by_hand(states), rtol=1e-12, atol=0)
    assert sadp.selection.candidates[0]["cost"] == 1.0
    nets, scores = {0: [p.detach().clone() for p in sadp.actor.parameters()]}, {0: (1.0, 0.0)}
    for _ in range(3):
        row = sadp.step()
        assert abs(row["selection_score"] - float((by_hand(states) / sadp.selection.reference).mean())) < 1e-12
        # x0 rolled out in the same batch (the learned model rounds by its batch: float32)
        assert abs(row["x0_predicted_cost"] / sadp.predicted_cost()[0] - 1) < 1e-6
        nets[row["iteration"]] = [p.detach().clone() for p in sadp.actor.parameters()]
        if row["x0_predicted_max_h"] <= 0:
            scores[row["iteration"]] = (row["selection_score"], max(0.0, row["pim_constraint_after"]))
    state = sadp.state_dict()
    last = max(0.0, row["pim_constraint_after"])
    admissible = {i: score for i, (score, violation) in scores.items() if violation <= last}  # no less feasible
    best = min(admissible, key=admissible.get)
    assert len(set(admissible.values())) > 1 and sadp.select_policy() == best
    assert all(torch.equal(p, q) for p, q in zip(sadp.actor.parameters(), nets[best], strict=True))
    # the checkpoint round trip: a fresh learner picks the same, and an older checkpoint without the selection's
    # states still loads (its candidates keep their scores)
    fresh = smoke_learner(["training.select=state_cost", "training.select_states=8"])
    fresh.load_state_dict(state)
    assert torch.equal(fresh.selection.states, states)
    assert torch.equal(fresh.selection.reference, sadp.selection.reference)
    assert fresh.selection.last_violation == last and fresh.select_policy() == best
    old = {k: v for k, v in state.items() if not k.startswith("selection_")}
    fresh.load_state_dict(old)
    assert fresh.selection.states is None and fresh.selection.last_violation == 0.0
    feasible = {i: score for i, (score, violation) in scores.items() if violation == 0.0}
    assert fresh.select_policy() == min(feasible, key=feasible.get)


def test_ratchet_ceiling_stops_the_slack_at_the_initial_safe_cost_and_never_pushes_down(monkeypatch):
    """constraint.ratchet_ceiling: a state above the tolerance may rise by the slack, but not past its initial J_c
    (at least the tolerance) plus the ceiling; one already above it is held where it is."""

    sadp = smoke_learner(
        ["constraint.tolerance=-0.02", "constraint.admission=0.02", "constraint.ratchet_slack=0.002"]
        + ["constraint.ratchet_ceiling=0.0"]
    )
    seen = {}

    def record(actor, states, kw):  # J_c at u_i after this iteration's fit of the J_c network
        seen.update(jc_now=sadp.safe_cost_now(sadp.cstates, actor), pieces_now=kw["constraint_now"])

    _spy_on_pim(monkeypatch, record)
    sadp.step()
    jc_now = seen["jc_now"]
    slack = -seen["pieces_now"]  # bound - J_c now
    above = jc_now > -0.02
    ceiling = sadp.c_init.clamp(min=-0.02)
    assert int(above.sum()) > 0
    expect = torch.minimum(torch.full_like(jc_now, 0.002), (ceiling - jc_now).clamp(min=0.0))
    assert torch.allclose(slack[above], expect[above], atol=1e-12, rtol=0)
    assert bool((expect[above] < 0.002).any())  # the ceiling binds somewhere
    assert bool((slack[above] >= 0).all()) and bool((slack[above] <= 0.002 + 1e-12).all())
    assert torch.allclose(slack[~above], -0.02 - jc_now[~above], atol=1e-12, rtol=0)  # the tolerance below it


def test_ratchet_ceiling_by_rollouts_pushes_back_the_states_the_rollouts_put_above_it(monkeypatch):
    """constraint.ceiling_by: rollouts: the ceiling is checked on N_c-step rollouts of u_i through the source; a
    state above it by the rollouts gets a bound up to the slack below its current J_c (network), whatever the
    network says; one below it may rise by the slack, but not past the ceiling by the rollouts."""

    sadp = smoke_learner(
        ["constraint.tolerance=-0.02", "constraint.admission=0.02", "constraint.ratchet_slack=0.002"]
        + ["constraint.ratchet_ceiling=0.0", "constraint.ceiling_by=rollouts"]
    )
    sadp.c_init[::2] -= 0.05  # half the states: a ceiling below where the policy (still near the initial) is
    seen = {}

    def record(actor, states, kw):
        seen.update(jc_now=sadp.safe_cost_now(sadp.cstates, actor), pieces_now=kw["constraint_now"])
        _, jc = sadp.jc_fit.targets(sadp.cstates, actor(sadp.cstates))  # the rollouts, by hand
        seen["jc_roll"] = jc.reshape(-1, sadp.cstates.shape[0]).amax(0)

    _spy_on_pim(monkeypatch, record)
    sadp.step()
    jc_now, room = seen["jc_now"], sadp.c_init.clamp(min=-0.02) - seen["jc_roll"]
    bound = jc_now - seen["pieces_now"]  # pieces_now = J_c now - bound
    usual = torch.where(jc_now > -0.02, jc_now + torch.clamp(room, 0.0, 0.002), torch.full_like(jc_now, -0.02))
    over = room < 0
    assert int(over.sum()) > 0 and int((~over).sum()) > 0
    assert torch.allclose(bound[~over], usual[~over], atol=1e-12, rtol=0)
    pushed = torch.minimum(usual, jc_now + room.clamp(min=-0.002))
    assert torch.allclose(bound[over], pushed[over], atol=1e-12, rtol=0)
    assert bool((bound[over] < jc_now[over]).all())  # every state above its ceiling must come down


def test_selection_screen_rejects_an_iterate_that_loses_a_state_the_initial_policy_keeps():
    """training.select_screen_steps: the screening states are the constraint states whose closed loop (through
    the learner's model, w = +-omega_m held for T steps) stays in the box under the initial policy; a cheaper
    iterate that loses one of them is not selected, one that keeps them all is."""
    T = 30
    sadp = smoke_learner(["training.select=model_cost", f"training.select_screen_steps={T}"])
    kept = sadp.selection.screen_states
    assert 0 < kept.shape[0] <= sadp.cstates.shape[0]

    def hand_max_h(x):  # the closed loop by hand, both held extremes
        worst = torch.full((x.shape[0],), -float("inf"), dtype=torch.float64)
        with torch.no_grad():
            for w in (0.05, -0.05):
                z, W = x.clone(), torch.full((x.shape[0], 1), w, dtype=torch.float64)
                for _ in range(T):
                    z = sadp.source.model(z, sadp.actor(z), W)
                    worst = torch.maximum(worst, sadp.box.h(z))
        return worst

    assert torch.allclose(sadp._screen_max_h(sadp.cstates), hand_max_h(sadp.cstates), atol=1e-12)
    assert bool((hand_max_h(kept) <= 0).all())
    # iteration 1 keeps the initial actor; iteration 2 is a do-nothing actor that lets the state drift out of the
    # box: the cheapest by the scripted predictions, rejected by the screen
    initial = {k: v.clone() for k, v in sadp.actor.state_dict().items()}
    sadp.selection.consider(1, 1.0, -0.1)
    with torch.no_grad():
        sadp.actor.net[-1].weight.zero_()  # u(x) = 0 everywhere (the actor is centred)
    lost = int((hand_max_h(kept) > 0).sum())
    assert lost > 0
    sadp.selection.consider(2, 0.5, -0.1)
    assert sadp.select_policy() == 1  # not 0: the initial policy's predicted cost is above 1.0
    assert [(s["iteration"], s["lost"]) for s in sadp.selection.screened] == [(2, lost), (1, 0)]
    assert all(torch.equal(sadp.actor.state_dict()[k], v) for k, v in initial.items())
    # if no candidate passes, the one that loses the fewest is returned, and the record says so
    sadp.selection.candidates = [c for c in sadp.selection.candidates if c["iteration"] == 2]
    assert sadp.select_policy() == 2 and sadp.selection.screened[-1]["fallback"]


def test_model_free_rollouts_use_the_ensemble_mean_and_follow_a_loaded_model():
    from sadp_mf.nets import DynamicsEnsemble, EnsembleMean

    sadp = smoke_learner(["mode=model_free"])
    assert isinstance(sadp.dynamics, DynamicsEnsemble) and isinstance(sadp.source.model, EnsembleMean)
    gen = torch.Generator().manual_seed(3)
    x = (torch.rand(256, 2, generator=gen, dtype=torch.float64) * 2 - 1) * 0.348
    u, w = sadp.actor(x), sadp.disturbance(x)

    def gap() -> float:
        with torch.no_grad():
            return float((sadp.source.model(x, u, w) - sadp.dynamics(x, u, w)).abs().max())

    step = float((sadp.dynamics(x, u, w) - x).abs().max())
    assert gap() < 1e-6 * step  # the same function to the ensemble's float32 rounding
    state = sadp.state_dict()
    state["dynamics"] = {k: v * 1.1 if v.is_floating_point() else v for k, v in state["dynamics"].items()}
    before = sadp.source.model(x, u, w)
    sadp.load_state_dict(state)  # a resumed run: the rollouts follow the loaded model, not the fitted one
    assert gap() < 1e-6 * step and float((sadp.source.model(x, u, w) - before).abs().max()) > 1e-3 * step
    assert sadp.jc_fit.source is sadp.source  # the J_c fit's rollouts too
