"""Refine a finished run's SADP policy again with other refinement settings, then judge it over states.

    python benchmarks/refine_again.py RUNDIR --out DIR [--set refine.KEY=VALUE ...] [--states 4000] [--gap 200]

The run's learner is restored from RUNDIR/checkpoint.pt (its policy iteration is not repeated), refined by
``sadp.refine.refine`` (refine.method's) with the run's config plus the overrides and the run's own refinement generator
(seed + 2, as ``sadp-mf run``), and the refined policy is written to DIR (a new directory, with the run's config,
disturbance player and viability kernel) and checked by ``verify --states N --optimality M``. One JSON line
with the refinement's report and the gap and safety figures is printed. RUNDIR is only read.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

from sadp_mf.errors import DivergenceError, UserError
from sadp_mf.plants.auv import make_plant
from sadp_mf.policy import save_module
from sadp_mf.run import load_or_collect, train
from sadp_mf.sadp.refine import refine
from sadp_mf.verify import load_run_config, verify_run


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="finished run directory (with checkpoint.pt)")
    ap.add_argument("--out", type=Path, required=True, help="new directory for the refined policy")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="override, e.g. refine.tolerance=0")
    ap.add_argument("--states", type=int, default=4000, help="disturbed closed loops of verify")
    ap.add_argument("--gap", type=int, default=200, help="kernel states of the gap")
    a = ap.parse_args(argv)
    try:
        if not (a.run / "checkpoint.pt").is_file():
            raise UserError(f"{a.run}: no checkpoint.pt (not a finished run directory)")
        if a.out.exists():
            raise UserError(f"--out {a.out}: exists (choose a new directory)")
        cfg = load_run_config(a.run, a.sets)  # keys retired since the run are dropped
        if cfg.refine.steps == 0:
            raise UserError("refine.steps is 0: nothing to refine (--set refine.steps=300)")
        torch.set_num_threads(cfg.training.threads)
        plant = make_plant(cfg)
        data, _ = load_or_collect(cfg, plant, a.run, resume=True)
        a.out.mkdir(parents=True)
        work = a.out / "learner"  # a copy of the checkpoint: RUNDIR is never written, even if training resumes
        work.mkdir()
        shutil.copy(a.run / "checkpoint.pt", work / "checkpoint.pt")
        learner, _ = train(cfg, data, plant, out=work, resume=True)
        t0 = time.perf_counter()
        actor, report = refine(
            learner,
            cfg.refine,
            constraint=cfg.constraint,
            problem=cfg.problem,
            networks=cfg.networks,
            gen=torch.Generator().manual_seed(cfg.seed + 2),
        )
        report["seconds"] = time.perf_counter() - t0
        learner.close()
        shutil.rmtree(work)
        for f in ["config.yaml", "disturbance.safetensors", *(p.name for p in a.run.glob("viability-*.npz"))]:
            shutil.copy(a.run / f, a.out / f)
        save_module(actor, a.out / "policy.safetensors", "actor")
        v = verify_run(a.out, a.states, optimality=a.gap)
    except UserError as e:
        print(f"refine_again: error: {e}", file=sys.stderr)
        return 2
    except DivergenceError as e:
        print(f"refine_again: diverged: {e}", file=sys.stderr)
        return 3
    o = v["optimality"]
    line = {
        "run": str(a.run),
        "sets": a.sets,
        "refine": {
            k: report.get(k)
            for k in (
                "method",
                "evaluations",
                "rounds",
                "model_relative_cost_after",
                "max_excess",
                "stopped",
                "seconds",
            )
        },
        "failing": v["violations"],
        "states": a.states,
        **{k: round(100 * o[k], 2) for k in ("gap_mean", "gap_median", "gap_p90", "gap_max")},
        "gain_at_origin": np.round(o["gain_at_origin"], 3).tolist(),
        "worst": [np.round(w["x0"], 3).tolist() for w in o["worst"][:3]],
    }
    print(json.dumps(line))
    return 0


if __name__ == "__main__":
    sys.exit(main())
