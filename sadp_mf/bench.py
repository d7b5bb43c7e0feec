"""Benchmarks that print figures (never timed unit tests): medians over repeats, side by side in one process."""

from __future__ import annotations

import statistics
import subprocess
import tempfile
import time
from importlib import resources
from pathlib import Path

import numpy as np

from sadp_mf.config import Config, load_config, parse_overrides, write_resolved
from sadp_mf.errors import UserError
from sadp_mf.export import CPolicy, compile_c, onnx_bytes, onnx_session, read_source, write_c
from sadp_mf.policy import POLICY_FILE, save_module


def bench_collection(cfg: Config, transitions: int, repeats: int) -> dict:
    """Seconds to collect ``transitions`` transitions on the MuJoCo plant (median of repeats)."""
    from sadp_mf.data.collect import collect  # torch, MuJoCo, CasADi per benchmark: a bad config is told first
    from sadp_mf.plants.auv import make_plant

    plant = make_plant(cfg)
    times = []
    for k in range(repeats):
        t0 = time.perf_counter()
        collect(plant, cfg.data, np.random.default_rng(k), problem=cfg.problem, transitions=transitions)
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
    """All benchmarks (or one of collection, latency, pi_iteration, pi_iteration_mc); ``sets`` (``key=value``)
    override the PI-iteration benchmarks' experiment files (every case alike)."""
    cfg = load_config(config) if config is not None else Config()
    if sets:  # checked before any benchmark runs
        if only not in (None, "pi_iteration", "pi_iteration_mc"):
            raise UserError(f"bench --set: applies to the PI-iteration benchmarks only, not to --only {only}")
        if only != "pi_iteration_mc":
            pi_iteration_configs(PI_ITERATIONS, sets)
        if only != "pi_iteration":
            pi_iteration_mc_configs(PI_ITERATIONS, sets)
    parts = {
        "collection": lambda: bench_collection(cfg, transitions, repeats),
        "latency": lambda: bench_latency(cfg),
        "pi_iteration_seconds": lambda: bench_pi_iteration(repeats=repeats, sets=sets),
        "pi_iteration_mc_seconds": lambda: bench_pi_iteration_mc(sets=sets),  # one repeat: see its docstring
    }
    return {k: f() for k, f in parts.items() if only is None or k in (only, f"{only}_seconds")}


# The C benchmark harness: `calls` calls of the exported policy per repeat on 1024 states of the box (cycled, so
# the call cannot be hoisted; the output summed into a volatile), one line "ns per call" per repeat.
C_HARNESS = r"""
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "sadp_policy.h"

int main(int argc, char **argv)
{
    static double xs[1024][SADP_POLICY_N_IN];
    double u[SADP_POLICY_N_OUT];
    volatile double sink = 0.0;
    long calls = argc > 1 ? atol(argv[1]) : 100000, c;
    int repeats = argc > 2 ? atoi(argv[2]) : 11, k, i, r;
    for (k = 0; k < 1024; ++k)
        for (i = 0; i < SADP_POLICY_N_IN; ++i)
            xs[k][i] = BOX * (2.0 * (double)((k * 37 + i * 511) % 1024) / 1023.0 - 1.0);
    for (r = 0; r < repeats; ++r) {
        struct timespec t0, t1;
        clock_gettime(CLOCK_MONOTONIC, &t0);
        for (c = 0; c < calls; ++c) {
            sadp_policy(xs[c & 1023], u);
            sink += u[0];
        }
        clock_gettime(CLOCK_MONOTONIC, &t1);
        printf("%.3f\n", ((double)(t1.tv_sec - t0.tv_sec) * 1e9 + (double)(t1.tv_nsec - t0.tv_nsec)) / (double)calls);
    }
    return 0;
}
"""
C_BUILDS = {"c_loop": ("-O2",), "c_loop_native": ("-O3", "-march=native")}  # portable, and tuned to this CPU


def bench_c_loop(source: Path, box: float, flags: tuple[str, ...], calls: int, repeats: int) -> list[float]:
    """ns per call of the exported C policy in a C loop (one figure per repeat), the harness built with ``flags``
    beside ``source`` (NAME.c with its sadp_policy.h)."""
    main = source.parent / "bench_main.c"
    main.write_text(f"#define BOX {box!r}\n{C_HARNESS}")
    exe = compile_c([main, source], source.parent / ("bench_" + "_".join(f.strip("-=") for f in flags)), flags=flags)
    done = subprocess.run([str(exe), str(calls), str(repeats)], capture_output=True, text=True, check=True)
    return [float(v) for v in done.stdout.split()]


def _per_call_ns(fn, x, calls: int, warmup: int = 1000) -> np.ndarray:
    """ns of each of ``calls`` calls fn(x), after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn(x)
    ns = np.empty(calls)
    for k in range(calls):
        t0 = time.perf_counter_ns()
        fn(x)
        ns[k] = time.perf_counter_ns() - t0
    return ns


def _mpc_ns(cfg: Config, solver: str, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """ns per control step of the MPC (``solver``) in a closed loop of eq. (67) from x0, starting cold: the call
    (what a Python control loop pays) and the time inside the solver (CasADi's own timer, without the call's
    conversions between numpy and CasADi)."""
    from sadp_mf.baselines.mpc import MPCController  # CasADi, MuJoCo, torch: only in this benchmark
    from sadp_mf.plants.auv_model import eq67

    mpc = MPCController(cfg.model_copy(update={"mpc": cfg.mpc.model_copy(update={"solver": solver})}))
    x = np.array(cfg.problem.x0, dtype=float)
    ns, inside = np.empty(steps), np.empty(steps)
    for k in range(steps):
        t0 = time.perf_counter_ns()
        u = mpc(x)
        ns[k] = time.perf_counter_ns() - t0
        inside[k] = mpc.last_solver_seconds * 1e9
        x = eq67(x, np.asarray(u).reshape(1), np.zeros(1))
    return ns, inside


def bench_latency(
    cfg: Config, calls: int = 20000, mpc_steps: int = 100, c_calls: int = 200_000, c_repeats: int = 21
) -> dict:
    """Per-step cost of computing the control at batch 1, side by side in one sitting: the deployed actor (of the
    experiment's widths, randomly initialised) as exported C in a C loop (ns per call, median of ``c_repeats``
    loops of ``c_calls`` calls; built -O2 and -O3 -march=native) and through ctypes, as numpy (``load_policy``),
    through ONNX Runtime; the MPC with IPOPT and with RTI (``mpc.solver``), ``mpc_steps`` closed-loop steps of
    eq. (67) from x0 (the call from Python, and ``*_in_solver``: the time inside CasADi's solver). Medians and
    p99 in microseconds, and each one's ratio to the C loop (-O2). A case whose tool is missing (no C compiler, no
    onnxruntime) is listed under ``skipped`` with the reason."""
    import torch  # torch (seconds) only in the benchmarks that need it: a bad config is told first

    from sadp_mf.nets import Actor

    torch.manual_seed(0)
    # the experiment's deployed actor: the refined one's widths where the experiment refines, else SADP's
    hidden = list(cfg.refine.hidden) if cfg.refine.steps and cfg.refine.hidden is not None else cfg.networks.actor
    actor = Actor(
        torch.tensor([0.348, 0.348]),
        torch.tensor(cfg.problem.input_bound),
        hidden,
        cfg.networks.actor_activation,
        odd=cfg.networks.actor_odd,  # an odd actor deploys at twice the width
    ).double()
    x = np.array([[0.3, -0.3]])
    ns: dict[str, np.ndarray | list[float]] = {}
    skipped: dict[str, str] = {}
    with tempfile.TemporaryDirectory() as d:
        save_module(actor, Path(d) / POLICY_FILE, "actor")
        write_resolved(cfg, d)
        src = read_source(d)
        policy = src.policy
        source = write_c(src, Path(d) / "sadp_policy.c")[0]
        box = float(np.max(np.abs(np.concatenate([src.box_low, src.box_high]))))
        for name, flags in C_BUILDS.items():
            try:
                ns[name] = bench_c_loop(source, box, flags, c_calls, c_repeats)
            except (RuntimeError, OSError) as e:  # no compiler, or a flag it does not take
                skipped[name] = str(e).splitlines()[0]
        try:
            lib = compile_c([source], Path(d) / "libsadp_policy.so", shared=True)
            c_policy = CPolicy(lib, 2, 1)
            ns["c_ctypes"] = _per_call_ns(c_policy.one, x[0], calls)
        except (RuntimeError, OSError) as e:
            skipped["c_ctypes"] = str(e).splitlines()[0]
        ns["numpy"] = _per_call_ns(policy, x, calls)
        try:
            session = onnx_session(onnx_bytes(src))
            ns["onnxruntime"] = _per_call_ns(lambda z: session.run(["u"], {"x": z}), x, calls)
        except ImportError as e:
            skipped["onnxruntime"] = f"the [onnx] extra is not installed ({e})"
    ns["mpc_ipopt"], ns["mpc_ipopt_in_solver"] = _mpc_ns(cfg, "ipopt", mpc_steps)
    ns["mpc_rti"], ns["mpc_rti_in_solver"] = _mpc_ns(cfg, "rti", mpc_steps)
    median_us = {k: float(np.median(v)) / 1e3 for k, v in ns.items()}
    p99_us = {k: float(np.percentile(v, 99)) / 1e3 for k, v in ns.items() if not k.startswith("c_loop")}
    ref = median_us.get("c_loop")
    sadp_us, mpc_us = median_us["numpy"], median_us["mpc_ipopt"]
    return {
        "sadp_policy": "2-" + "-".join(str(h) for h in hidden) + "-1",
        "sadp_policy_us_median": round(sadp_us, 2),
        "sadp_policy_us_p99": round(p99_us["numpy"], 2),
        "mpc_us_median": round(mpc_us, 1),
        "mpc_us_p99": round(p99_us["mpc_ipopt"], 1),
        "mpc_horizon": cfg.mpc.horizon,
        "ratio_mpc_over_sadp": round(mpc_us / sadp_us, 1),
        "us_median": {k: round(v, 4 if k.startswith("c_") else 2) for k, v in median_us.items()},
        "us_p99": {k: round(v, 2) for k, v in p99_us.items()},
        "c_loop_ns_range": {k: [round(min(ns[k])), round(max(ns[k]))] for k in C_BUILDS if k in ns},
        "c_flags": {k: " ".join(f) for k, f in C_BUILDS.items()},
        "ratio_to_c_loop": None if ref is None else {k: round(v / ref, 1) for k, v in median_us.items()},
        "ratio_mpc_rti_over_c_loop": None if ref is None else round(median_us["mpc_rti"] / ref, 1),
        "ratio_mpc_rti_in_solver_over_c_loop": None if ref is None else round(median_us["mpc_rti_in_solver"] / ref, 1),
        "ratio_mpc_ipopt_over_mpc_rti": round(mpc_us / median_us["mpc_rti"], 1),
        "skipped": skipped,
    }


def _check_sets(iterations: int, sets: list[str] | None) -> None:
    """The PI-iteration benchmarks' own keys are not ``--set``'s (a UserError); at least 2 iterations."""
    if iterations < 2:
        raise ValueError(f"iterations {iterations}: at least 2 (the first is a warm-up, not timed)")
    for key, _ in parse_overrides(sets):
        if key in (["mode"], ["training", "pi_iterations"]):
            raise UserError(
                f"bench --set {'.'.join(key)}: set by the benchmark itself (each case's mode, "
                f"{iterations} iterations); any other key may be overridden"
            )


def pi_iteration_configs(iterations: int, sets: list[str] | None = None) -> dict[str, Config]:
    """The PI-iteration benchmark's cases (see ``bench_pi_iteration``), validated: a bad ``--set`` is a
    UserError before any benchmark runs."""
    _check_sets(iterations, sets)
    root = Path(str(resources.files("sadp_mf.experiments")))  # experiments/ (see pyproject.toml)
    n = [f"training.pi_iterations={iterations}"]
    cases = {
        # the J_c network's slope fit is model-free only (model-based has no J_c network): off, all else as the file
        "same_settings/model_based": ("auv_model_free", [*n, "mode=model_based", "constraint.slope_weight=0"]),
        "same_settings/model_free": ("auv_model_free", n),  # the experiment: the J_c fit in a worker process
        "same_settings/model_free_in_process": ("auv_model_free", [*n, "training.constraint_worker=false"]),
        "experiments/model_based": ("auv_model_based", n),
    }
    return {k: load_config(root / f"{name}.yaml", [*case, *(sets or [])]) for k, (name, case) in cases.items()}


def _timed_iterations(sadp, iterations: int) -> list[float]:
    """The seconds of PI iterations 2..``iterations`` of a learner, initialised here (the first iteration is a
    warm-up, not timed); the learner is closed after."""
    try:
        sadp.initialise()
        return [sadp.step()["seconds"] for _ in range(iterations)][1:]
    finally:
        sadp.close()


def _medians(times: dict[str, list[float]]) -> dict:
    """Each case's median seconds (3 decimals) and how many iterations it timed."""
    out: dict = {k: round(statistics.median(v), 3) for k, v in times.items()}
    out["iterations_timed"] = {k: len(v) for k, v in times.items()}
    return out


def pi_iteration_mc_configs(iterations: int, sets: list[str] | None = None) -> dict[str, Config]:
    """The Monte-Carlo PI-iteration benchmark's cases, validated as ``pi_iteration_configs``'."""
    _check_sets(iterations, sets)
    path = Path(str(resources.files("sadp_mf.experiments"))) / "auv_model_free_mc.yaml"
    n = [f"training.pi_iterations={iterations}", *(sets or [])]
    return {
        "monte_carlo": load_config(path, n),
        "monte_carlo_in_process": load_config(path, [*n, "training.constraint_worker=false"]),
    }


def bench_pi_iteration_mc(iterations: int = PI_ITERATIONS, repeats: int = 1, sets: list[str] | None = None) -> dict:
    """Median seconds per PI iteration (iterations 2..``iterations``, every repeat) of the Monte-Carlo-return
    experiment (``auv_model_free_mc.yaml``: its J_c fit in a worker process beside the value episodes and PEV) and
    of the same with the fit in the learner's process, the plant's episodes included (they are the mode's data).
    One repeat by default: each case's initialisation runs the constraint pool's 409,600 plant steps and a
    3000-step fit."""
    import torch  # torch, MuJoCo and the learner only in this benchmark, as above

    from sadp_mf.data.collect import collect
    from sadp_mf.plants.auv import make_plant
    from sadp_mf.sadp.algorithm import SADP

    cfgs = pi_iteration_mc_configs(iterations, sets)
    plant = make_plant(cfgs["monte_carlo"])
    try:
        data = collect(plant, cfgs["monte_carlo"].data, np.random.default_rng(0), problem=cfgs["monte_carlo"].problem)
        torch.set_num_threads(cfgs["monte_carlo"].training.threads)
        times: dict[str, list[float]] = {k: [] for k in cfgs}
        for _ in range(repeats):
            for key, cfg in cfgs.items():
                times[key] += _timed_iterations(SADP(cfg, data, plant=plant), iterations)
    finally:
        plant.close()
    out = _medians(times)
    out["worker_speedup"] = round(out["monte_carlo_in_process"] / out["monte_carlo"], 2)
    return out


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
    import torch  # torch, MuJoCo and the learner only in this benchmark, as above

    from sadp_mf.data.collect import collect
    from sadp_mf.plants.auv import make_plant
    from sadp_mf.run import make_dynamics
    from sadp_mf.sadp.algorithm import SADP

    cfgs = pi_iteration_configs(iterations, sets)
    first = cfgs["same_settings/model_free"]
    plant = make_plant(first)
    data = collect(plant, first.data, np.random.default_rng(first.seed), problem=first.problem)
    plant.close()
    torch.set_num_threads(first.training.threads)  # as in ``sadp-mf run``
    learned, _ = make_dynamics(first, data, torch.Generator().manual_seed(1))  # fitted once, for both model-free
    times: dict[str, list[float]] = {k: [] for k in cfgs}
    for _ in range(repeats):
        for key, cfg in cfgs.items():
            dyn = learned if cfg.mode == "model_free" else make_dynamics(cfg, data, torch.Generator())[0]
            times[key] += _timed_iterations(SADP(cfg, data, dynamics=dyn), iterations)
    out = _medians(times)
    out["torch_threads"] = torch.get_num_threads()
    out["ratio_model_based_over_model_free"] = {
        "same_settings": round(out["same_settings/model_based"] / out["same_settings/model_free"], 2),
        "same_settings_in_process": round(
            out["same_settings/model_based"] / out["same_settings/model_free_in_process"], 2
        ),
        "experiments": round(out["experiments/model_based"] / out["same_settings/model_free"], 2),
    }
    return out
