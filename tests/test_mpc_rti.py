"""The real-time-iteration MPC (mpc.solver: rti) against the IPOPT MPC of the same problem."""

from pathlib import Path

import numpy as np

from sadp_mf.baselines.mpc import MPCController
from sadp_mf.compare import roll
from sadp_mf.config import Config, MPCConfig, load_config
from sadp_mf.evaluate import metrics

ROOT = Path(__file__).resolve().parents[1]


def _closed_loop(solver: str, horizon: int = 30, steps: int = 80) -> tuple[dict, MPCController]:
    cfg = Config(mpc=MPCConfig(horizon=horizon, solver=solver), eval_steps=steps)
    mpc = MPCController(cfg)
    return metrics(roll(cfg, mpc), cfg), mpc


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
