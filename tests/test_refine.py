"""The refinement over initial states after the policy iteration (sadp/refine.py), on the smoke problem, both modes."""

import json

import numpy as np
import pytest
import torch

from sadp_mf.config import load_config
from sadp_mf.errors import UserError
from sadp_mf.sadp.refine import distil, refine_by_trajectories, refine_policy, start_states

from .conftest import SMOKE, smoke_learner

pytestmark = pytest.mark.slow  # trains smoke runs


@pytest.fixture(scope="module")
def learner():
    return smoke_learner(["mode=model_based"])


def test_distilled_actor_reproduces_the_actor_on_held_out_states(learner):
    gen = torch.Generator().manual_seed(0)
    states = learner.inside_states
    wide, rms = distil(learner.actor, [32, 32], "relu", states[::2], 1500, gen)
    with torch.no_grad():
        err = (wide(states[1::2]) - learner.actor(states[1::2])).abs()
        origin = wide(torch.zeros(1, states.shape[1], dtype=states.dtype))
    assert err.mean() < 0.01 and rms < 0.02, (float(err.mean()), rms)  # rad, of inputs up to 0.79
    assert float(origin.abs().max()) == 0.0  # the centring (eq. 46) holds for the new actor too


def _refine(learner, *overrides):
    mode = learner.cfg.mode
    base = [f"mode={mode}", "refine.steps=60", "refine.starts=128", "refine.horizon=60"]
    cfg = load_config(SMOKE, [*base, *overrides])
    return refine_policy(
        learner,
        cfg.refine,
        constraint=cfg.constraint,
        problem=cfg.problem,
        networks=cfg.networks,
        gen=torch.Generator().manual_seed(0),
    )


@pytest.fixture(scope="module")
def model_free_learner():
    return smoke_learner([])


@pytest.fixture(scope="module")
def refined(learner, model_free_learner):
    """``_refine`` with the default settings, once per mode for the tests that need it: {mode: (learner, its
    actor's parameters before, the refined actor, the report)}. The model-free refinement's constraint is the
    learned model's rollouts: it runs with the J_c network's forward replaced by a failure (never asked)."""

    def boom(*a, **k):
        raise AssertionError("the refinement called the J_c network")

    out = {}
    for mode, lrn in (("model_based", learner), ("model_free", model_free_learner)):
        before = [p.detach().clone() for p in lrn.actor.parameters()]
        with pytest.MonkeyPatch.context() as mp:
            if mode == "model_free":
                mp.setattr(lrn.jc_net, "forward", boom)
            out[mode] = (lrn, before, *_refine(lrn))
    return out


@pytest.mark.parametrize("mode", ["model_based", "model_free"])
def test_refinement_lowers_the_cost_over_its_starts_and_keeps_the_constraint_states(refined, mode):
    learner, before, actor, report = refined[mode]
    assert report["model_relative_cost_after"] < report["model_relative_cost_before"] - 1e-3, report
    assert report["model_relative_cost_before"] == pytest.approx(1.0, abs=1e-6)  # no hidden: SADP's actor itself
    tol = learner.cfg.constraint.tolerance
    with torch.no_grad():  # the report's own figure, recomputed by rollouts through the learner's model
        bound = learner._model_safe_cost(learner.cstates, learner.actor).clamp(min=tol)
        excess = learner._model_safe_cost(learner.cstates, actor) - bound
    assert float(excess.max()) <= report["max_excess"] + 1e-12  # the report's states include the learner's
    assert report["constraint_states"] == 2 * learner.cstates.shape[0]  # and as many buffer states in the box
    assert report["max_excess"] < 5e-3, report
    assert all(torch.equal(a, b) for a, b in zip(before, learner.actor.parameters(), strict=True))  # untouched
    assert all(p.requires_grad for p in learner.dynamics.parameters())  # the model's parameters restored
    assert torch.equal(actor.bound, learner.actor.bound) and float(actor.bound[0]) == 0.79  # not its float32 rounding
    assert "learned model" in report["constraint"] if mode == "model_free" else "eq. (67)" in report["constraint"]


def test_the_refinements_own_tolerance_sets_its_bound(model_free_learner, refined):
    learner = model_free_learner
    *_, default = refined["model_free"]
    actor, tighter = _refine(learner, "refine.tolerance=-0.05")
    assert default["tolerance"] == learner.cfg.constraint.tolerance and tighter["tolerance"] == -0.05
    with torch.no_grad():  # the tighter box's J_c (level -0.05) is what the refined policy keeps at its bound
        level = -0.05
        bound = learner._model_safe_cost(learner.cstates, learner.actor, level=level).clamp(min=level)
        excess = learner._model_safe_cost(learner.cstates, actor, level=level) - bound
    assert float(excess.max()) <= tighter["max_excess"] + 1e-12 and tighter["max_excess"] < 5e-3


def test_without_the_penalty_the_refinement_leaves_the_constraint_states(learner, refined):
    *_, kept = refined["model_based"]
    _, free = _refine(learner, "refine.penalty=1e-9")
    assert free["model_relative_cost_after"] < kept["model_relative_cost_after"]
    assert free["states_above_bound"] > kept["states_above_bound"] and free["max_excess"] > 10 * max(
        kept["max_excess"], 1e-4
    ), (free, kept)


def test_refinement_is_refused_where_no_model_keeps_the_constraint():
    for sets in (
        ["training.targets=monte_carlo", "refine.steps=10"],
        ["mode=model_based", "pim.method=gradient", "refine.steps=10"],
    ):
        with pytest.raises(UserError, match="refine.steps > 0 needs a constrained PIM"):
            load_config(SMOKE, sets)


def test_run_with_refinement_keeps_sadps_policy_and_reports_both(tmp_path):
    from sadp_mf.policy import load_file_policy
    from sadp_mf.run import run_experiment

    sets = ["mode=model_based", "refine.steps=20", "refine.hidden=[24]", "refine.distil_steps=300", "refine.starts=64"]
    cfg = load_config(SMOKE, [*sets, "eval_gap_states=4"])
    m = run_experiment(cfg, tmp_path / "run")
    r = m["refine"]
    for key in ("optimality", "optimality_sadp"):  # the gap over states of both policies, in metrics.json
        assert m[key]["states"] == 4 and m[key]["unsolved"] == 0, m[key]
        assert m[key]["violating"] == 4 or m[key]["gap_min"] > -1e-3, m[key]  # no policy beats the optimum
    assert r["steps"] == 20 and r["hidden"] == [24] and r["sadp_policy"] == "policy_sadp.safetensors"
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["refine"] == r
    x = np.random.default_rng(0).uniform(-0.3, 0.3, (64, 2))
    refined, own = (load_file_policy(tmp_path / "run" / f) for f in ("policy.safetensors", "policy_sadp.safetensors"))
    assert not np.allclose(refined(x), own(x))  # the deployed policy is the refined one
    returned = load_file_policy(tmp_path / "run" / "iterates" / f"policy_{m['selected_iteration']:03d}.safetensors")
    assert np.array_equal(own(x), returned(x))  # policy_sadp is the iterate SADP returned
    assert np.isfinite(r["sadp_closed_loop_discounted"]) and r["sadp_violations"] >= 0
    # a run without the refinement over it leaves no policy_sadp.safetensors behind
    m = run_experiment(load_config(SMOKE, ["mode=model_based"]), tmp_path / "run", force=True)
    assert m["refine"] is None and not (tmp_path / "run" / "policy_sadp.safetensors").exists()


def test_a_refinement_that_diverges_stops_with_a_divergence_error(learner, monkeypatch):
    from sadp_mf.errors import DivergenceError

    utility = learner.utility
    monkeypatch.setattr(learner, "utility", lambda x, u, w: utility(x, u, w) * float("nan"))
    with pytest.raises(DivergenceError, match="refinement evaluation 1"):
        _refine(learner)


def test_a_refinement_that_meets_a_non_finite_loss_later_returns_its_best(learner, monkeypatch):
    """A line search's trial step may make the rollouts non-finite: after a finite evaluation the refinement
    stops there and returns its best iterate, saying why, instead of failing the whole run."""
    utility, calls = learner.utility, {"n": 0}

    def late_nan(x, u, w):
        calls["n"] += 1
        out = utility(x, u, w)
        return out * float("nan") if calls["n"] > 40 else out

    monkeypatch.setattr(learner, "utility", late_nan)
    actor, report = _refine(learner)
    monkeypatch.setattr(learner, "utility", utility)
    assert report["stopped"] is not None and "loss nan" in report["stopped"], report
    assert report["evaluations"] < 60 and report["best_evaluation"] < report["evaluations"]
    assert all(torch.isfinite(q).all() for q in actor.parameters())


def test_float64_refines_too(learner, refined):
    """The other precision lowers the cost over the starts and keeps the constraint states too."""
    *_, f32 = refined["model_based"]
    _, f64 = _refine(learner, "refine.dtype=float64")
    assert f64["model_relative_cost_after"] < f64["model_relative_cost_before"] - 1e-3, f64
    assert f64["max_excess"] < 5e-3, f64
    assert f32["evaluations"] >= 60 and f32["dtype"] == "float32" and f64["dtype"] == "float64"


def test_the_starts_are_viable_states_and_their_shrunk_copies_or_a_users_list(learner, tmp_path):
    x = start_states(learner, 64, torch.Generator().manual_seed(0))
    assert x.shape == (64, 2)
    pool = {tuple(row) for row in learner.cstates.tolist()}
    assert all(tuple(row) in pool for row in x[0::2].tolist())  # constraint states
    ratio = x[1::2].norm(dim=1) / learner.cstates.norm(dim=1).max()
    assert float(ratio.min()) < 0.1  # and copies shrunk towards the origin
    path = tmp_path / "states.npy"
    mine = np.random.default_rng(0).uniform(-0.1, 0.1, (7, 2))
    np.save(path, mine)
    assert np.array_equal(start_states(learner, 64, torch.Generator(), str(path)).numpy(), mine)
    _, report = _refine(learner, f"refine.states_file={path}")
    assert report["starts"] == 7
    np.save(path, np.ones((3, 3)))
    with pytest.raises(UserError, match=r"refine.states_file .* needs a real array \(N, 2\)"):
        load_config(SMOKE, [f"refine.states_file={path}"])


def test_the_refined_policy_has_no_dead_zone_near_the_origin(learner):
    """The objective is relative to SADP's cost from each start, and half the starts are shrunk towards the
    origin: near it, where the utility's gradient vanishes, the refined policy still brakes with SADP's sign
    and brings small states to the origin (a dead zone or a reversed gain would hold them)."""
    actor, _ = _refine(learner, "refine.hidden=[24]", "refine.distil_steps=300")
    s = learner.actor.scale
    x = torch.stack([torch.linspace(-0.02, 0.02, 9), torch.zeros(9)], 1).to(torch.float64) * s / s.max()
    x = x[x[:, 0] != 0]
    with torch.no_grad():
        assert torch.all(torch.sign(actor(x)) == torch.sign(learner.actor(x))), (actor(x), learner.actor(x))
        z = x
        for _ in range(150):  # through the learner's own model, no disturbance
            z = learner.source.model(z, actor(z), torch.zeros(z.shape[0], 1, dtype=z.dtype))
    assert float((z.norm(dim=1) / x.norm(dim=1)).max()) < 0.5, z  # measured 0.11; a dead zone holds them at 1


@pytest.mark.parametrize("mode", ["model_based", "model_free"])
def test_trajectory_refinement_beats_sadp_over_its_starts_and_reports_their_constraint(
    learner, model_free_learner, mode
):
    """refine.method: trajectories, both modes: the fitted actor's cost over the starts below SADP's; the report's
    count of starts above their bound recomputed by the learner's own rollouts; the learner untouched; model-free,
    the J_c network never asked (the learned model's rollouts are the constraint)."""
    lrn = learner if mode == "model_based" else model_free_learner
    sets = [f"mode={mode}", "refine.method=trajectories", "refine.steps=40", "refine.starts=128"]
    cfg = load_config(SMOKE, [*sets, "refine.horizon=60", "refine.distil_steps=400", "refine.rounds=2"])
    before = [p.detach().clone() for p in lrn.actor.parameters()]

    def boom(*a, **k):
        raise AssertionError("the refinement called the J_c network")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(lrn.jc_net, "forward", boom)
        actor, report = refine_by_trajectories(
            lrn,
            cfg.refine,
            constraint=cfg.constraint,
            problem=cfg.problem,
            networks=cfg.networks,
            gen=torch.Generator().manual_seed(0),
        )
    assert report["method"] == "trajectories" and 1 <= len(report["rounds"]) <= 2
    assert report["fitted_steps"] == 60 - 45  # gamma^(T - t) >= 0.1 at gamma 0.95: the last 45 steps are not fitted
    assert report["model_relative_cost_after"] < 1.0, report
    starts = start_states(lrn, 128, torch.Generator().manual_seed(0))  # the refinement's first draw
    tol = cfg.refine.tolerance if cfg.refine.tolerance is not None else cfg.constraint.tolerance
    with torch.no_grad():
        bound = lrn._model_safe_cost(starts, lrn.actor, level=tol, tau=report["temperature"], gamma_c=report["gamma_c"])
        excess = lrn._model_safe_cost(starts, actor, level=tol, tau=report["temperature"], gamma_c=report["gamma_c"])
        excess = excess - bound.clamp(min=tol)
    assert int((excess > 0).sum()) == report["states_above_bound"] == report["rounds"][-1]["starts_above_bound"]
    if report["states_above_bound"]:  # a start above its bound after the last round had its level lowered each round
        assert report["rounds"][-1]["lowest_level"] < tol - cfg.refine.margin + 1e-6
    assert all(torch.equal(a, b) for a, b in zip(before, lrn.actor.parameters(), strict=True))
    assert torch.equal(actor.bound, lrn.actor.bound) and next(actor.parameters()).dtype == torch.float64
