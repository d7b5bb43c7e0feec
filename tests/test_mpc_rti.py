"""The real-time-iteration MPC (mpc.solver: rti) against the IPOPT MPC of the same problem."""

from pathlib import Path

import numpy as np

from sadp_mf.baselines.mpc import MPCController
from sadp_mf.config import Config, MPCConfig, load_config
from sadp_mf.evaluate import metrics, roll
from sadp_mf.plants.auv_model import eq67

ROOT = Path(__file__).resolve().parents[1]


def _closed_loop(solver: str, horizon: int = 30, steps: int = 80) -> tuple[dict, MPCController]:
    cfg = Config(mpc=MPCConfig(horizon=horizon, solver=solver), eval_steps=steps)
    mpc = MPCController(cfg)
    return metrics(roll(cfg, mpc), cfg.problem), mpc


def test_rti_closed_loop_cost_within_one_percent_of_ipopt_on_the_plant():
    ipopt, _ = _closed_loop("ipopt")
    rti, mpc = _closed_loop("rti")
    assert mpc.solver == "rti" and mpc.calls == 80
    assert mpc.infeasible_steps == 0  # every step was one accepted SQP iteration, no fallback
    assert mpc.last_iterations == 1
    assert rti["violations"] == 0 and ipopt["violations"] == 0
    assert abs(rti["closed_loop_discounted"] / ipopt["closed_loop_discounted"] - 1.0) < 0.01
    assert rti["max_abs_psi"] <= 0.348 + 1e-6  # the constraint is active from x0 (unconstrained: 0.45)


def test_rti_takes_one_sqp_step_and_falls_back_on_an_infeasible_state():
    mpc = MPCController(Config(mpc=MPCConfig(horizon=20, solver="rti")))
    u = mpc(np.array([0.3, -0.3]))
    assert mpc.last_status in ("Maximum_Iterations_Exceeded", "Solve_Succeeded") and mpc.last_iterations == 1
    assert np.abs(u) <= 0.79 and mpc.infeasible_steps == 0
    # psi = 0.34, r = 0.34: psi_1 = 0.408 leaves the box whatever the rudder; the QP fails, the soft NLP answers
    u = mpc(np.array([0.34, 0.34]))
    assert mpc.infeasible_steps == 1 and mpc.last_status.startswith("soft:")
    assert u[0] == np.float64(-0.79)  # full rudder against the drift


def test_rti_experiment_is_the_mpc_experiment_with_the_solver_switched():
    a = load_config(ROOT / "experiments" / "auv_mpc.yaml").model_dump()
    b = load_config(ROOT / "experiments" / "auv_mpc_rti.yaml").model_dump()
    assert b["mpc"].pop("solver") == "rti" and a["mpc"].pop("solver") == "ipopt"
    assert {k: v for k, v in a.items() if k != "name"} == {k: v for k, v in b.items() if k != "name"}


def test_compare_evaluates_the_rti_mpc_as_its_own_row():
    from sadp_mf.compare import Entry, _row, mpc_evaluation

    cfg = Config(name="rti", mpc=MPCConfig(horizon=15, solver="rti"), eval_steps=30)
    m, latency = mpc_evaluation(cfg)
    assert latency.shape == (30,) and np.all(latency > 0)
    assert m["violations"] == 0 and m["infeasible_steps"] == 0 and m["closed_loop_discounted"] > 0
    row = _row(Entry("rti", Path("rti.yaml"), cfg, "mpc", None), m, latency)
    assert row["mode"] == "mpc/rti" and row["latency_us_median"] == float(np.median(latency) * 1e6)


def _numpy_shift(mpc: MPCController, z, lam_x, lam_g, x):
    """The warm start written out in numpy: the solution shifted one step, x_0 = x, extended by clipped LQR."""
    N, nx = mpc.horizon, 2 * (mpc.horizon + 1)
    X, U = z[:nx].reshape(N + 1, 2), z[nx:]
    u_last = float(np.clip(-(mpc.K @ X[-1])[0], -mpc.u_bar, mpc.u_bar))
    Xs = np.vstack([x, X[2:], eq67(X[-1], np.array([u_last]), np.zeros(1))])
    Lx, Lu = lam_x[:nx].reshape(N + 1, 2), lam_x[nx:]
    Lxs = np.vstack([np.zeros(2), Lx[2:], Lx[-1:]])
    G = lam_g.reshape(N + 1, 2)
    Gs = np.vstack([G[:1], G[2:], G[-1:]])
    return (
        np.concatenate([Xs.ravel(), U[1:], [u_last]]),
        np.concatenate([Lxs.ravel(), Lu[1:], Lu[-1:]]),
        Gs.ravel(),
    )


def test_warm_start_shift_is_the_previous_solution_one_step_on(rng):
    mpc = MPCController(Config(mpc=MPCConfig(horizon=12, solver="rti")))
    N, nx = 12, 26
    for scale in (0.1, 3.0):  # inside the input bound, and clipped by it
        z, lam_x, lam_g, x = (scale * rng.standard_normal(n) for n in (nx + N, nx + N, nx, 2))
        got = [np.asarray(v).ravel() for v in mpc._shift(z, lam_x, lam_g, x)]
        for a, b in zip(got, _numpy_shift(mpc, z, lam_x, lam_g, x), strict=True):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)
