"""The optimality gap of a policy over initial states: J_pi(x) / J*(x) - 1 where a user starts the plant.

A controller is a law for every state, so it is judged over N initial states drawn uniformly in the robust
viability kernel of the box for |w| <= problem.omega_max (``sadp_mf.viability``): the states from which the task
is feasible at all. For each state x:

  * J_pi(x) = sum_{t<T} gamma^t U(x_t, pi(x_t), 0): the policy's closed loop on the MuJoCo plant, no disturbance
    (eq. (2) with eq. (3));
  * J*(x): the constrained open-loop optimum over the same T steps on the plant's ODE (``ReferenceNLP``, eq. (66)
    with the MJCF's constants, the state box hard), independent of anything learned. Every policy that keeps the
    box costs at least J*(x) (up to the NLP's local optimality and the integrator's difference, a few 1e-4).

The references are cached on disk per state (``cache_dir()``, one file per problem, plant and horizon digest), so
a second call, or another run of the same problem, is instant. The report adds the policy's gain at the origin,
K = -d pi / dx (u = -K x, to compare with the discounted LQR), and its odd-symmetry error: the plant is odd,
f(-x, -u) = -f(x, u), so its optimal law is too, pi(-x) = -pi(x).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sadp_mf.atomic import atomic_write
from sadp_mf.baselines.mpc import ReferenceNLP
from sadp_mf.config import Config, DisturbanceSpec
from sadp_mf.data.disturbance import make_process
from sadp_mf.evaluate import PolicyFn, closed_loop, violations
from sadp_mf.plants.auv import _ASSET, _xml_digest, make_plant
from sadp_mf.viability import viable_kernel

_FORMAT = "sadp-mf-optimum-1"
_DRAW = 4096  # states drawn per chunk of a fixed sequence, so that a smaller N is a prefix of a larger one
WORST = 10  # states with the largest gaps listed in the report


def cache_dir() -> Path:
    """Where references are kept: $SADP_MF_CACHE, else $XDG_CACHE_HOME/sadp-mf, else ~/.cache/sadp-mf."""
    if os.environ.get("SADP_MF_CACHE"):
        return Path(os.environ["SADP_MF_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "sadp-mf"


def reference_key(cfg: Config, horizon: int) -> str:
    """SHA-256 of what J*(x) depends on: the problem, the plant (MJCF bytes and overrides), T, the NLP's method."""
    xml = Path(cfg.plant.xml) if cfg.plant.xml is not None else _ASSET
    payload = {
        "format": _FORMAT,
        "plant": _xml_digest(xml, cfg.plant.overrides),
        "problem": cfg.problem.model_dump(mode="json", exclude={"x0"}),
        "horizon": int(horizon),
        "nlp": {"substeps": 8, "tol": 1e-10, "max_iter": 1000},  # ReferenceNLP's defaults, as reference_costs uses
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def _load(path: Path, key: str) -> dict[bytes, tuple[float, bool]]:
    try:
        with np.load(path, allow_pickle=False) as f:
            if str(f["key"]) != key:
                return {}
            return {s.tobytes(): (float(c), bool(k)) for s, c, k in zip(f["states"], f["costs"], f["ok"], strict=True)}
    except Exception:  # a missing, empty, truncated or foreign file is no cache: recompute
        return {}


def _save(path: Path, key: str, table: dict[bytes, tuple[float, bool]]) -> None:
    """Write atomically; an unwritable cache directory is skipped (the references are recomputed next time)."""
    states = np.array([np.frombuffer(b, dtype=np.float64) for b in table]).reshape(-1, 2)
    costs = np.array([c for c, _ in table.values()])
    ok = np.array([k for _, k in table.values()])

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:  # a file object: np.savez would append .npz to a name
            np.savez(f, key=np.array(key), states=states, costs=costs, ok=ok)

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, write)
    except OSError:
        pass


def reference_costs(
    cfg: Config, states: np.ndarray, horizon: int, *, cache: bool = True, progress: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """J*(x) over ``horizon`` steps from each state (N, 2), and whether IPOPT solved it: (N,), (N,) bool."""
    states = np.ascontiguousarray(states, dtype=np.float64)
    key = reference_key(cfg, horizon)
    path = cache_dir() / f"optimum-{key[:16]}.npz"
    table = _load(path, key) if cache else {}
    todo = [i for i, s in enumerate(states) if s.tobytes() not in table]
    if todo:
        nlp = ReferenceNLP(cfg, horizon)
        for i in tqdm(todo, desc="reference optima", unit="state", disable=not progress):
            sol = nlp.solve(states[i])
            table[states[i].tobytes()] = (sol["discounted_cost"], sol["success"])
        if cache:
            _save(path, key, table)
    out = [table[s.tobytes()] for s in states]
    return np.array([c for c, _ in out]), np.array([k for _, k in out])


def draw_states(cfg: Config, n: int, seed: int = 0, *, cache_in: Path | None = None, threads: int = 2):
    """n initial states uniform in the robust viability kernel for |w| <= problem.omega_max; the first n of one
    fixed sequence (drawn in chunks of 4096), so a smaller n is a prefix of a larger one. Returns the states
    (n, 2) and the kernel."""
    kernel = viable_kernel(cfg, cfg.problem.omega_max, cache_dir=cache_in, threads=threads)
    rng = np.random.default_rng(seed)
    chunks = [kernel.sample(_DRAW, rng) for _ in range(max(1, math.ceil(n / _DRAW)))]
    return np.concatenate(chunks)[:n], kernel


def origin_gain(policy: PolicyFn, eps: float = 1e-4) -> list[float]:
    """K = -d pi / dx at x = 0 by central differences (u = -K x near the origin). (n,) for a scalar input."""
    e = eps * np.eye(2)
    du = np.asarray(policy(e), dtype=np.float64) - np.asarray(policy(-e), dtype=np.float64)  # (2, 1)
    return (-du[:, 0] / (2 * eps)).tolist()


def odd_error(policy: PolicyFn, states: np.ndarray) -> float:
    """mean |pi(x) + pi(-x)| / mean |pi(x)| over the states: 0 for an odd law."""
    u, v = np.asarray(policy(states)), np.asarray(policy(-states))
    return float(np.abs(u + v).mean() / max(np.abs(u).mean(), 1e-12))


def optimality_report(
    cfg: Config,
    policy: PolicyFn,
    n: int,
    *,
    steps: int | None = None,
    seed: int = 0,
    plant=None,
    cache: bool = True,
    kernel_cache: Path | None = None,
    progress: bool = False,
) -> dict:
    """The gap J_pi(x) / J*(x) - 1 over n kernel states (module docstring). Returns a dict: ``states``,
    ``steps``, ``gap_mean`` / ``gap_median`` / ``gap_p90`` / ``gap_max`` / ``gap_min`` (fractions, over the states
    whose reference solved and whose nominal run kept the box; None if there is none), ``violating`` (states
    whose nominal run left the box), ``unsolved`` (references IPOPT did not solve), ``worst`` (the largest gaps:
    state, J_pi, J*), ``gain_at_origin``, ``odd_error``; and, under ``_arrays``, the states (n, 2), gaps (n,) and
    the kernel for a figure (not JSON)."""
    steps = cfg.eval_steps if steps is None else steps
    x0, kernel = draw_states(cfg, n, seed, cache_in=kernel_cache)
    j_star, solved = reference_costs(cfg, x0, steps, cache=cache, progress=progress)
    own = plant is None
    plant = make_plant(cfg, threads=2) if own else plant
    try:
        traj = closed_loop(
            plant,
            policy,
            x0,
            steps,
            problem=cfg.problem,
            disturbance=make_process(DisturbanceSpec(kind="none"), None),
            rng=np.random.default_rng(seed),
        )
    finally:
        if own:
            plant.close()
    j_pi = (traj.U * cfg.problem.gamma ** np.arange(steps)).sum(1)
    # a NaN state never keeps it
    kept = (violations(traj, cfg.problem) == 0) & np.isfinite(traj.states).all(axis=(1, 2))
    gap = j_pi / j_star - 1.0
    use = kept & solved
    g = gap[use]
    order = np.argsort(-np.where(use, gap, -np.inf))[: min(WORST, int(use.sum()))]
    return {
        "states": int(n),
        "steps": int(steps),
        "seed": int(seed),
        "reference": "constrained open-loop optimum on the plant ODE (IPOPT), per state, no disturbance",
        "gap_mean": float(g.mean()) if g.size else None,
        "gap_median": float(np.median(g)) if g.size else None,
        "gap_p90": float(np.quantile(g, 0.9)) if g.size else None,
        "gap_max": float(g.max()) if g.size else None,
        "gap_min": float(g.min()) if g.size else None,
        "violating": int((~kept).sum()),
        "unsolved": int((~solved).sum()),
        "worst": [
            {"x0": x0[i].tolist(), "cost": float(j_pi[i]), "optimum": float(j_star[i]), "gap": float(gap[i])}
            for i in order
        ],
        "gain_at_origin": origin_gain(policy),
        "odd_error": odd_error(policy, x0),
        "_arrays": {"states": x0, "gaps": np.where(use, gap, np.nan), "kernel": kernel},
    }


def plot_gap_map(report: dict, path: str | Path, title: str = "") -> Path:
    """The gap over the (psi, r) plane, the kernel's edge drawn on it; violating or unsolved states as crosses."""
    import matplotlib  # ~1 s to import, for this figure only: run and sweep trials compute reports without it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a = report["_arrays"]
    x, gap, kernel = a["states"], a["gaps"], a["kernel"]
    fig, ax = plt.subplots(figsize=(6.5, 5))
    good = np.isfinite(gap)
    sc = ax.scatter(x[good, 0], x[good, 1], c=100 * gap[good], s=14, cmap="viridis", vmin=0.0)
    ax.scatter(x[~good, 0], x[~good, 1], marker="x", c="r", s=20, label="left the box / no reference")
    fig.colorbar(sc, ax=ax, label="gap J_pi / J* - 1 (%)")
    rows = kernel.r_nodes
    keep = kernel.lower <= kernel.upper
    ax.plot(kernel.lower[keep], rows[keep], "k-", lw=0.8, label="kernel edge")
    ax.plot(kernel.upper[keep], rows[keep], "k-", lw=0.8)
    ax.set_xlabel("psi (rad)")
    ax.set_ylabel("r (rad/s)")
    if not title and report["gap_mean"] is not None:
        title = f"mean {100 * report['gap_mean']:.2f} %, p90 {100 * report['gap_p90']:.2f} %"
    ax.set_title(title or "no state kept the box")
    if (~good).any():
        ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def public(report: dict) -> dict:
    """The report without its arrays (for JSON)."""
    return {k: v for k, v in report.items() if k != "_arrays"}
