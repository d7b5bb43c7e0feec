"""Closed-loop rollouts on the MuJoCo plant and their metrics (violations, costs, extremes).

A policy here is any callable mapping states (B, n) to inputs (B, m) as numpy arrays (the deployed actor, MPC,
...). Violations count steps with |x_i| > bound_i for any state constraint, or |u| > u_bar. :func:`closed_loop`
runs a given plant; :func:`roll` makes the config's MuJoCo plant and runs from x0 (``sadp-mf compare``, the
figures).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from sadp_mf.config import Config, DisturbanceSpec, ProblemConfig
from sadp_mf.data.disturbance import Process, ReplayProcess, make_process
from sadp_mf.plants.auv import make_plant
from sadp_mf.plants.base import Plant
from sadp_mf.problem import make_utility

PolicyFn = Callable[[np.ndarray], np.ndarray]

_TOL = 1e-9  # numerical slack on the bounds


@dataclass
class Trajectory:
    """A batch of closed-loop runs. states (B, T+1, n), inputs (B, T, m) as applied (clipped to the bound),
    disturbances (B, T, k), U (B, T), latency_s (T,) seconds per control computation (the whole batch),
    requested (B, T, m) the inputs as the policy returned them (the input-violation check reads these)."""

    states: np.ndarray
    inputs: np.ndarray
    disturbances: np.ndarray
    U: np.ndarray
    latency_s: np.ndarray
    requested: np.ndarray | None = None


def closed_loop(
    plant: Plant,
    policy: PolicyFn,
    x0: np.ndarray,
    steps: int,
    *,
    problem: ProblemConfig,
    disturbance: Process,
    rng: np.random.Generator,
) -> Trajectory:
    """Run the policy on the plant from x0 (B, n) for ``steps`` control steps; the utility eq. (3) and the input
    bound (the actuator's clip) from ``problem``."""
    utility = make_utility(problem)
    x = plant.reset(np.atleast_2d(np.asarray(x0, dtype=np.float64)))
    B = x.shape[0]
    bound = np.asarray(problem.input_bound)
    xs, us, ws, Us, lat, asked = [x], [], [], [], [], []
    for _ in range(steps):
        t0 = time.perf_counter()
        u = np.array(policy(x), dtype=np.float64).reshape(B, -1)  # a copy: a policy may reuse its output buffer
        lat.append(time.perf_counter() - t0)
        asked.append(u)
        u = np.clip(u, -bound, bound)  # the actuator's limit
        w = disturbance(x, rng)
        Us.append(utility(x, u, w))
        x = plant.step(u, w)
        xs.append(x)
        us.append(u)
        ws.append(w)
    return Trajectory(
        np.stack(xs, 1), np.stack(us, 1), np.stack(ws, 1), np.stack(Us, 1), np.array(lat), np.stack(asked, 1)
    )


def roll(
    cfg: Config,
    policy: PolicyFn,
    W: np.ndarray | None = None,
    steps: int | None = None,
    *,
    x0: Sequence[float] | np.ndarray | None = None,
) -> Trajectory:
    """Closed loop(s) of ``policy`` on the MuJoCo plant from x0 (default cfg.problem.x0), no disturbance or the
    replayed samples W (B, >= steps, 1); B = 1 without W. Returns the Trajectory."""
    steps = cfg.eval_steps if steps is None else steps
    x = np.atleast_2d(np.asarray(cfg.problem.x0 if x0 is None else x0, dtype=np.float64))
    if W is None:
        process = make_process(DisturbanceSpec(kind="none"))
    else:
        process = ReplayProcess(W[:, :steps])
        x = np.repeat(x[:1], W.shape[0], axis=0)
    plant = make_plant(cfg, threads=1 if x.shape[0] == 1 else None)
    try:
        return closed_loop(
            plant, policy, x, steps, problem=cfg.problem, disturbance=process, rng=np.random.default_rng(cfg.seed)
        )
    finally:
        plant.close()


def violations(traj: Trajectory, problem: ProblemConfig) -> np.ndarray:
    """Violating steps per run (states x_1..x_T outside problem.state_constraints, hard and soft, and the requested
    inputs u_0..u_{T-1} beyond problem.input_bound), (B,)."""
    idx = [c.index for c in problem.state_constraints]
    bnd = np.array([c.bound for c in problem.state_constraints])
    state_bad = np.any(np.abs(traj.states[:, 1:, idx]) > bnd + _TOL, axis=-1)
    u = traj.inputs if traj.requested is None else traj.requested  # what the policy asked for, before the clip
    input_bad = np.any(np.abs(u) > np.asarray(problem.input_bound) + _TOL, axis=-1)
    return (state_bad | input_bad).sum(1)


def metrics(traj: Trajectory, problem: ProblemConfig) -> dict:
    """The metrics.json figures of one run (B = 1) or the means over a batch: costs (discounted by problem.gamma),
    violating steps (``violations``), the largest |psi|, |r| (rad, rad/s) and |u| (rad), the final state (B = 1)."""
    gamma = problem.gamma
    disc = gamma ** np.arange(traj.U.shape[1])
    return {
        "closed_loop_cost": float(traj.U.sum(1).mean()),
        "closed_loop_discounted": float((traj.U * disc).sum(1).mean()),
        "violations": int(violations(traj, problem).sum()),
        "max_abs_psi": float(np.abs(traj.states[..., 0]).max()),
        "max_abs_r": float(np.abs(traj.states[..., 1]).max()),
        "max_abs_u": float(np.abs(traj.inputs).max()),
        "final_state": traj.states[0, -1].tolist() if traj.states.shape[0] == 1 else None,
    }


def cost_to_go(traj: Trajectory, gamma: float) -> np.ndarray:
    """Actual discounted cost-to-go sum_{k >= t} gamma^(k-t) U_k along each run, (B, T)."""
    out = np.zeros_like(traj.U)
    acc = np.zeros(traj.U.shape[0])
    for t in range(traj.U.shape[1] - 1, -1, -1):
        acc = traj.U[:, t] + gamma * acc
        out[:, t] = acc
    return out
