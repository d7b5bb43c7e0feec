"""A sweep's results: each trial's record, and per setting the mean over seeds of each metric with a 95 %
bootstrap interval.

The interval is the percentile bootstrap of the mean over the setting's finished seeds
(``scipy.stats.bootstrap``, 9999 resamples, a fixed generator: the same trials give the same intervals), the
interval rliable uses for few-run results; BCa's bias and acceleration terms, estimated from a jackknife of 2-10
values, add noise rather than accuracy there. With few seeds any bootstrap interval is too narrow (with 2 seeds the
percentile interval is [min, max]); sweep.md says how many seeds each setting has. A seed that diverged or failed
is listed, not averaged.

Writes DIR/sweep.json (every number), DIR/sweep.md (the table) and DIR/sweep.png (the intervals per setting).
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import numpy as np
from scipy.stats import bootstrap

from sadp_mf.atomic import atomic_write
from sadp_mf.sweep_plan import Plan, Trial

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

CONFIDENCE = 0.95
RESAMPLES = 9999
FORMAT = "sadp-mf-sweep-1"
OUTPUTS = ("sweep.json", "sweep.md", "sweep.png")
RECORD_FILE = "trial.json"
RECORD_FORMAT = "sadp-mf-trial-1"


@dataclass(frozen=True)
class Metric:
    """One number of a trial (its summary's key) and how it is shown."""

    key: str
    label: str
    percent: bool = False
    """A fraction shown in % (gaps)."""
    digits: int = 3


METRICS = (
    Metric("cost_x0", "cost from x0"),  # the nominal discounted closed-loop cost, eq. (2), over eval_steps
    Metric("gap_x0", "gap from x0", percent=True),  # cost_x0 / J*(x0) - 1
    Metric("gap_states_mean", "gap over states, mean", percent=True),  # verify --optimality N
    Metric("gap_states_p90", "gap over states, p90", percent=True),
    Metric("failing_states", "failing states", digits=1),  # verify --states N: runs leaving the box
    Metric("sadp_gap_states_mean", "SADP's own gap over states, mean", percent=True),  # policy_sadp, the same states
    Metric("sadp_failing_states", "SADP's own failing states", digits=1),  # policy_sadp, verify --states min(N, 1000)
    Metric("seconds_per_pi_iteration", "s per PI iteration"),  # median over the run's PI iterations
    Metric("run_seconds", "run s", digits=1),  # collection (none when shared) to evaluation, this process
)
METRIC_KEYS = tuple(m.key for m in METRICS)
DETERMINISTIC = (
    "cost_x0", "gap_x0", "gap_states_mean", "gap_states_p90", "failing_states", "sadp_gap_states_mean",
    "sadp_failing_states",
)  # fmt: skip
"""The metrics a seed fixes (the timings are not): a resumed sweep's must equal an uninterrupted one's."""


def record(
    trial_id: str,
    seed: int,
    status: str,
    reason: str | None,
    *,
    resumed: bool = False,
    seconds: float = 0.0,
    summary: dict | None = None,
) -> dict:
    """A trial's record (DIR/trials/<id>/trial.json): status finished, diverged, failed or killed, the reason
    (None when finished), whether its run was resumed, its wall seconds and its summary ({metric key: value})."""
    return {
        "format": RECORD_FORMAT,
        "id": trial_id,
        "seed": seed,
        "status": status,
        "reason": reason,
        "resumed": resumed,
        "seconds": seconds,
        "summary": summary or {},
    }


def interval(values: Sequence[float], *, confidence: float = CONFIDENCE, resamples: int = RESAMPLES) -> dict:
    """The mean of ``values`` (one per seed) and its percentile-bootstrap interval.

    Returns:
        {"n", "mean", "low", "high", "method"}: n values; low/high None for fewer than 2 values, both the mean when
        all values are equal (no spread to resample).
    """
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    n = int(v.size)
    if n == 0:
        return {"n": 0, "mean": None, "low": None, "high": None, "method": None}
    mean = float(v.mean())
    if n == 1:
        return {"n": 1, "mean": mean, "low": None, "high": None, "method": "one seed: no interval"}
    if np.all(v == v[0]):
        return {"n": n, "mean": mean, "low": mean, "high": mean, "method": "all seeds equal"}
    with warnings.catch_warnings():  # scipy warns that few distinct values make a coarse bootstrap distribution
        warnings.simplefilter("ignore")
        res = bootstrap(
            (v,),
            np.mean,
            confidence_level=confidence,
            n_resamples=resamples,
            method="percentile",
            rng=np.random.default_rng(0),
        )
    low, high = (float(x) for x in res.confidence_interval)
    return {"n": n, "mean": mean, "low": low, "high": high, "method": "percentile bootstrap"}


def aggregate(plan: dict, records: dict[str, dict | None]) -> dict:
    """sweep.json's content from the plan (``Plan.to_json()``) and the trials' records ({trial id: record or
    None for a trial not run yet})."""
    p = Plan.from_json(plan, "sweep-plan.json")
    counts = {"trials": 0, "finished": 0, "diverged": 0, "failed": 0, "killed": 0, "not run": 0}
    settings = []
    for setting in p.settings:
        done, problems = [], []
        for seed in p.seeds:
            trial = Trial(setting, seed)
            rec = records.get(trial.id)
            status = rec["status"] if rec else "not run"
            counts["trials"] += 1
            counts[status] = counts.get(status, 0) + 1
            if status == "finished":
                done.append(rec)
            else:
                reason = (rec or {}).get("reason")
                problems.append({"trial": trial.id, "seed": seed, "status": status, "reason": reason})
        settings.append(
            {
                "setting": setting.label,
                "config": setting.name,
                "point": setting.point,
                "seeds": [r["seed"] for r in done],
                "metrics": {
                    m.key: {**interval([r["summary"].get(m.key) for r in done]), "values": _values(done, m.key)}
                    for m in METRICS
                },
                "not_finished": problems,
            }
        )
    return {
        "format": FORMAT,
        "confidence": CONFIDENCE,
        "interval": f"percentile bootstrap of the mean over seeds (scipy.stats.bootstrap, {RESAMPLES} resamples)",
        "verify": {"states": p.verify_states, "optimality": p.verify_optimality},
        "counts": counts,
        "settings": settings,
    }


def _values(records: list[dict], key: str) -> list[list]:
    """[[seed, value], ...] of the finished seeds (value None where the trial could not measure it)."""
    return [[r["seed"], r["summary"].get(key)] for r in records]


def _cell(stat: dict, m: Metric) -> str:
    if stat["mean"] is None:
        return "-"
    scale, unit, sign = (100.0, " %", "+") if m.percent else (1.0, "", "")
    fmt = f"{{:{sign}.{1 if m.percent else m.digits}f}}"
    text = fmt.format(scale * stat["mean"]) + unit
    if stat["low"] is not None:
        text += f" [{fmt.format(scale * stat['low'])}, {fmt.format(scale * stat['high'])}]"
    return text


def markdown(result: dict) -> str:
    """sweep.md: one row per setting, each cell ``mean [low, high]``; then the trials that did not finish."""
    c, v = result["counts"], result["verify"]
    labels = {
        "gap_states_mean": f"gap over {v['optimality']} states, mean",
        "failing_states": f"failing of {v['states']}",
    }
    head = ["setting", "seeds", *(labels.get(m.key, m.label) for m in METRICS)]
    lines = [
        "# Sweep",
        "",
        f"{c['trials']} trials: {c['finished']} finished, {c['diverged']} diverged, {c['failed']} failed, "
        f"{c['killed']} killed, {c['not run']} not run.",
        "",
        f"Each cell: the mean over the finished seeds [its {100 * result['confidence']:.0f} % interval, the "
        f"{result['interval']}]. "
        "Cost and gap from x0: the nominal closed loop from x0 on the MuJoCo plant against x0's constrained "
        f"optimum; gap over states: `verify --optimality {v['optimality']}`; failing: `verify --states "
        f"{v['states']}` (uniform +-0.05); the timings are of trials that shared the machine with each other.",
        "",
        "| " + " | ".join(head) + " |",
        "| " + " | ".join("---" for _ in head) + " |",
    ]
    for s in result["settings"]:
        n = s["metrics"]["cost_x0"]["n"]
        cells = [s["setting"], f"{n} of {n + len(s['not_finished'])}"]
        cells += [_cell(s["metrics"][m.key], m) for m in METRICS]
        lines.append("| " + " | ".join(cells) + " |")
    problems = [p for s in result["settings"] for p in s["not_finished"]]
    if problems:
        lines += ["", "## Trials that did not finish", "", "| trial | status | reason |", "| --- | --- | --- |"]
        for p in problems:
            reason = (p["reason"] or "-").replace("|", "/").replace("\n", " ")
            lines.append(f"| {p['trial']} | {p['status']} | {reason} |")
    return "\n".join(lines) + "\n"


def figure(result: dict, path: Path) -> None:
    """sweep.png: one panel per metric, per setting the mean with its interval and each seed's value."""
    settings = result["settings"]
    cols = 4
    rows = math.ceil(len(METRICS) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 0.9 + 3.2 * rows), squeeze=False)
    x = np.arange(len(settings))
    for ax, m in zip(axes.flat, METRICS, strict=False):
        scale = 100.0 if m.percent else 1.0
        for i, s in enumerate(settings):
            stat = s["metrics"][m.key]
            seeds = [v for _, v in stat["values"] if v is not None]
            ax.plot(np.full(len(seeds), i - 0.15), scale * np.asarray(seeds, dtype=float), ".", color="0.5", ms=5)
            if stat["mean"] is None:  # no finished seed measured it (diverged, failed, or not measured)
                ax.text(i, 0.5, "none", transform=ax.get_xaxis_transform(), ha="center", color="0.4", fontsize=8)
                continue
            err = None
            if stat["low"] is not None:
                err = [[scale * (stat["mean"] - stat["low"])], [scale * (stat["high"] - stat["mean"])]]
            ax.errorbar([i], [scale * stat["mean"]], yerr=err, fmt="o", color="C0", capsize=4)
        ax.set_title(m.label + (" [%]" if m.percent else ""), fontsize=10)
        ax.set_xticks(x, [s["setting"] for s in settings], rotation=30, ha="right", fontsize=8)
        ax.set_xlim(-0.5, len(settings) - 0.5)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(METRICS) :]:
        ax.axis("off")
    v = result["verify"]
    fig.suptitle(
        f"mean over seeds and its {100 * result['confidence']:.0f} % bootstrap interval (grey: each seed); "
        f"gap over {v['optimality']} states, failing of {v['states']} disturbed runs"
    )
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110))
    plt.close(fig)


def write_report(result: dict, directory: Path) -> list[Path]:
    """Write sweep.json, sweep.md and sweep.png into ``directory``; returns their paths."""
    directory = Path(directory)
    text = json.dumps(result, indent=1, allow_nan=False)
    atomic_write(directory / OUTPUTS[0], lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
    md = markdown(result)
    atomic_write(directory / OUTPUTS[1], lambda tmp: Path(tmp).write_text(md, encoding="utf-8"))
    figure(result, directory / OUTPUTS[2])
    return [directory / name for name in OUTPUTS]
