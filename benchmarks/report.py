"""Regenerate docs/results.md's tables and figure and the README's headline block from one sweep of the experiments.

    python benchmarks/report.py [--out runs/report] [--seeds 0-2] [--cpus 2]

It runs (or resumes) the sweep, then rewrites from its files the headline blocks of README.md and docs/results.md
and docs/headline.png. The sweep is ``sadp-mf sweep experiments/auv_model_free.yaml experiments/auv_model_based.yaml
--seeds S --out DIR --verify-states 4000 --verify-optimality 200`` (one trial at a time on --cpus, so that its run
times are the code's); an existing DIR is resumed (its finished trials kept). The blocks between
``<!-- gap-table -->`` and ``<!-- /gap-table -->`` are ``headline.py DIR``'s; docs/headline.png is the sweep's
figure (DIR/sweep.png). The rest of docs/results.md (how the gap is measured, the note under the headline) is
written by hand, and docs/experiments.md, the lab notebook of one-off measurements, is not regenerated.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

from gap_table import MARK, replace_block  # beside this file
from headline import block

from sadp_mf.errors import UserError

ROOT = Path(__file__).resolve().parent.parent
EXPERIMENTS = ["experiments/auv_model_free.yaml", "experiments/auv_model_based.yaml"]
DOCS = ["README.md", "docs/results.md"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/report"), help="the sweep directory (resumed if it exists)")
    ap.add_argument("--seeds", default="0-2", help="seeds of each experiment, e.g. 0-2")
    ap.add_argument("--cpus", type=int, default=2, help="CPUs of the local Ray; each trial takes all of them")
    a = ap.parse_args()
    out = a.out if a.out.is_absolute() else ROOT / a.out
    sweep = [sys.executable, "-m", "sadp_mf.cli", "sweep", *EXPERIMENTS, "--seeds", a.seeds, "--out", str(out)]
    sweep += ["--verify-states", "4000", "--verify-optimality", "200", "--cpus", str(a.cpus)]
    sweep += ["--cpus-per-trial", str(a.cpus)] + (["--resume"] if (out / "sweep-plan.json").is_file() else [])
    print("+", " ".join(sweep), flush=True)
    code = subprocess.run(sweep, cwd=ROOT).returncode
    if code != 0:
        sys.exit(f"report.py: error: the sweep ended with exit code {code} (resume: the same command)")
    try:
        text = block([out])
    except UserError as e:
        sys.exit(f"report.py: error: {e}")
    for name in DOCS:
        doc = replace_block((ROOT / name).read_text(), text)
        if doc is None:
            sys.exit(f"report.py: error: {name}: no {MARK[0]} ... {MARK[1]} block to replace")
        (ROOT / name).write_text(doc)
        print(f"wrote {name}")
    shutil.copy(out / "sweep.png", ROOT / "docs" / "headline.png")
    print("wrote docs/headline.png")


if __name__ == "__main__":
    main()
