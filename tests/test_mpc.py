"""The MPC baseline on eq. (67) and the plant's reference optimum (CasADi + IPOPT)."""

import numpy as np
import pytest

from sadp_mf.baselines.mpc import MPCController, reference_optimum, terminal_lqr
from sadp_mf.config import Config, MPCConfig
from sadp_mf.plants.auv_model import eq67, linearisation

BOX = 0.348


def test_reference_optimum_matches_known_values():
    cfg = Config()  # gamma 0.95, x0 [0.3, -0.3]
    con = reference_optimum(cfg, horizon=200)
    assert con["success"]
    assert con["states"].shape == (201, 2) and con["inputs"].shape == (200,)
    assert con["discounted_cost"] == pytest.approx(1.979, rel=5e-3)
    assert con["max_abs_psi"] <= BOX + 1e-6
    assert np.all(np.abs(con["states"]) <= BOX + 1e-6)
    assert np.all(np.abs(con["inputs"]) <= 0.79 + 1e-9)
    np.testing.assert_allclose(con["states"][0], cfg.problem.x0)

    free = reference_optimum(cfg, horizon=200, unconstrained=True)
    assert free["discounted_cost"] == pytest.approx(1.854, rel=5e-3)
    assert free["min_psi"] == pytest.approx(-0.450, abs=2e-3)
    assert free["max_abs_psi"] > BOX + 0.05  # leaves the box: the constraint is active
    assert free["discounted_cost"] < con["discounted_cost"]


@pytest.mark.slow  # a robust NLP over the horizon: 2.6 s
def test_robust_optimum_keeps_the_trajectory_in_the_viability_kernel():
    from sadp_mf.viability import viable_kernel

    cfg = Config()
    kernel = viable_kernel(cfg, 0.05, grid=121)
    rob = reference_optimum(cfg, horizon=200, kernel=kernel)
    assert rob["success"]
    psi, r = rob["states"][1:, 0], rob["states"][1:, 1]
    assert np.all(psi >= np.interp(r, kernel.r_nodes, kernel.lower) - 1e-6)  # the rows, linearly interpolated
    assert np.all(psi <= np.interp(r, kernel.r_nodes, kernel.upper) + 1e-6)
    # the nominal optimum's braking is gentler than full rudder against |w| <= 0.05 and it ends at r = 0 on the
    # bound, where the rudder holds it: it is robustly viable, so the robust optimum is the nominal one
    nominal = reference_optimum(cfg, horizon=200)["discounted_cost"]
    assert nominal - 1e-6 <= rob["discounted_cost"] <= 1.02 * nominal


def test_mpc_closed_loop_on_eq67_respects_bounds():
    cfg = Config(mpc=MPCConfig(horizon=40))
    mpc = MPCController(cfg)
    x = np.asarray(cfg.problem.x0, dtype=float)
    xs, us = [x], []
    for _ in range(40):
        u = mpc(x)
        assert u.shape == (1,)
        us.append(u[0])
        x = eq67(x, u, np.zeros(1))
        xs.append(x)
    xs, us = np.array(xs), np.array(us)
    assert np.all(np.abs(xs) <= BOX + 1e-6)
    assert np.all(np.abs(us) <= 0.79)
    assert xs[:, 0].min() < -BOX + 1e-3  # the bound is reached, i.e. active
    assert mpc.infeasible_steps == 0
    assert mpc(xs[-1][None, :]).shape == (1,)  # (1, 2) input accepted


def test_mpc_infeasible_state_falls_back_without_raising():
    mpc = MPCController(Config(mpc=MPCConfig(horizon=20)))
    u = mpc(np.array([-0.34, -0.348]))  # psi_1 = -0.41: the hard problem has no solution
    assert mpc.infeasible_steps == 1
    assert u.shape == (1,) and np.isfinite(u[0]) and abs(u[0]) <= 0.79
    assert u[0] > 0.5  # brakes hard towards the box
    mpc.reset()
    mpc(np.array([0.1, 0.0]))
    assert mpc.infeasible_steps == 1


def test_terminal_lqr_is_discounted_riccati_fixed_point():
    cfg = Config()
    P, K = terminal_lqr(cfg.problem)
    A, B, _ = linearisation()
    Q, R, g = np.diag(cfg.problem.Q), np.diag(cfg.problem.R), cfg.problem.gamma
    assert np.allclose(P, P.T)
    assert np.all(np.linalg.eigvalsh(P) > 0)
    rhs = Q + g * A.T @ P @ A - g**2 * A.T @ P @ B @ np.linalg.solve(R + g * B.T @ P @ B, B.T @ P @ A)
    np.testing.assert_allclose(P, rhs, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(K, g * np.linalg.solve(R + g * B.T @ P @ B, B.T @ P @ A), rtol=1e-12)
    assert np.all(np.abs(np.linalg.eigvals(np.sqrt(g) * (A - B @ K))) < 1)
    np.testing.assert_allclose(MPCController(cfg).P, P)
