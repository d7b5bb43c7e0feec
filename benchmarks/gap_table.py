"""The headline table from finished run directories: the gap to each state's own optimum over kernel states
(mean, median, p90, max), the gap from x0, safety over disturbed runs, SADP's own policy's gap, the run's time.

    python benchmarks/gap_table.py RUNDIR... [--states 200] [--safety 4000] [--out docs/results.md]

Each run is checked by ``sadp-mf verify DIR --optimality N --states M`` (uniform +-0.05 for the safety runs; the
gap over the run's eval_steps, as the gap from x0; the references are cached, so a second table is fast). With
--out, the table replaces the block between the markers
``<!-- gap-table -->`` and ``<!-- /gap-table -->`` of that file (appended if there is none).
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np

from sadp_mf.optimality import reference_costs
from sadp_mf.policy import read_metrics
from sadp_mf.verify import load_run_config, verify_run

MARK = ("<!-- gap-table -->", "<!-- /gap-table -->")


def row(run: Path, states: int, safety: int) -> dict:
    cfg = load_run_config(run)
    m = read_metrics(run)
    v = verify_run(run, safety, optimality=states)
    o = v["optimality"]
    j_x0, _ = reference_costs(cfg, np.array([cfg.problem.x0]), cfg.eval_steps)
    own = None
    if (run / "policy_sadp.safetensors").is_file():
        own = verify_run(run, 1, optimality=states, policy_file="policy_sadp.safetensors")["optimality"]
    return {
        "run": run.name,
        "mode": m["mode"],
        "seed": cfg.seed,
        "x0_gap": m["closed_loop_discounted"] / float(j_x0[0]) - 1,
        "mean": o["gap_mean"],
        "median": o["gap_median"],
        "p90": o["gap_p90"],
        "max": o["gap_max"],
        "nominal_violating": o["violating"],
        "failing": v["violations"],
        "safety_runs": safety,
        "sadp_mean": own["gap_mean"] if own else o["gap_mean"],
        "run_seconds": m.get("run_seconds"),
        "gain": o["gain_at_origin"],
        "odd_error": o["odd_error"],
    }


def markdown(rows: list[dict], states: int) -> str:
    pct = lambda v: "-" if v is None else f"{100 * v:+.2f} %"  # noqa: E731 (None: no state kept the box)
    lines = [
        f"| run | mode | seed | from x0 | mean over {states} states | median | p90 | max | failing (uniform +-0.05) "
        "| SADP's own, mean | gain at 0 | odd error |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['run']} | {r['mode']} | {r['seed']} | {pct(r['x0_gap'])} | {pct(r['mean'])} | {pct(r['median'])} "
            f"| {pct(r['p90'])} | {pct(r['max'])} | {r['failing']} of {r['safety_runs']} | {pct(r['sadp_mean'])} "
            f"| [{r['gain'][0]:.2f}, {r['gain'][1]:.2f}] | {r['odd_error']:.3f} |"
        )
    return "\n".join(lines)


def replace_block(text: str, table: str) -> str | None:
    """``text`` with the block between the gap-table markers replaced by ``table``; None if it has no block."""
    pattern = re.compile(re.escape(MARK[0]) + ".*?" + re.escape(MARK[1]), re.S)
    if not pattern.search(text):
        return None
    return pattern.sub(lambda _: f"{MARK[0]}\n{table}\n{MARK[1]}", text, count=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--states", type=int, default=200, help="kernel states of the gap")
    ap.add_argument("--safety", type=int, default=4000, help="disturbed runs of the safety check")
    ap.add_argument("--out", type=Path, help="markdown file whose gap-table block is replaced")
    ap.add_argument("--json", type=Path, help="write the rows as JSON too")
    a = ap.parse_args()
    rows = [row(r, a.states, a.safety) for r in a.runs]
    table = markdown(rows, a.states)
    print(table)
    if a.json:
        a.json.write_text(json.dumps(rows, indent=2))
    if a.out:
        text = a.out.read_text() if a.out.is_file() else ""
        replaced = replace_block(text, table)
        a.out.write_text(replaced if replaced is not None else f"{text}\n{MARK[0]}\n{table}\n{MARK[1]}\n")


if __name__ == "__main__":
    main()
