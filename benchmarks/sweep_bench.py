"""The sweep's speed-up and Ray's start-up overhead: a sweep of 6 trials on a local Ray with 2 CPUs against the
same 6 trials one after another in this process (``sadp_mf.trial.run_trial``, no Ray).

    python benchmarks/sweep_bench.py [--config experiments/auv_model_free.yaml] [--trials 6] [--cpus 2]
                                     [--verify-states 1000] [--verify-optimality 200] [--out FILE.json]

Run it alone on the machine: every other process takes the same cores (the load average before and after is in
the output). The trials are the config at seeds 0..N-1 (one D_M, collected once in both legs); the kernel and the
references of ``verify`` are computed before either leg (untimed, in $SADP_MF_CACHE), so both legs do the same
work: the D_M, the trainings, the verifications. With one torch thread per trial (training.threads: 1) the ideal
ratio is the CPUs, less the rounding of trials to rounds (6 on 2: 2.0). The start-up overhead is timed apart:
``ray.init`` of a local Ray, the first task (a worker started), the first task that imports the trial code (torch
and MuJoCo in a fresh worker), ``ray.shutdown``. Both legs must give the same results (``same_results``).

``--config experiments/smoke.yaml --verify-states 8 --verify-optimality 2`` checks the script in a minute.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from sadp_mf.aggregate import DETERMINISTIC
from sadp_mf.sweep import OBJECT_STORE, run_sweep
from sadp_mf.sweep_plan import Plan, build_plan

ROOT = Path(__file__).resolve().parents[1]


def _import_trial() -> float:
    """In a Ray worker: seconds to import the trial code (torch, MuJoCo, the run)."""
    t0 = time.perf_counter()
    import sadp_mf.trial  # noqa: F401

    return time.perf_counter() - t0


def ray_startup(cpus: int) -> dict:
    """Seconds of a local Ray's start, its first task, its first task importing the trial code, its shutdown."""
    import ray  # the [sweep] extra

    t0 = time.perf_counter()
    ray.init(
        address="local",
        num_cpus=cpus,
        include_dashboard=False,
        object_store_memory=OBJECT_STORE,
        log_to_driver=False,
        logging_level=logging.WARNING,
    )
    t1 = time.perf_counter()
    ray.get(ray.remote(lambda: None).remote())
    t2 = time.perf_counter()
    inside = ray.get(ray.remote(_import_trial).remote())
    t3 = time.perf_counter()
    ray.shutdown()
    t4 = time.perf_counter()
    return {
        "init_seconds": t1 - t0,
        "first_task_seconds": t2 - t1,
        "first_trial_import_seconds": t3 - t2,
        "import_inside_worker_seconds": inside,
        "shutdown_seconds": t4 - t3,
        "ray_version": ray.__version__,
    }


def warm_caches(plan: Plan) -> float:
    """The verify kernel and the references every trial needs (untimed in both legs); returns their seconds."""
    from sadp_mf.optimality import cache_dir, draw_states, reference_costs
    from sadp_mf.trial import trial_config
    from sadp_mf.viability import viable_kernel

    t0 = time.perf_counter()
    for setting in plan.settings:
        cfg = trial_config(setting.resolved, None)
        viable_kernel(cfg, 0.05, cache_dir=cache_dir())  # verify's uniform +-0.05
        states, _ = draw_states(cfg, max(plan.verify_optimality, cfg.eval_gap_states), cache_in=cache_dir())
        reference_costs(cfg, np.concatenate([states, [cfg.problem.x0]]), cfg.eval_steps)
    return time.perf_counter() - t0


def sequential(plan: Plan, work: Path) -> tuple[float, dict[str, dict]]:
    """The plan's trials one after another in this process, on one D_M; (wall seconds, {id: record})."""
    t0 = time.perf_counter()
    from sadp_mf.trial import collect_shared, run_trial

    buffers = {key: collect_shared(cfg, work / "data" / key) for key, cfg in plan.data_groups().items()}
    records = {}
    for t in plan.trials:
        records[t.id] = run_trial(
            t.id,
            t.resolved,
            work / "trials" / t.id,
            buffer=buffers.get(t.setting.data_key),
            verify_states=plan.verify_states,
            verify_optimality=plan.verify_optimality,
        )
    return time.perf_counter() - t0, records


def on_ray(plan: Plan, work: Path, cpus: int) -> tuple[float, dict[str, dict]]:
    """The same trials as ``sadp-mf sweep --cpus CPUS`` (a local Ray started and stopped inside the time)."""
    t0 = time.perf_counter()
    run_sweep(plan, work, cpus=cpus)
    seconds = time.perf_counter() - t0
    records = {t.id: json.loads((work / "trials" / t.id / "trial.json").read_text()) for t in plan.trials}
    return seconds, records


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=ROOT / "experiments" / "auv_model_free.yaml")
    ap.add_argument("--trials", type=int, default=6, help="seeds 0..N-1 of the config")
    ap.add_argument("--cpus", type=int, default=2, help="CPUs of the local Ray")
    ap.add_argument("--verify-states", type=int, default=1000)
    ap.add_argument("--verify-optimality", type=int, default=200)
    ap.add_argument("--set", dest="sets", action="append", default=[], help="config override key=value")
    ap.add_argument("--out", type=Path, help="write the figures as JSON here too")
    a = ap.parse_args()
    plan = build_plan(
        [a.config],
        list(range(a.trials)),
        [],
        a.sets,
        verify_states=a.verify_states,
        verify_optimality=a.verify_optimality,
    )
    load_before = os.getloadavg()
    if load_before[0] > 0.5:
        print(f"warning: load average {load_before[0]:.2f}: the machine is not idle", file=sys.stderr)
    startup = ray_startup(a.cpus)
    warm = warm_caches(plan)
    with tempfile.TemporaryDirectory(prefix="sadp-mf-sweep-bench-") as tmp:
        seq_s, seq = sequential(plan, Path(tmp) / "sequential")
        ray_s, par = on_ray(plan, Path(tmp) / "sweep", a.cpus)
    same = all(
        seq[i]["status"] == par[i]["status"] == "finished"
        and all(seq[i]["summary"][k] == par[i]["summary"][k] for k in DETERMINISTIC)
        for i in seq
    )
    rounds = math.ceil(a.trials / a.cpus)
    result = {
        "config": str(a.config),
        "sets": a.sets,
        "trials": a.trials,
        "cpus": a.cpus,
        "verify": {"states": a.verify_states, "optimality": a.verify_optimality},
        "ray_startup": startup,
        "warm_caches_seconds": warm,
        "sequential_seconds": seq_s,
        "sweep_seconds": ray_s,
        "speedup": seq_s / ray_s,
        "ideal_speedup": a.trials / rounds,
        "trial_seconds_median": {
            "sequential": statistics.median(r["seconds"] for r in seq.values()),
            "sweep": statistics.median(r["seconds"] for r in par.values()),
        },
        "same_results": same,
        "load_average_before_after": [load_before[0], os.getloadavg()[0]],
        "nproc": os.cpu_count(),
    }
    print(json.dumps(result, indent=2))
    s = startup
    print(
        f"\n{a.trials} trials of {a.config.name}: in sequence {seq_s:.1f} s, on Ray with {a.cpus} CPUs {ray_s:.1f} s: "
        f"{result['speedup']:.2f}x (ideal {result['ideal_speedup']:.2f}x); Ray's start-up: "
        f"init {s['init_seconds']:.1f} s, first task {s['first_task_seconds']:.1f} s, first import of the trial code "
        f"{s['first_trial_import_seconds']:.1f} s, shutdown {s['shutdown_seconds']:.1f} s; same results: {same}"
    )
    if a.out:
        a.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
