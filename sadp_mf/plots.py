"""Figures from saved results only (a run directory's trajectories.npz and log.csv)."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def plot_run(run_dir: str | Path) -> list[Path]:
    """trajectory.png (states, input, disturbance, J_c) and cost_to_go.png (learned vs actual) of a run."""
    run_dir = Path(run_dir)
    t = np.load(run_dir / "trajectories.npz")
    cfg = json.loads(json.dumps(__import__("yaml").safe_load((run_dir / "config.yaml").read_text())))
    box = {c["name"]: c["bound"] for c in cfg["problem"]["state_constraints"]}
    ubar = cfg["problem"]["input_bound"][0]
    steps = np.arange(t["nominal_states"].shape[0])
    fig, ax = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for k, (name, unit) in enumerate((("psi", "rad"), ("r", "rad/s"))):
        a = ax[0, k]
        a.plot(steps, t["nominal_states"][:, k], label="no disturbance")
        a.plot(steps, t["worst_states"][:, k], "--", label="learned worst-case disturbance")
        if name in box:
            for sgn in (1, -1):
                a.axhline(sgn * box[name], color="r", lw=0.8, ls=":", label="bound" if sgn > 0 else None)
        a.set_ylabel(f"{name} [{unit}]")
        a.legend(fontsize=8)
    a = ax[1, 0]
    a.step(steps[:-1], t["nominal_inputs"][:, 0], where="post", label="u, no disturbance")
    a.step(steps[:-1], t["worst_inputs"][:, 0], where="post", ls="--", label="u, worst case")
    a.step(steps[:-1], t["worst_disturbances"][:, 0] * 10, where="post", label="w x 10, worst case")
    for sgn in (1, -1):
        a.axhline(sgn * ubar, color="r", lw=0.8, ls=":")
    a.set_ylabel("rudder u [rad] / 10 w")
    a.set_xlabel("control step (0.2 s)")
    a.legend(fontsize=8)
    a = ax[1, 1]
    if "nominal_jc" in t:
        a.plot(steps, t["nominal_jc"], label="J_c along the nominal run")
        tol = cfg.get("constraint", {}).get("tolerance", 0.0)
        a.axhline(tol, color="r", lw=0.8, ls=":", label=f"bound J_c = tolerance ({tol:g})")
    a.set_ylabel("J_c [-]")
    a.set_xlabel("control step (0.2 s)")
    a.legend(fontsize=8)
    fig.suptitle(f"{cfg['name']} ({cfg['mode']}): closed loop on the MuJoCo plant from x0 = {cfg['problem']['x0']}")
    fig.tight_layout()
    out1 = run_dir / "trajectory.png"
    fig.savefig(out1, dpi=110)
    plt.close(fig)

    fig, a = plt.subplots(figsize=(7, 4))
    n = len(t["worst_actual_cost_to_go"])
    a.plot(np.arange(n), t["worst_actual_cost_to_go"], label="actual discounted cost-to-go")
    if "worst_learned_value" in t:
        a.plot(np.arange(n), t["worst_learned_value"][:n], "--", label="critic V(x, u(x), w(x))")
    a.set_xlabel("control step (0.2 s)")
    a.set_ylabel("cost-to-go [-]")
    a.set_title("learned vs actual cost-to-go (worst-case disturbance run)")
    a.legend()
    fig.tight_layout()
    out2 = run_dir / "cost_to_go.png"
    fig.savefig(out2, dpi=110)
    plt.close(fig)
    return [out1, out2]
