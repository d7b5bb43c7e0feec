"""Benchmarks that print figures (never timed unit tests): medians over repeats, side by side in one process."""

from __future__ import annotations

import statistics
import time
from importlib import resources
from pathlib import Path

import numpy as np

from sadp_mf.config import Config, load_config, parse_overrides
from sadp_mf.errors import UserError


def bench_collection(cfg: Config, transitions: int, repeats: int) -> dict:
    """Seconds to collect ``transitions`` transitions on the MuJoCo plant (median of repeats)."""
    from sadp_mf.data.collect import collect
    from sadp_mf.plants.auv import make_plant

    plant = make_plant(cfg)
    times = []
    for k in range(repeats):
        t0 = time.perf_counter()
        collect(plant, cfg, np.random.default_rng(k), transitions=transitions)
        times.append(time.perf_counter() - t0)
    plant.close()
    med = statistics.median(times)
    return {
        "transitions": transitions,
        "seconds_median": round(med, 3),
        "seconds_all": [round(t, 3) for t in times],
        "transitions_per_second": round(transitions / med),
        "substeps_per_transition": plant.substeps,
        "threads": cfg.data.threads,
    }


PI_ITERATIONS = 8  # per repeat of the PI-iteration benchmark, the first a warm-up


def run_benchmarks(
    config: Path | None, *, transitions: int, repeats: int, only: str | None = None, sets: list[str] | None = None
) -> dict:
    """All benchmarks (or one of collection, latency, pi_iteration); ``sets`` (``key=value``) override the
    PI-iteration benchmark's experiment files (every case alike)."""
    cfg = load_config(config) if config is not None else Config()
    if sets:  # checked before any benchmark runs
        if only not in (None, "pi_iteration"):
            raise UserError(f"bench --set: applies to the pi_iteration benchmark only, not to --only {only}")
        pi_iteration_configs(PI_ITERATIONS, sets)
    parts = {
        "collection": lambda: bench_collection(cfg, transitions, repeats),
        "latency": lambda: bench_latency(cfg),
        "pi_iteration_seconds": lambda: bench_pi_iteration(repeats=repeats, sets=sets),
    }
    return {k: f() for k, f in parts.items() if only is None or k.startswith(only)}


def bench_latency(cfg: Config, calls: int = 20000, mpc_steps: int = 100) -> dict:
    """Per-step cost of computing the control at batch 1: the deployed actor (numpy, load_policy) and the MPC
    baseline, side by side in one process; medians and p99 in microseconds."""
    import tempfile

    import torch

    from sadp_mf.baselines.mpc import MPCController
    from sadp_mf.nets import Actor
    from sadp_mf.plants.auv_model import eq67
    from sadp_mf.policy import POLICY_FILE, load_policy, save_module

    torch.manual_seed(0)
    # the experiment's deployed actor: the refined one's widths where the experiment refines, else SADP's
    hidden = list(cfg.refine.hidden) if cfg.refine.steps and cfg.refine.hidden is not None else cfg.networks.actor
    actor = Actor(
        torch.tensor([0.348, 0.348]),
        torch.tensor(cfg.problem.input_bound),
        hidden,
        cfg.networks.actor_activation,
    ).double()
    with tempfile.TemporaryDirectory() as d:
        save_module(actor, Path(d) / POLICY_FILE, "actor")
        policy = load_policy(d)
    x = np.array([[0.3, -0.3]])
    for _ in range(1000):
        policy(x)
    ns = np.empty(calls)
    for k in range(calls):
        t0 = time.perf_counter_ns()
        policy(x)
        ns[k] = time.perf_counter_ns() - t0
    mpc = MPCController(cfg)
    xm = np.array(cfg.problem.x0, dtype=float)
    mpc_ns = np.empty(mpc_steps)
    for k in range(mpc_steps):
        t0 = time.perf_counter_ns()
        u = mpc(xm)
        mpc_ns[k] = time.perf_counter_ns() - t0
        xm = eq67(xm, np.asarray(u).reshape(1), np.zeros(1))
    sadp_us, mpc_us = float(np.median(ns)) / 1e3, float(np.median(mpc_ns)) / 1e3
    return {
        "sadp_policy": "2-" + "-".join(str(h) for h in hidden) + "-1",
        "sadp_policy_us_median": round(sadp_us, 2),
        "sadp_policy_us_p99": round(float(np.percentile(ns, 99)) / 1e3, 2),
        "mpc_us_median": round(mpc_us, 1),
        "mpc_us_p99": round(float(np.percentile(mpc_ns, 99)) / 1e3, 1),
        "mpc_horizon": cfg.mpc.horizon,
        "ratio_mpc_over_sadp": round(mpc_us / sadp_us, 1),
    }


def pi_iteration_configs(iterations: int, sets: list[str] | None = None) -> dict[str, Config]:
    """The PI-iteration benchmark's cases (see ``bench_pi_iteration``), validated: a bad ``--set`` is a
    UserError before any benchmark runs."""
    if iterations < 2:
        raise ValueError(f"iterations {iterations}: at least 2 (the first is a warm-up, not timed)")
    for key, _ in parse_overrides(sets):
        if key in (["mode"], ["training", "pi_iterations"]):
            raise UserError(
                f"bench --set {'.'.join(key)}: set by the benchmark itself (each case's mode, "
                f"{iterations} iterations); any other key may be overridden"
            )
    root = Path(str(resources.files("sadp_mf.experiments")))  # experiments/ (see pyproject.toml)
    n = [f"training.pi_iterations={iterations}"]
    cases = {
        "same_settings/model_based": ("auv_model_free", [*n, "mode=model_based"]),
        "same_settings/model_free": ("auv_model_free", n),  # the experiment: the J_c fit in a worker process
        "same_settings/model_free_in_process": ("auv_model_free", [*n, "training.constraint_worker=false"]),
        "experiments/model_based": ("auv_model_based", n),
    }
    return {k: load_config(root / f"{name}.yaml", [*case, *(sets or [])]) for k, (name, case) in cases.items()}


def bench_pi_iteration(iterations: int = PI_ITERATIONS, repeats: int = 2, sets: list[str] | None = None) -> dict:
    """Median seconds per PI iteration (iterations 2..``iterations`` after the initialisation, every repeat) of
    model-based and model-free SADP on the same D_M, the cases interleaved in each repeat (a noisy machine then
    slows them alike).

    Cases: ``same_settings``: the model-free experiment with only the mode switched (the controlled comparison
    of the paper's Table 2; model-free with its J_c fit in a worker process, training.constraint_worker, as in the
    experiment), model-free also with the fit in the learner's process;
    ``experiments``: each mode's own experiment file (model-based: a smaller constraint pool and no cutting
    planes, tuned for its exact J_c). ``sets`` (``key=value``) are applied to every case's file after the case's
    own overrides (the CLI's ``bench --set``).
    """
    import torch

    from sadp_mf.data.collect import collect
    from sadp_mf.plants.auv import make_plant
    from sadp_mf.run import make_dynamics
    from sadp_mf.sadp.algorithm import SADP

    cfgs = pi_iteration_configs(iterations, sets)
    first = cfgs["same_settings/model_free"]
    plant = make_plant(first)
    data = collect(plant, first, np.random.default_rng(first.seed))
    plant.close()
    torch.set_num_threads(first.training.threads)  # as in ``sadp-mf run``
    learned, _ = make_dynamics(first, data, torch.Generator().manual_seed(1))  # fitted once, for both model-free
    times: dict[str, list[float]] = {k: [] for k in cfgs}
    for _ in range(repeats):
        for key, cfg in cfgs.items():
            dyn = learned if cfg.mode == "model_free" else make_dynamics(cfg, data, torch.Generator())[0]
            sadp = SADP(cfg, data, dynamics=dyn)
            try:
                sadp.initialise()
                times[key] += [sadp.step()["seconds"] for _ in range(iterations)][1:]  # the first: warm-up
            finally:
                sadp.close()
    out = {k: round(statistics.median(v), 3) for k, v in times.items()}
    out["iterations_timed"] = {k: len(v) for k, v in times.items()}
    out["torch_threads"] = torch.get_num_threads()
    out["ratio_model_based_over_model_free"] = {
        "same_settings": round(out["same_settings/model_based"] / out["same_settings/model_free"], 2),
        "same_settings_in_process": round(
            out["same_settings/model_based"] / out["same_settings/model_free_in_process"], 2
        ),
        "experiments": round(out["experiments/model_based"] / out["same_settings/model_free"], 2),
    }
    return out
