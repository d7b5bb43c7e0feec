"""Where one PI iteration's time goes: a finished run's learner restored from its checkpoint, then N more
iterations of ``SADP.step`` (the J_c worker on, as in a run), each part timed.

    python benchmarks/pi_profile.py RUNDIR [N]

Prints the seconds per iteration and per part (the evaluation with its learned-model rollouts, or the
Monte-Carlo-return mode's plant episodes, PEV and the wait for the J_c fit on the second core; the PIM; the
disturbance update; the bounds and the bookkeeping). It needs a run directory with its checkpoint.pt and D_M (its
buffer.h5, or the config's data.buffer); the iterations after the checkpoint's are the run's own continued, so a
late checkpoint profiles late iterations. Run it alone: it is a timing.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from pathlib import Path

import torch

import sadp_mf.sadp.algorithm as algorithm
from sadp_mf.data.buffer import load_h5
from sadp_mf.errors import UserError
from sadp_mf.plants.auv import make_plant
from sadp_mf.run import make_dynamics
from sadp_mf.sadp.algorithm import SADP
from sadp_mf.sadp.checkpoint import load_checkpoint
from sadp_mf.sadp.constraint_fit import ConstraintFitWorker
from sadp_mf.verify import load_run_config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a finished run directory")
    ap.add_argument("n", type=int, nargs="?", default=6, help="iterations timed after one warm-up iteration")
    a = ap.parse_args()
    seconds: dict[str, float] = {}

    def timed(name, fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            t = time.perf_counter()
            out = fn(*args, **kwargs)
            seconds[name] = seconds.get(name, 0.0) + time.perf_counter() - t
            return out

        return wrapper

    try:
        cfg = load_run_config(a.run)
        # D_M: the run's own, or the one it was given (data.buffer, as a sweep's trials are)
        buffer = a.run / "buffer.h5" if cfg.data.buffer is None else Path(cfg.data.buffer)
        if not buffer.is_file() or not (a.run / "checkpoint.pt").is_file():
            raise UserError(f"{a.run}: needs checkpoint.pt and its D_M, {buffer} (a finished run directory)")
        data, _ = load_h5(buffer)
        ckpt = load_checkpoint(a.run)
    except UserError as e:
        sys.exit(f"pi_profile.py: error: {e}")
    torch.set_num_threads(cfg.training.threads)  # as in ``sadp-mf run``
    plant = None
    if cfg.training.targets == "monte_carlo":  # the episodes run on the plant, the learner has no model
        plant = make_plant(cfg)
        sadp = SADP(cfg, data, plant=plant)
    else:
        dynamics, _ = make_dynamics(cfg, data, torch.Generator().manual_seed(0), fit=False)
        sadp = SADP(cfg, data, dynamics=dynamics)
    sadp.load_state_dict(ckpt)
    ConstraintFitWorker.result = timed("  the wait for the J_c fit", ConstraintFitWorker.result)
    algorithm.update_disturbance = timed("disturbance update", algorithm.update_disturbance)
    if sadp.returns is not None:
        mc = sadp.returns
        mc.value_episodes = timed("  the value episodes (plant)", mc.value_episodes)
        mc.constraint_episodes = timed("  the constraint episodes (plant)", mc.constraint_episodes)
        mc.evaluate = timed("  PEV", mc.evaluate)
        sadp._evaluate_on_episodes = timed("steps 2-5, evaluation", sadp._evaluate_on_episodes)
    else:
        algorithm.rollout_targets = timed("  the targets' rollouts", algorithm.rollout_targets)
        algorithm.evaluate_policy = timed("  PEV", algorithm.evaluate_policy)
        sadp._evaluate_by_rollouts = timed("steps 2-5, evaluation", sadp._evaluate_by_rollouts)
    sadp._constraint_bounds = timed("bounds", sadp._constraint_bounds)
    sadp._improve_policy = timed("PIM", sadp._improve_policy)
    sadp._bookkeeping = timed("bookkeeping", sadp._bookkeeping)
    try:
        sadp.step()  # the worker boots
        seconds.clear()
        t0 = time.perf_counter()
        for _ in range(a.n):
            sadp.step()
        print(f"{(time.perf_counter() - t0) / a.n:.3f} s per PI iteration")
        for name, s in seconds.items():
            print(f"  {name:<32} {s / a.n:.3f} s")
    finally:
        sadp.close()
        if plant is not None:
            plant.close()


if __name__ == "__main__":
    main()
