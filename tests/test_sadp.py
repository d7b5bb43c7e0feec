"""SADP end to end with short budgets: mode separation, the run directory, the deployed policy."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

import sadp_mf
from sadp_mf.config import load_config
from sadp_mf.errors import UserError
from sadp_mf.plants import auv_model
from sadp_mf.policy import load_file_policy
from sadp_mf.run import run_experiment

from .conftest import SMOKE


def _forbid_analytic_model(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("the analytic model eq. (67) was called in model-free learning")

    monkeypatch.setattr(auv_model, "eq67", boom)
    monkeypatch.setattr(auv_model.AnalyticModel, "forward", boom)
    monkeypatch.setattr(auv_model, "linearisation", boom)


@pytest.mark.parametrize("targets", ["learned_dynamics", "monte_carlo"])
def test_model_free_never_calls_the_analytic_model(monkeypatch, tmp_path, targets):
    _forbid_analytic_model(monkeypatch)
    cfg = load_config(
        SMOKE,
        [
            f"training.targets={targets}",
            "training.pi_iterations=2",
            "training.batch=128",
            "pev.n_p=8",
            "constraint.n_c=8",
        ],
    )
    result = run_experiment(cfg, tmp_path / "run")
    assert result["pi_iterations"] == 2 and result["mode"] == f"model_free/{targets}"


def test_model_based_uses_the_analytic_model(monkeypatch, tmp_path):
    _forbid_analytic_model(monkeypatch)
    cfg = load_config(SMOKE, ["mode=model_based", "training.pi_iterations=1"])
    with pytest.raises(AssertionError, match="eq. \\(67\\)"):
        run_experiment(cfg, tmp_path / "run")


def test_run_directory_metrics_and_policy(tmp_path):
    out = tmp_path / "run"
    res = subprocess.run(
        [sys.executable, "-m", "sadp_mf.cli", "run", str(SMOKE), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr
    m = json.loads((out / "metrics.json").read_text())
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
    again = subprocess.run(
        [sys.executable, "-m", "sadp_mf.cli", "run", str(SMOKE), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert again.returncode == 2 and "--force" in again.stderr  # no silent overwrite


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


def test_tampered_policy_is_refused(tmp_path):
    (tmp_path / "policy.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}")
    with pytest.raises(UserError, match="policy"):
        sadp_mf.load_policy(tmp_path)


def test_adhdp_baseline_runs_unconstrained(tmp_path):
    cfg = load_config(SMOKE, ["pim.method=gradient", "training.pi_iterations=2"])
    result = run_experiment(cfg, tmp_path / "adhdp")
    log = (tmp_path / "adhdp" / "log.csv").read_text()
    assert result["pi_iterations"] == 2 and ",gradient," in log
