"""What the CBF condition of J_c costs on the nominal trajectory from x0: open-loop optima with the unrolled
condition (10) imposed on the trajectory itself, for a tolerance level written in the two ways of
``sadp_mf/sadp/constraint.py``:

    untightened:  h_{t+l} <= (1 - gamma_c)^l h_t + level
    tightened:    h_{t+l} - level <= (1 - gamma_c)^l (h_t - level)     (what J_c uses)

for l = 1..N_c, on the psi component of h, from the step where psi has taken the sign it keeps (found on the
box-constrained optimum; the condition is not binding before). A lower bound on what a policy held to J_c pays
from x0 with w = 0 (the robust J_c and the feedback add to it). Prints one markdown row per setting.

    python benchmarks/cbf_cost.py [--gamma-c 0.3 1.0] [--levels 0 -0.01 -0.02]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import casadi as ca
import numpy as np

from sadp_mf.baselines.mpc import (
    PlantConstants,
    _Bounds,
    _ipopt_options,
    _rk4_period,
    _stage_cost,
    reference_optimum,
)
from sadp_mf.config import load_config
from sadp_mf.plants.auv import load_model

ROOT = Path(__file__).resolve().parents[1]


def cbf_optimum(cfg, gamma_c: float, level: float, tightened: bool, horizon: int = 120) -> dict:
    c = PlantConstants.from_model(load_model(cfg.plant.xml, cfg.plant.overrides))
    ref = reference_optimum(cfg, horizon=horizon)
    psi_ref = ref["states"][:, 0]
    sign = np.sign(psi_ref[-1]) if abs(psi_ref[-1]) > 1e-9 else np.sign(psi_ref[np.argmax(np.abs(psi_ref))])
    t0 = int(np.max(np.nonzero(np.sign(psi_ref) != sign)[0], initial=-1)) + 1  # psi keeps its sign from t0 on
    bound = cfg.problem.state_constraints[0].bound
    n_c = cfg.constraint.n_c
    xs, us = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    F = ca.Function("F", [xs, us], [_rk4_period(c, xs, us[0], 8)])
    L = ca.Function(
        "L", [xs, us], [_stage_cost(xs, us, np.array(cfg.problem.Q), np.array(cfg.problem.R), _Bounds.of(cfg.problem))]
    )
    T = horizon
    X, U = ca.SX.sym("X", 2, T + 1), ca.SX.sym("U", 1, T)
    h = [sign * X[0, t] / bound - 1 for t in range(T + 1)]  # h of the psi component, sign fixed
    J, g = 0, [X[:, 0] - np.asarray(cfg.problem.x0)]
    lbg, ubg = [0.0, 0.0], [0.0, 0.0]
    for t in range(T):
        J += cfg.problem.gamma**t * L(X[:, t], U[:, t])
        g.append(X[:, t + 1] - F(X[:, t], U[:, t]))
        lbg += [0.0, 0.0]
        ubg += [0.0, 0.0]
    for t in range(t0, T):
        for k in range(1, min(n_c, T - t) + 1):
            w = (1 - gamma_c) ** k
            g.append(h[t + k] - level - w * (h[t] - level) if tightened else h[t + k] - w * h[t] - level)
            lbg.append(-np.inf)
            ubg.append(0.0)
    nx = 2 * (T + 1)
    b = np.array([s.bound for s in cfg.problem.state_constraints])
    lbx = np.r_[np.tile(-b, T + 1), np.full(T, -cfg.problem.input_bound[0])]
    solver = ca.nlpsol(
        "cbf", "ipopt", {"x": ca.vertcat(ca.vec(X), ca.vec(U)), "f": J, "g": ca.vertcat(*g)}, _ipopt_options(2000, 1e-9)
    )
    sol = solver(x0=np.r_[ref["states"].ravel(), ref["inputs"]], lbx=lbx, ubx=-lbx, lbg=lbg, ubg=ubg)
    z = np.asarray(sol["x"]).ravel()
    return {
        "cost": float(sol["f"]),
        "optimum": ref["discounted_cost"],
        "max_abs_psi": float(np.abs(z[:nx:2]).max()),
        "status": solver.stats()["return_status"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=ROOT / "experiments" / "auv_model_free.yaml")
    ap.add_argument("--gamma-c", type=float, nargs="+", default=[0.3, 1.0])
    ap.add_argument("--levels", type=float, nargs="+", default=[0.0, -0.01, -0.02])
    args = ap.parse_args()
    cfg = load_config(args.config)
    print("| gamma_c | level | form | cost | gap to the box optimum | max abs psi | IPOPT |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for gamma_c in args.gamma_c:
        for level in args.levels:
            for tightened in (False, True) if level else (True,):
                r = cbf_optimum(cfg, gamma_c, level, tightened)
                form = "tightened" if tightened else "untightened"
                gap = 100 * (r["cost"] / r["optimum"] - 1)
                print(
                    f"| {gamma_c} | {level} | {form} | {r['cost']:.4f} | {gap:+.2f} % | {r['max_abs_psi']:.4f} "
                    f"| {r['status']} |"
                )


if __name__ == "__main__":
    main()
