"""The README's headline block from a finished sweep: the sweep's summary table (mean over seeds [bootstrap
interval]) and one row per trial (gap from x0, the gap over kernel states, failing runs, SADP's own policy, the
plant's data budget), written between ``<!-- gap-table -->`` and ``<!-- /gap-table -->`` of a file.

    python benchmarks/headline.py SWEEP [SWEEP ...] [--out README.md]

It reads only the sweep's files (sweep.json, trials/*/trial.json, trials/*/verify.json, trials/*/run/metrics.json;
``sadp-mf sweep ... --verify-states N --verify-optimality M`` writes them); without --out it prints the block.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gap_table import MARK, replace_block  # the marked block, shared with benchmarks/gap_table.py (beside it)

from sadp_mf.aggregate import markdown
from sadp_mf.errors import UserError
from sadp_mf.sweep_plan import read_plan

MODES = {"model_free/learned_dynamics": "model-free", "model_free/monte_carlo": "model-free (MC returns)"}


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:+.2f} %"


def trial_rows(sweep: Path, skip: set[str] = frozenset()) -> list[str]:
    """One markdown row per finished trial with a verification, in the sweep's trial order (not those of the
    settings in ``skip``)."""
    rows = []
    for t in read_plan(sweep).trials:
        if t.id.rsplit("-s", 1)[0] in skip:
            continue
        d = sweep / "trials" / t.id
        rec = json.loads((d / "trial.json").read_text()) if (d / "trial.json").is_file() else None
        if rec is None or rec["status"] != "finished" or not (d / "verify.json").is_file():
            continue
        v = json.loads((d / "verify.json").read_text())
        o, m = v["optimality"], json.loads((d / "run" / "metrics.json").read_text())
        own = m.get("optimality_sadp") or {}
        if (d / "verify_sadp.json").is_file():  # SADP's own over the trial's own states and disturbed runs
            vs = json.loads((d / "verify_sadp.json").read_text())
            own = {**vs["optimality"], "failing": f"{vs['violations']} of {vs['states']}"}
        budget = (m.get("plant_budget") or {}).get("transitions")
        rows.append(
            "| "
            + " | ".join(
                [
                    MODES.get(m["mode"], m["mode"].replace("_", "-")),
                    str(t.seed),
                    _pct(rec["summary"]["gap_x0"]),
                    _pct(o["gap_mean"]),
                    _pct(o["gap_median"]),
                    _pct(o["gap_p90"]),
                    f"{100 * o['gap_max']:+.1f} %",
                    f"{v['violations']} of {v['states']}",
                    "-" if not own else f"{100 * own['gap_mean']:+.1f} % ({own['states']})",
                    own.get("failing", "-"),
                    "-" if budget is None else f"{budget:,}",
                ]
            )
            + " |"
        )
    return rows


def block(sweeps: list[Path]) -> str:
    """The text between the markers: the summary table, then the per-trial table, of one or more sweeps (their
    settings' rows one after the other; a setting of an earlier sweep hides the same setting of a later one; each
    sweep's verification sizes must agree)."""
    results = [json.loads((sweep / "sweep.json").read_text()) for sweep in sweeps]
    sizes = {(r["verify"]["optimality"], r["verify"].get("states")) for r in results}
    if len(sizes) > 1:
        raise UserError(f"the sweeps were verified with different sizes {sorted(sizes)}: one table cannot hold them")
    summary, seen, hidden = [], set(), []
    for i, result in enumerate(results):
        rows = [ln for ln in markdown(result).splitlines() if ln.startswith("|")]
        fresh = [r for r in rows[2:] if r.split("|")[1].strip() not in seen]
        hidden.append(set(seen))
        seen |= {r.split("|")[1].strip() for r in rows[2:]}
        summary += (rows[:2] if i == 0 else []) + fresh  # the header once
    n = results[0]["verify"]["optimality"]
    head = [
        "mode",
        "seed",
        "from x0",
        f"mean over {n} states",
        "median",
        "p90",
        "max",
        "failing (uniform +-0.05)",
        "SADP's own, mean (states)",
        "SADP's own, failing",
        "plant transitions",
    ]
    per_trial = ["| " + " | ".join(head) + " |", "| " + " | ".join("---" for _ in head) + " |"]
    per_trial += [row for sweep, skip in zip(sweeps, hidden, strict=True) for row in trial_rows(sweep, skip)]
    return "\n".join([*summary, "", "Per seed:", "", *per_trial])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep", type=Path, nargs="+", help="finished sweep directories (sadp-mf sweep --out)")
    ap.add_argument("--out", type=Path, help="replace the block between the markers of this file (e.g. README.md)")
    a = ap.parse_args()
    for sweep in a.sweep:
        if not (sweep / "sweep.json").is_file():
            sys.exit(f"headline.py: error: {sweep}: no sweep.json (not a finished sweep directory)")
    try:
        text = block(a.sweep)
    except UserError as e:
        sys.exit(f"headline.py: error: {e}")
    if a.out is None:
        print(text)
        return
    doc = replace_block(a.out.read_text(), text)
    if doc is None:
        sys.exit(f"headline.py: error: {a.out}: no {MARK[0]} ... {MARK[1]} block to replace")
    a.out.write_text(doc)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
