"""Benchmarks that print figures (never timed unit tests): medians over repeats, side by side in one process."""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np

from sadp_mf.config import Config, load_config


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


def run_benchmarks(config: Path | None, *, transitions: int, repeats: int) -> dict:
    cfg = load_config(config) if config is not None else Config()
    return {"collection": bench_collection(cfg, transitions, repeats)}
