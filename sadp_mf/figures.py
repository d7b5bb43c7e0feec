"""The paper's figure set (Figs. 3-7, Table 2) from saved results only: a compare directory (compare.json,
manifest.json, latency.npz; :mod:`sadp_mf.compare`) and the run directories it names.

Closed loops are re-run on the MuJoCo plant from the runs' saved policies (iterates/policy_NNN.safetensors, the
deployed policy); nothing is trained. Files written in the compare directory:

* ``fig3.png``: psi, r and u from x0 of every PI iterate, SADP (the first SADP row) vs ADHDP, bounds drawn.
* ``fig4.png``: the learned disturbance policy along the worst-case run and along the nominal run.
* ``fig5.png``: learned value V(x_t, u(x_t), w(x_t)) vs the actual discounted cost-to-go eq. (2) (SADP rows).
* ``fig6.png``: psi under uniform +-0.05 disturbances, 5 seeded sequences replayed for each controller.
* ``fig7.png``: per-step computation time of the control, SADP policy vs MPC (log scale).
* ``table2.md``: seconds per PI iteration (first 4 iterations and the median) per trained row.
"""

from __future__ import annotations

import csv
import json
import statistics
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import cm  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.colors import Normalize  # noqa: E402

from sadp_mf.config import Config, DisturbanceSpec, PlantConfig, ProblemConfig, load_config  # noqa: E402
from sadp_mf.data.disturbance import disturbance_samples  # noqa: E402
from sadp_mf.errors import UserError  # noqa: E402
from sadp_mf.evaluate import roll, violations  # noqa: E402
from sadp_mf.plants.auv import control_period, load_model  # noqa: E402
from sadp_mf.policy import (  # noqa: E402
    DeployedPolicy,
    load_disturbance,
    load_file_policy,
    load_policy,
    read_metrics,
)
from sadp_mf.verify import load_run_config  # noqa: E402

DPI = 120
BOUND_STYLE = {"color": "tab:red", "ls": "--", "lw": 1.0, "zorder": 1}
LINESTYLES = ("-", "--", "-.", ":")
FIG6_SEEDS = 5
FIG6_AMPLITUDE = 0.05
PAPER_TABLE2 = {  # the paper's Table 2 [s], for context
    "SADP (paper)": [32.69, 33.52, 37.33, 40.92],
    "model-based ADHDP (paper)": [68.46, 70.02, 73.31, 63.78],
}


@dataclass(frozen=True)
class Row:
    """A row of the comparison, as saved: name, kind (sadp, adhdp, mpc), run directory (None for MPC), config."""

    name: str
    kind: str
    run_dir: Path | None
    cfg: Config


def load_rows(out: Path) -> list[Row]:
    """The rows of a compare directory (from manifest.json), with their configs."""
    path = out / "manifest.json"
    if not path.is_file():
        raise UserError(f"{out}: no manifest.json (not a compare directory)")
    manifest = json.loads(path.read_text())
    rows = []
    for name, info in manifest["rows"].items():
        run_dir = None if info["run_dir"] is None else Path(info["run_dir"])
        cfg = load_config(info["config_file"]) if run_dir is None else load_run_config(run_dir)
        rows.append(Row(name, info["kind"], run_dir, cfg))
    return rows


def _dt(plant: PlantConfig) -> float:
    """Control period of the plant [s]."""
    return control_period(load_model(plant.xml, plant.overrides))


def _bounds(problem: ProblemConfig) -> dict[int, float]:
    """State index -> bound of the box constraints (problem.state_constraints)."""
    return {c.index: c.bound for c in problem.state_constraints}


def _hbounds(ax: Axes, bound: float | None, label: str | None = "bound") -> None:
    if bound is None:
        return
    ax.axhline(bound, label=label, **BOUND_STYLE)
    ax.axhline(-bound, **BOUND_STYLE)


def _label(row: Row) -> str:
    what = {"sadp": f"SADP {row.cfg.mode.replace('_', '-')}", "adhdp": "ADHDP", "mpc": "MPC"}[row.kind]
    return f"{what} ({row.name})"


class _Stacked:
    """Policies applied row-wise: row k of the batch by policy k (closed loops of several policies at once)."""

    def __init__(self, policies: list[Callable[[np.ndarray], np.ndarray]]):
        self.policies = policies

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return np.vstack([np.asarray(p(x[k : k + 1])).reshape(1, -1) for k, p in enumerate(self.policies)])


def iterates(run_dir: Path) -> tuple[list[DeployedPolicy], list[int], bool]:
    """The actor of every PI iteration (iterates/policy_NNN.safetensors), their iteration numbers and True; or,
    for a run without iterates/, the final policy alone, [-1] and False."""
    files = sorted((run_dir / "iterates").glob("policy_*.safetensors"))
    if files:
        return [load_file_policy(f) for f in files], [int(f.stem.split("_")[-1]) for f in files], True
    return [load_policy(run_dir)], [-1], False


def _metrics_of(run_dir: Path) -> dict:
    """A run's metrics.json, or {} where it cannot be read."""
    try:
        return read_metrics(run_dir)
    except (UserError, OSError, ValueError):
        return {}


def returned_index(run_dir: Path, its: list[int]) -> int:
    """Index in ``its`` of the iterate the run returned (metrics.json's selected_iteration; the last one for
    runs without it)."""
    selected = _metrics_of(run_dir).get("selected_iteration")
    return its.index(selected) if selected in its else len(its) - 1


def _save(fig, path: Path) -> Path:
    """Lay out, write and close a figure."""
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def fig3(rows: list[Row], out: Path) -> Path | None:
    """Fig. 3: states and input from x0 of every PI iterate, SADP (first SADP row) vs ADHDP (first ADHDP row)."""
    picks = [r for r in rows if r.kind == "sadp"][:1] + [r for r in rows if r.kind == "adhdp"][:1]
    if not picks:
        return None
    fig, axes = plt.subplots(len(picks), 3, figsize=(16, 4.6 * len(picks)), squeeze=False, layout="constrained")
    cmap = plt.get_cmap("viridis")
    for i, row in enumerate(picks):
        pols, its, has = iterates(row.run_dir)
        traj = roll(row.cfg, _Stacked(pols), np.zeros((len(pols), row.cfg.eval_steps, 1)))
        dt = _dt(row.cfg.plant)
        t = np.arange(traj.states.shape[1]) * dt
        box = _bounds(row.cfg.problem)
        norm = Normalize(vmin=0, vmax=max(its[-1], 1))
        ret = returned_index(row.run_dir, its)
        refined = bool(_metrics_of(row.run_dir).get("refine"))
        panels = (
            (traj.states[..., 0], "heading psi [rad]", box.get(0), t),
            (traj.states[..., 1], "yaw rate r [rad/s]", box.get(1), t),
            (traj.inputs[..., 0], "rudder u [rad]", row.cfg.problem.input_bound[0], t[:-1]),
        )
        for j, (y, ylabel, bound, tt) in enumerate(panels):
            ax = axes[i, j]
            for k in range(len(pols)):
                if k != ret:
                    ax.plot(tt, y[k], color=cmap(norm(its[k])), lw=0.8, alpha=0.85)
            final = "final policy" if not has else f"returned policy (iterate i = {its[ret]} of {its[-1]})"
            if refined:  # the run deploys this iterate's refinement (refine.steps > 0), not the iterate itself
                final = f"SADP's returned iterate (i = {its[ret]}), refined after"
            ax.plot(tt, y[ret], color="black", lw=2.4, label=final)
            _hbounds(ax, bound, f"bound +-{bound:g}" if bound is not None else None)
            ax.set_xlabel("time t [s]")
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=9, loc="best")
            lo = min(y.min(), -(bound or 0)) * 1.15
            hi = max(y.max(), bound or 0) * 1.15
            ax.set_ylim(lo, hi)
        final_x = traj.states[ret, 1:]
        n_viol = int(sum(int((np.abs(final_x[:, idx]) > b + 1e-9).sum()) for idx, b in box.items()))
        extreme = float(np.abs(traj.states[ret, :, 0]).max())
        note = (
            f"{len(pols)} PI iterates (0 = initial policy)"
            if has
            else "final policy only: this run has no iterates/ (made before they were saved)"
        )
        axes[i, 0].set_title(
            f"({'ab'[i]}) {_label(row)}: {note}, {row.cfg.eval_steps} steps\nreturned: max |psi| = {extreme:.3f} rad"
            f"{', leaves the box' if n_viol else ', inside the box'}",
            fontsize=10,
            loc="left",
        )
        if has:
            sm = cm.ScalarMappable(norm=norm, cmap=cmap)
            fig.colorbar(sm, ax=axes[i, :].tolist(), label="PI iteration i", fraction=0.02, pad=0.01, aspect=30)
    fig.suptitle(
        "Fig. 3: closed loops from x0 = "
        f"{list(picks[0].cfg.problem.x0)} on the MuJoCo plant, no disturbance, the policy of every saved PI iterate",
        fontsize=12,
    )
    path = out / "fig3.png"
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def fig4(rows: list[Row], out: Path) -> Path | None:
    """Fig. 4: the learned disturbance policy w(x) along the worst-case run and along the nominal run."""
    trained = [r for r in rows if r.kind != "mpc"]
    if not trained:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5), sharey=True)
    for k, row in enumerate(trained):
        tr = np.load(row.run_dir / "trajectories.npz")
        dt = _dt(row.cfg.plant)
        w = tr["worst_disturbances"][:, 0]
        style = {"color": f"C{k}", "ls": LINESTYLES[k % 4], "lw": 2.0, "zorder": 3, "label": _label(row)}
        axes[0].plot(np.arange(len(w)) * dt, w, **style)
        wn = load_disturbance(row.run_dir)(tr["nominal_states"][:-1])[:, 0]
        axes[1].plot(np.arange(len(wn)) * dt, wn, **style)
    om = trained[0].cfg.problem.omega_max
    for ax, title in zip(
        axes,
        (
            "(a) w_t = w(x_t) in closed loop with it (the worst-case run)",
            "(b) w(x_t) evaluated along the nominal run (no disturbance applied)",
        ),
        strict=True,
    ):
        _hbounds(ax, om, f"|w| <= omega_max = {om:g}")
        ax.axhline(0.0, color="grey", lw=0.6)
        ax.set_xlabel("time t [s]")
        ax.set_title(title, fontsize=10, loc="left")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=9)
        ax.set_ylim(-1.3 * om, 1.3 * om)
    axes[0].set_ylabel("disturbance w [-] (moment 4.58 w N m)")
    fig.suptitle("Fig. 4: the learned disturbance policy from x0 on the MuJoCo plant", fontsize=12)
    return _save(fig, out / "fig4.png")


def fig5(rows: list[Row], out: Path) -> Path | None:
    """Fig. 5: learned value vs actual discounted cost-to-go eq. (2) along the worst-case run, SADP rows."""
    picks = [r for r in rows if r.kind == "sadp"] or [r for r in rows if r.kind != "mpc"]
    if not picks:
        return None
    fig, axes = plt.subplots(1, len(picks), figsize=(6.5 * len(picks), 4.5), squeeze=False)
    for ax, row in zip(axes[0], picks, strict=True):
        tr = np.load(row.run_dir / "trajectories.npz")
        actual = tr["worst_actual_cost_to_go"]
        dt = _dt(row.cfg.plant)
        t = np.arange(len(actual)) * dt
        label = f"actual: sum_(t<=k<T) gamma^(k-t) U_k (eq. 2, T = {len(actual)})"
        ax.plot(t, actual, color="tab:red", lw=2.2, label=label)
        if "worst_learned_value" in tr:
            learned = tr["worst_learned_value"][: len(actual)]
            ax.plot(t, learned, color="tab:blue", ls="--", lw=1.8, label="learned: critic V(x_t, u(x_t), w(x_t))")
            err = np.abs(learned - actual)
            ax.text(
                0.97,
                0.72,
                f"at t = 0: learned {learned[0]:.3f}, actual {actual[0]:.3f} "
                f"({100 * (learned[0] / actual[0] - 1):+.1f} %)\nmax |error| = {err.max():.3f}",
                transform=ax.transAxes,
                ha="right",
                va="top",
                fontsize=9,
                bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "0.8"},
            )
        ax.set_xlabel("time t [s]")
        ax.set_ylabel("cost-to-go [-] (utility eq. 3 units)")
        ax.set_title(f"{_label(row)}, worst-case disturbance run", fontsize=10, loc="left")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=9)
    note = "" if picks[0].kind == "sadp" else " (no SADP row: trained rows shown)"
    fig.suptitle(f"Fig. 5: learned vs actual cost-to-go along the closed loop from x0{note}", fontsize=12)
    return _save(fig, out / "fig5.png")


def fig6(rows: list[Row], out: Path, seed: int = 0) -> Path | None:
    """Fig. 6: psi from x0 under uniform +-0.05 disturbances, 5 seeded sequences replayed for every controller."""
    picks = [r for r in rows if r.kind == "sadp"] + [r for r in rows if r.kind == "adhdp"]
    if not picks:
        return None
    steps = max(r.cfg.eval_steps for r in picks)
    W = disturbance_samples(DisturbanceSpec(kind="uniform", amplitude=FIG6_AMPLITUDE), FIG6_SEEDS, steps, seed)
    fig, axes = plt.subplots(1, len(picks), figsize=(max(6 * len(picks), 9), 4.8), squeeze=False, sharey=True)
    for ax, row in zip(axes[0], picks, strict=True):
        traj = roll(row.cfg, load_policy(row.run_dir), W)
        t = np.arange(traj.states.shape[1]) * _dt(row.cfg.plant)
        for k in range(FIG6_SEEDS):
            ax.plot(t, traj.states[k, :, 0], color=f"C{k}", lw=1.2, label=f"sequence {k + 1}")
        bound = _bounds(row.cfg.problem).get(0)
        _hbounds(ax, bound, f"bound +-{bound:g}" if bound is not None else None)
        bad = violations(traj, row.cfg.problem)
        ax.set_title(
            f"{_label(row)}\nruns leaving the box: {int((bad > 0).sum())}/{FIG6_SEEDS}, "
            f"max |psi| = {np.abs(traj.states[..., 0]).max():.3f} rad",
            fontsize=10,
            loc="left",
        )
        ax.set_xlabel("time t [s]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, ncol=2, loc="upper right", bbox_to_anchor=(1.0, 0.9))
    axes[0, 0].set_ylabel("heading psi [rad]")
    fig.suptitle(
        f"Fig. 6: psi from x0 under uniform +-{FIG6_AMPLITUDE:g} disturbances\n({FIG6_SEEDS} seeded sequences, "
        "the same for every controller)",
        fontsize=12,
    )
    return _save(fig, out / "fig6.png")


def fig7(rows: list[Row], out: Path) -> Path | None:
    """Fig. 7: per-step computation time of the control at batch 1 (latency.npz), SADP policy vs MPC."""
    path = out / "latency.npz"
    if not path.is_file():
        return None
    lat = np.load(path)
    sadp = ([r for r in rows if r.kind == "sadp"] + [r for r in rows if r.kind == "adhdp"])[:1]
    mpc = [r for r in rows if r.kind == "mpc"][:1]
    picks = sadp + mpc
    if not picks:
        return None
    fig, ax = plt.subplots(figsize=(10, 4.8))
    colors = {"sadp": "tab:blue", "adhdp": "tab:blue", "mpc": "tab:orange"}
    med = {}
    n_max = max(len(lat[r.name]) for r in picks)
    for row in picks:
        us = lat[row.name]
        med[row.kind] = float(np.median(us))
        what = "SADP policy (numpy, load_policy)" if row.kind != "mpc" else f"MPC (CasADi, {row.cfg.mpc.solver})"
        label = f"{what}: {row.name}"
        ax.plot(np.arange(len(us)), us, ".", ms=3, color=colors[row.kind], alpha=0.6, label=label)
        ax.axhline(med[row.kind], color=colors[row.kind], lw=1.5)
        p99 = float(np.percentile(us, 99))
        ax.text(
            n_max * 1.01,
            med[row.kind],
            f"median {med[row.kind]:.1f} us\np99 {p99:.1f} us",
            va="center",
            fontsize=9,
            color=colors[row.kind],
        )
    ax.set_yscale("log")
    ax.set_xlabel("closed-loop control step (batch 1)")
    ax.set_ylabel("computation time per step [us]")
    ax.set_xlim(0, n_max * 1.18)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=9, loc="center right", markerscale=4)
    if mpc and sadp:
        ratio = med["mpc"] / next(v for k, v in med.items() if k != "mpc")
        title = f"Fig. 7: computation time of the control, MPC / SADP = {ratio:.0f}x (medians; paper: 17.8x)"
    else:
        title = "Fig. 7: computation time of the control" + (" (no MPC row)" if not mpc else " (no SADP row)")
    ax.set_title(title, fontsize=11)
    return _save(fig, out / "fig7.png")


def pi_seconds(run_dir: Path) -> list[float]:
    """The ``seconds`` column of a run's log.csv: wall time per PI iteration."""
    with open(run_dir / "log.csv", newline="") as f:
        return [float(r["seconds"]) for r in csv.DictReader(f)]


def table2(rows: list[Row], out: Path) -> Path | None:
    """Table 2: seconds per PI iteration, first 4 iterations and the median over all, per trained row."""
    trained = [r for r in rows if r.kind != "mpc"]
    if not trained:
        return None
    lines = [
        "# Table 2: time per PI iteration [s]",
        "",
        "From each run's log.csv (`seconds`: wall time of one PI iteration: PEV, PIM and the disturbance update).",
        "",
        "| controller | mode | 1st | 2nd | 3rd | 4th | median (all) | iterations |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    medians = {}
    for row in trained:
        s = pi_seconds(row.run_dir)
        first = [f"{v:.2f}" for v in s[:4]] + ["-"] * (4 - min(4, len(s)))
        med = statistics.median(s) if s else float("nan")
        medians.setdefault(row.cfg.mode if row.kind == "sadp" else row.kind, med)
        kind = "ADHDP" if row.kind == "adhdp" else "SADP"
        lines.append(f"| {kind} {row.name} | {row.cfg.mode} | " + " | ".join(first) + f" | {med:.2f} | {len(s)} |")
    for name, vals in PAPER_TABLE2.items():
        lines.append(f"| {name} | | " + " | ".join(f"{v:.2f}" for v in vals) + " | | |")
    lines.append("")
    if "model_based" in medians and "model_free" in medians:
        lines.append(
            f"Median ratio model-based / model-free: {medians['model_based'] / medians['model_free']:.2f} "
            "(paper: about 2, the model-based iteration being the slower one)."
        )
    lines.append("")
    path = out / "table2.md"
    path.write_text("\n".join(lines))
    return path


def make_figures(out: str | Path, seed: int | None = None) -> list[Path]:
    """All figures and table2.md of a compare directory (those its rows allow); returns the files written."""
    out = Path(out)
    rows = load_rows(out)
    if seed is None:
        seed = int(json.loads((out / "manifest.json").read_text()).get("seed", 0))
    made = [fig3(rows, out), fig4(rows, out), fig5(rows, out), fig6(rows, out, seed), fig7(rows, out)]
    made.append(table2(rows, out))
    return [p for p in made if p is not None]
