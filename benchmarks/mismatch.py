"""Model-mismatch sweep (Remark 10): model-based SADP keeps eq. (67) while the plant differs; model-free SADP
learns from the real plant's data. Prints a markdown table of cost, gap to the plant's own constrained optimum,
violations from x0, and the closed-loop check over the plant's own viability kernel (``verify``: --states
initial states, uniform +-0.05 disturbance), per plant override and mode.

    python benchmarks/mismatch.py [--out runs/mismatch] [--scales 0.7 1.3] [--states 300]
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

from sadp_mf.baselines.mpc import reference_optimum
from sadp_mf.config import load_config
from sadp_mf.errors import DivergenceError
from sadp_mf.policy import read_metrics
from sadp_mf.run import run_experiment
from sadp_mf.verify import verify_run

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "mismatch")
    ap.add_argument("--scales", type=float, nargs="+", default=[0.7, 1.3])
    ap.add_argument("--states", type=int, default=300, help="initial states of the verify check per cell")
    args = ap.parse_args()
    rows = []
    for damping, rudder in itertools.product(args.scales, args.scales):
        sets = [f"plant.overrides.damping_scale={damping}", f"plant.overrides.rudder_gain_scale={rudder}"]
        optimum = reference_optimum(load_config(ROOT / "experiments" / "auv_mismatch.yaml", sets))["discounted_cost"]
        for mode in ("model_based", "model_free"):
            cfg = load_config(ROOT / "experiments" / "auv_mismatch.yaml", [*sets, f"mode={mode}"])
            out = args.out / f"d{damping}_k{rudder}_{mode}"
            try:
                m = read_metrics(out) if (out / "metrics.json").is_file() else run_experiment(cfg, out, force=True)
            except DivergenceError as e:  # a result too: the mode cannot learn this plant with these settings
                rows.append({"damping_scale": damping, "rudder_gain_scale": rudder, "mode": mode, "diverged": str(e)})
                print(json.dumps(rows[-1]), flush=True)
                continue
            rows.append(
                {
                    "damping_scale": damping,
                    "rudder_gain_scale": rudder,
                    "mode": mode,
                    "closed_loop_discounted": m["closed_loop_discounted"],
                    "optimum": optimum,
                    "gap_percent": 100 * (m["closed_loop_discounted"] / optimum - 1),
                    "violations": m["violations"],
                    "max_abs_psi": m["max_abs_psi"],
                    "verify": verify_run(out, states=args.states, disturbance_spec="uniform:0.05"),
                }
            )
            print(json.dumps(rows[-1]), flush=True)
    lines = [
        "| damping x | rudder gain x | mode | discounted cost | plant optimum | gap | violating steps | max abs psi "
        "| verify: failing runs (uniform +-0.05) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        if "diverged" in r:
            lines.append(
                f"| {r['damping_scale']} | {r['rudder_gain_scale']} | {r['mode']} | diverged: {r['diverged']} "
                "| | | | | |"
            )
            continue
        lines.append(
            f"| {r['damping_scale']} | {r['rudder_gain_scale']} | {r['mode']} | {r['closed_loop_discounted']:.3f} "
            f"| {r['optimum']:.3f} | {r['gap_percent']:+.1f} % | {r['violations']} | {r['max_abs_psi']:.3f} "
            f"| {r['verify']['violations']} / {r['verify']['states']} |"
        )
    table = "\n".join(lines)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "mismatch.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main()
