"""``sadp-mf compare``: SADP (model-based, model-free), the ADHDP baseline and MPC side by side.

For each experiment YAML the trained controllers (SADP, ADHDP = ``pim.method: gradient``) are run with
:func:`sadp_mf.run.run_experiment` into ``DIR/<name>``, or a finished run directory of the same ``name`` is reused
(``--reuse``). The MPC baseline (:func:`is_mpc`) is not trained: :class:`~sadp_mf.baselines.mpc.MPCController`
(``mpc.solver``: IPOPT, or the real-time iteration, experiments/auv_mpc_rti.yaml) runs in closed loop on the
MuJoCo plant from x0 for ``eval_steps`` steps with no disturbance.

Per controller (one row) the closed-loop figures are, with T = eval_steps and the utility U of eq. (3),

    J_T = sum_{t<T} U(x_t, u_t, w_t),     J_T^gamma = sum_{t<T} gamma^t U(x_t, u_t, w_t)     (C1)

(J_T^gamma is the cost-to-go eq. (2) truncated at T), the violating steps (``sadp_mf.evaluate.violations``), max
|psi|, the plant budget (transitions and seconds in the plant, metrics.json's ``plant_budget``), the training time
and the per-step latency of computing the control at batch 1. The gap of a row to the
reference constrained optimum J* (:func:`sadp_mf.baselines.mpc.reference_optimum`) is

    gap = 100 (J_T^gamma - J*) / J*   [%]                                                 (C2)

Files written in DIR: ``compare.json`` (``{"rows": [...]}``, keys :data:`ROW_KEYS`), ``compare.md``,
``robustness.json`` / ``robustness.md`` (violations in seeded closed loops under random disturbances),
``latency.npz`` (the latency samples in microseconds, one array per row), ``manifest.json`` (where each row's
results live, the reference optimum), the training runs ``DIR/<name>/`` that were not reused, and the figures of
:mod:`sadp_mf.figures` (fig3.png ... fig7.png, table2.md).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from sadp_mf.config import Config, DisturbanceSpec, config_digest, load_config
from sadp_mf.data.disturbance import disturbance_samples
from sadp_mf.errors import UserError
from sadp_mf.policy import load_policy, read_metrics
from sadp_mf.verify import load_run_config

if TYPE_CHECKING:  # heavy imports (MuJoCo, CasADi) only where used
    from sadp_mf.baselines.mpc import MPCController

ROW_KEYS = (
    "config",
    "mode",
    "closed_loop_cost",
    "closed_loop_discounted",
    "violations",
    "max_abs_psi",
    "gap_over_states",
    "plant_transitions",
    "plant_seconds",
    "train_seconds",
    "seconds_per_pi_iteration",
    "latency_us_median",
    "latency_us_p99",
)
LATENCY_STEPS = 300  # closed-loop steps over which a trained policy's latency is sampled
ROBUST_RUNS = 20  # closed loops per disturbance in the robustness table
ROBUST_UNIFORM = 0.05  # uniform +-A
ROBUST_GAUSS_VAR = 0.001  # N(0, var), variance
Kind = Literal["sadp", "adhdp", "mpc"]


@dataclass(frozen=True)
class Entry:
    """One row of the comparison.

    Attributes:
        name: the config's ``name``.
        source: the experiment YAML.
        cfg: its config (for a reused run: the run directory's own config.yaml).
        kind: sadp (trust-region PIM), adhdp (``pim.method: gradient``) or mpc.
        run_dir: the run directory of a trained controller (None for MPC).
        reused: True if run_dir was given with ``--reuse``.
        config_matches: False if a reused run's config differs from the YAML (digest of the resolved configs).
    """

    name: str
    source: Path
    cfg: Config
    kind: Kind
    run_dir: Path | None
    reused: bool = False
    config_matches: bool = True


def is_mpc(cfg: Config, source: Path) -> bool:
    """The rule for the MPC baseline: ``name`` or the YAML file's stem contains "mpc" (experiments/auv_mpc.yaml)."""
    return "mpc" in cfg.name.lower() or "mpc" in source.stem.lower()


def kind_of(cfg: Config, source: Path) -> Kind:
    """mpc by :func:`is_mpc`, adhdp for ``pim.method == 'gradient'``, sadp otherwise."""
    if is_mpc(cfg, source):
        return "mpc"
    return "adhdp" if cfg.pim.method == "gradient" else "sadp"


def _load_reused(directory: Path) -> tuple[Config, dict]:
    """Config and metrics of a --reuse directory; UserError if it is not a finished run."""
    if not directory.is_dir():
        raise UserError(f"--reuse {directory}: run directory not found")
    cfg = load_run_config(directory)
    try:
        metrics = read_metrics(directory)
    except ValueError as e:  # malformed JSON
        raise UserError(f"--reuse {directory}: unreadable metrics.json ({e})") from None
    need = ("closed_loop_cost", "closed_loop_discounted", "violations", "max_abs_psi")
    missing = [k for k in need if not isinstance(metrics, dict) or k not in metrics]
    if missing:
        raise UserError(f"--reuse {directory}: metrics.json lacks {', '.join(missing)}")
    load_policy(directory)  # UserError if policy.safetensors is missing or corrupt
    return cfg, metrics


def plan(configs: Sequence[Path], out: Path, reuse: Sequence[Path] = (), *, force: bool = False) -> list[Entry]:
    """Check every input before any work and decide, per config, run / reuse / MPC.

    Raises:
        UserError: no config, a missing or invalid config, two configs of the same name, a --reuse directory that
            is not a finished run or matches no config (or the MPC config, or another --reuse of the same name),
            an output that is a file or a non-empty directory without ``force``.
    """
    if not configs:
        raise UserError("compare: give at least one experiment YAML")
    loaded: list[tuple[Path, Config]] = []
    for path in configs:
        path = Path(path)
        loaded.append((path, load_config(path)))
    names = [c.name for _, c in loaded]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise UserError(f"compare: two configs have the same name {dup[0]!r}; names label the rows")
    reused: dict[str, tuple[Path, Config]] = {}
    for directory in reuse:
        directory = Path(directory)
        rcfg, _ = _load_reused(directory)
        if rcfg.name not in names:
            raise UserError(f"--reuse {directory}: its config name {rcfg.name!r} matches none of {', '.join(names)}")
        if rcfg.name in reused:
            raise UserError(f"--reuse {directory}: a second run directory for {rcfg.name!r}")
        path, cfg = loaded[names.index(rcfg.name)]
        if is_mpc(cfg, path):
            raise UserError(f"--reuse {directory}: {rcfg.name!r} is the MPC baseline, which is not trained")
        reused[rcfg.name] = (directory, rcfg)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise UserError(f"--out {out}: directory exists and is not empty; pass --force to overwrite it")
    entries = []
    for path, cfg in loaded:
        kind = kind_of(cfg, path)
        if kind == "mpc":
            entries.append(Entry(cfg.name, path, cfg, kind, None))
        elif cfg.name in reused:
            directory, rcfg = reused[cfg.name]
            same = config_digest(rcfg) == config_digest(cfg)
            entries.append(Entry(cfg.name, path, rcfg, kind_of(rcfg, path), directory, True, same))
        else:
            entries.append(Entry(cfg.name, path, cfg, kind, out / cfg.name))
    return entries


# ----------------------------------------------------------------------------------------------------------------
# closed loops


def sadp_latency(entry: Entry, steps: int = LATENCY_STEPS) -> np.ndarray:
    """Seconds per control computation of the deployed policy (``load_policy``) at batch 1, one per step of a
    ``steps``-step closed loop from x0 with no disturbance; one untimed call before (first-call effects)."""
    from sadp_mf.evaluate import roll  # torch, MuJoCo, CasADi where used: plan() tells a user's mistake in < 1 s

    policy = load_policy(entry.run_dir)
    policy(np.atleast_2d(np.asarray(entry.cfg.problem.x0, dtype=np.float64)))
    return roll(entry.cfg, policy, steps=steps).latency_s


def mpc_controller(cfg: Config) -> MPCController:
    """A fresh MPCController as a closed-loop policy (B = 1: (1, 2) -> (1, 1))."""
    from sadp_mf.baselines.mpc import MPCController  # CasADi and MuJoCo: only for an MPC row

    return MPCController(cfg)


def mpc_evaluation(cfg: Config) -> tuple[dict, np.ndarray]:
    """MPC in closed loop from x0, ``eval_steps`` steps, no disturbance: (metrics, latency in seconds per step).

    One untimed solve from x0 before, then ``reset()`` (the timed loop starts cold, as a deployment would)."""
    from sadp_mf.evaluate import metrics, roll  # torch and MuJoCo: only once plan() has checked the arguments

    mpc = mpc_controller(cfg)
    mpc(np.asarray(cfg.problem.x0, dtype=np.float64))
    mpc.reset()
    traj = roll(cfg, mpc)
    m = metrics(traj, cfg.problem)
    m["infeasible_steps"] = mpc.infeasible_steps
    return m, traj.latency_s


# ----------------------------------------------------------------------------------------------------------------
# rows, robustness, tables


def _row(entry: Entry, m: dict, latency_s: np.ndarray) -> dict:
    """One row of compare.json; ``m`` is metrics.json (trained) or the MPC's evaluate.metrics."""
    us = np.asarray(latency_s) * 1e6
    trained = entry.kind != "mpc"
    mpc = "mpc" if entry.cfg.mpc.solver == "ipopt" else f"mpc/{entry.cfg.mpc.solver}"
    mode = mpc if not trained else m.get("mode", entry.cfg.mode)
    if entry.kind == "adhdp":
        mode = f"adhdp/{mode}"
    return {
        "config": entry.name,
        "mode": mode,
        "closed_loop_cost": float(m["closed_loop_cost"]),
        "closed_loop_discounted": float(m["closed_loop_discounted"]),
        "violations": int(m["violations"]),
        "max_abs_psi": float(m["max_abs_psi"]),
        # the mean gap to each state's optimum over the run's eval_gap_states kernel states (sadp_mf.optimality)
        "gap_over_states": (m.get("optimality") or {}).get("gap_mean") if trained else None,
        # the plant budget (metrics.json's plant_budget): D_M and the learner's own episodes, evaluation excluded;
        # MPC takes none (its model is eq. (67)); None for a run of a version that did not count it
        "plant_transitions": (m.get("plant_budget") or {}).get("transitions") if trained else 0,
        "plant_seconds": (m.get("plant_budget") or {}).get("seconds") if trained else 0.0,
        "train_seconds": float(m["train_seconds"]) if trained and m.get("train_seconds") is not None else None,
        "seconds_per_pi_iteration": (
            float(m["seconds_per_pi_iteration"]) if trained and m.get("seconds_per_pi_iteration") is not None else None
        ),
        "latency_us_median": float(np.median(us)),
        "latency_us_p99": float(np.percentile(us, 99)),
    }


def gap_percent(cost: float, optimum: float) -> float:
    """eq. (C2): 100 (J_T^gamma - J*) / J*."""
    return 100.0 * (cost - optimum) / optimum


def _reference_key(cfg: Config) -> str:
    return json.dumps({"problem": cfg.problem.model_dump(mode="json"), "plant": cfg.plant.model_dump(mode="json")})


def reference_optima(entries: Sequence[Entry]) -> dict[str, dict]:
    """The reference optimum (discounted cost, IPOPT status) per row, computed once per distinct problem."""
    from sadp_mf.baselines.mpc import reference_optimum  # CasADi: only once plan() has checked the arguments

    cache: dict[str, dict] = {}
    out = {}
    for e in entries:
        key = _reference_key(e.cfg)
        if key not in cache:
            ref = reference_optimum(e.cfg)
            cache[key] = {
                "discounted_cost": ref["discounted_cost"],
                "status": ref["status"],
                "max_abs_psi": ref["max_abs_psi"],
            }
        out[e.name] = cache[key]
    return out


def robustness(entries: Sequence[Entry], runs: int = ROBUST_RUNS, seed: int = 0) -> list[dict]:
    """Violations of each controller in ``runs`` closed loops from x0 under uniform +-0.05 and under Gaussian
    N(0, 0.001) disturbances, ``eval_steps`` steps each. The samples are drawn once per disturbance (seeded) and
    replayed for every controller. Per disturbance: ``runs_violating`` (runs with any violating step),
    ``violating_steps`` (summed), ``max_abs_psi`` (over all runs and steps)."""
    from sadp_mf.evaluate import roll, violations  # torch and MuJoCo: only once plan() has checked the arguments

    specs = {
        "uniform": DisturbanceSpec(kind="uniform", amplitude=ROBUST_UNIFORM),
        "gauss": DisturbanceSpec(kind="gauss", variance=ROBUST_GAUSS_VAR),
    }
    steps_max = max(e.cfg.eval_steps for e in entries)
    samples = {k: disturbance_samples(s, runs, steps_max, seed) for k, s in specs.items()}
    table = []
    for e in entries:
        row: dict = {"config": e.name, "kind": e.kind, "runs": runs, "steps": e.cfg.eval_steps}
        for k, W in samples.items():
            if e.kind == "mpc":
                per_run = []
                for j in range(runs):  # MPC is batch 1: one closed loop (and one warm start) per run
                    per_run.append(roll(e.cfg, mpc_controller(e.cfg), W[j : j + 1]))
                bad = np.concatenate([violations(t, e.cfg.problem) for t in per_run])
                psi = max(float(np.abs(t.states[..., 0]).max()) for t in per_run)
            else:
                traj = roll(e.cfg, load_policy(e.run_dir), W)
                bad = violations(traj, e.cfg.problem)
                psi = float(np.abs(traj.states[..., 0]).max())
            row[k] = {"runs_violating": int((bad > 0).sum()), "violating_steps": int(bad.sum()), "max_abs_psi": psi}
        table.append(row)
    return table


def _fmt(v: object) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def markdown_table(rows: Sequence[dict], keys: Sequence[str]) -> str:
    """A markdown table of ``rows`` with the columns ``keys``."""
    lines = ["| " + " | ".join(keys) + " |", "| " + " | ".join("---" for _ in keys) + " |"]
    lines += ["| " + " | ".join(_fmt(r[k]) for k in keys) + " |" for r in rows]
    return "\n".join(lines)


def compare_markdown(rows: Sequence[dict], entries: Sequence[Entry], refs: dict[str, dict]) -> str:
    """compare.md: the table of compare.json, the reference optimum and each row's gap (eq. C2)."""
    parts = [
        "# Comparison: closed loop from x0 on the MuJoCo plant, no disturbance",
        "",
        "closed_loop_cost = sum_t U_t and closed_loop_discounted = sum_t gamma^t U_t over eval_steps steps "
        "(eq. C1, utility eq. 3); violations = violating steps; gap_over_states = the mean of J_pi(x) / J*(x) - 1 "
        "over the run's eval_gap_states initial states in the robust viability kernel, each against its own "
        "optimum (sadp_mf.optimality; `sadp-mf verify DIR --optimality N` for more); plant_transitions, "
        "plant_seconds = the plant data the run used (D_M and its own on-policy episodes, evaluation excluded) and "
        "the wall time spent in the plant producing it; latency = computing the control at batch 1 per closed-loop "
        "step (us); '-' = not applicable (MPC is not trained).",
        "",
        markdown_table(rows, ROW_KEYS),
        "",
    ]
    by_ref: dict[str, list[dict]] = {}
    for r in rows:
        by_ref.setdefault(json.dumps(refs[r["config"]], sort_keys=True), []).append(r)
    for key, group in by_ref.items():
        ref = json.loads(key)
        gaps = ", ".join(
            f"{r['config']} {gap_percent(r['closed_loop_discounted'], ref['discounted_cost']):+.1f} %" for r in group
        )
        parts.append(
            f"Reference optimum (sadp_mf.baselines.mpc.reference_optimum: constrained open-loop optimum from x0, "
            f"200 steps, RK4 of eq. 66, IPOPT {ref['status']}): discounted_cost = {ref['discounted_cost']:.4f}; "
            f"gap (eq. C2): {gaps}. A negative gap is possible only by leaving the box, or over fewer steps "
            "than the optimum's horizon."
        )
    notes = [e for e in entries if e.reused and not e.config_matches]
    for e in notes:
        parts.append(f"Note: {e.name} reuses {e.run_dir}, whose config.yaml differs from {e.source}.")

    def source(e: Entry) -> str:
        if e.kind == "mpc":
            return "MPC, evaluated here"
        return f"{'reused' if e.reused else 'trained in'} {e.run_dir}"

    sources = ", ".join(f"{e.name}: {source(e)}" for e in entries)
    parts += ["", f"Sources: {sources}.", ""]
    return "\n".join(parts)


def robustness_markdown(table: Sequence[dict]) -> str:
    """robustness.md from :func:`robustness`."""
    runs = table[0]["runs"] if table else ROBUST_RUNS
    labels = (("uniform", f"uniform +-{ROBUST_UNIFORM:g}"), ("gauss", f"N(0, {ROBUST_GAUSS_VAR:g})"))
    keys = ["controller", "steps"]
    for _, label in labels:
        keys += [f"{label}: runs violating / {runs}", f"{label}: violating steps", f"{label}: max abs psi [rad]"]
    rows = []
    for r in table:
        row = {"controller": f"{r['config']} ({r['kind']})", "steps": r["steps"]}
        for k, label in labels:
            row[f"{label}: runs violating / {runs}"] = r[k]["runs_violating"]
            row[f"{label}: violating steps"] = r[k]["violating_steps"]
            row[f"{label}: max abs psi [rad]"] = r[k]["max_abs_psi"]
        rows.append(row)
    return "\n".join(
        [
            "# Disturbance robustness: closed loops from x0 on the MuJoCo plant",
            "",
            f"{runs} runs per controller and disturbance, eval_steps steps each; the disturbance samples are drawn "
            f"once (seeded: numpy default_rng([seed, 0]) uniform, default_rng([seed, 1]) Gaussian, variance "
            f"{ROBUST_GAUSS_VAR:g}, sd {math.sqrt(ROBUST_GAUSS_VAR):.4f}, unclipped) and replayed for every "
            "controller. A run violates if any state leaves the box |psi|, |r| <= 0.348 (or an input its bound).",
            "",
            markdown_table(rows, keys),
            "",
        ]
    )


# ----------------------------------------------------------------------------------------------------------------
# the command


def run_compare(
    configs: Sequence[Path],
    out: Path,
    *,
    reuse: Sequence[Path] = (),
    force: bool = False,
    progress: bool = False,
    latency_steps: int = LATENCY_STEPS,
    robust_runs: int = ROBUST_RUNS,
    seed: int = 0,
    figures: bool = True,
) -> dict:
    """The whole comparison (see the module docstring); returns compare.json's content.

    Args:
        configs: experiment YAMLs, one row each.
        out: the output directory DIR.
        reuse: finished run directories to reuse for the configs of the same ``name``.
        force: write into a non-empty DIR (files of the same names are overwritten; nothing else is deleted).
        progress: progress bars of the training runs.
        latency_steps: closed-loop steps sampling a trained policy's latency.
        robust_runs: closed loops per disturbance of the robustness table.
        seed: seed of the robustness and figure disturbances.
        figures: also write the figures and table2.md (:func:`sadp_mf.figures.make_figures`).

    Raises:
        UserError: see :func:`plan`.
    """
    out = Path(out)
    entries = plan(configs, out, reuse, force=force)
    out.mkdir(parents=True, exist_ok=True)
    rows, latency = [], {}
    for e in entries:
        if e.kind == "mpc":
            m, lat = mpc_evaluation(e.cfg)
        else:
            if e.reused:
                m = read_metrics(e.run_dir)
            else:
                from sadp_mf.run import run_experiment  # torch, MuJoCo, CasADi: only to train a row

                m = run_experiment(e.cfg, e.run_dir, force=True, progress=progress)
            lat = sadp_latency(e, latency_steps)
        rows.append(_row(e, m, lat))
        latency[e.name] = np.asarray(lat) * 1e6
    refs = reference_optima(entries)
    result = {"rows": rows}
    (out / "compare.json").write_text(json.dumps(result, indent=2))
    (out / "compare.md").write_text(compare_markdown(rows, entries, refs))
    np.savez(out / "latency.npz", **latency)
    manifest = {
        "rows": {
            e.name: {
                "kind": e.kind,
                "config_file": str(e.source.resolve()),
                "run_dir": None if e.run_dir is None else str(e.run_dir.resolve()),
                "reused": e.reused,
                "config_matches": e.config_matches,
            }
            for e in entries
        },
        "reference_optimum": refs,
        "latency_file": "latency.npz",
        "latency_units": "us",
        "seed": seed,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    table = robustness(entries, robust_runs, seed)
    (out / "robustness.json").write_text(json.dumps(table, indent=2))
    (out / "robustness.md").write_text(robustness_markdown(table))
    if figures:
        from sadp_mf.figures import make_figures  # matplotlib and torch: only with figures

        make_figures(out)
    return result
