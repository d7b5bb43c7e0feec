"""``sadp-mf verify``: a closed-loop Monte-Carlo safety check of a finished run directory.

N initial states are drawn uniformly from the robust viability kernel of the state box (``sadp_mf.viability``:
the states from which some admissible input sequence keeps the box for every disturbance of the tested size), so
every failure is the policy's, not the start state's. All N runs go through ONE batched closed loop on the MuJoCo
plant for T steps under the chosen disturbance; a run fails if any state leaves the box (or any input its bound,
``sadp_mf.evaluate.violations``). The failure rate is reported with a one-sided Clopper-Pearson 95 % upper bound.

Disturbances and the kernel they are checked against: ``none`` -> A = 0; ``uniform:A`` -> A; ``worst`` (the run's
learned disturbance policy, |w| <= omega_max) -> A = problem.omega_max; ``gauss:VAR`` -> A = 3 standard deviations
(a Gaussian is unbounded: samples beyond 3 sd, 0.27 % of the steps, exceed what the kernel is robust to).

Which states can be kept (``kernel``): ``plant`` (default), the kernel of the MuJoCo plant, the truth; ``model``
(model-based runs), the states that can be kept both on the plant and by the learner's own model, eq. (67): from
the others its model says that no input keeps the box, so a failure there is its model's error, not its
learning's (on the paper plant 2.5 % of the plant's kernel).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from sadp_mf.config import Config, DisturbanceSpec, apply_overrides, config_from_dict, read_config_file
from sadp_mf.data.disturbance import make_process, parse_spec
from sadp_mf.errors import UserError
from sadp_mf.policy import load_disturbance, load_file_policy, load_policy

MAX_FAILING = 50  # failing initial states listed in the output
# keys of earlier versions (2026-12-18 and before) by section, ignored in their run directories' configs: the
# refinement from x0 and its optimiser, the refinement's edge starts, the PIM's share of state mass on the
# trajectory from x0
RETIRED_KEYS = {
    "refine": ("proximal", "proximal_states", "optimizer", "lr", "edge_starts"),
    "pim": ("initial_share", "initial_horizon"),
}
GAUSS_SDS = 3.0  # kernel amplitude for gauss:VAR, in standard deviations


def clopper_pearson_upper(k: int, n: int, confidence: float = 0.95) -> float:
    """One-sided Clopper-Pearson upper bound on a rate from k failures in n trials; 1 - (1 - c)^(1/n) for k = 0."""
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n and n >= 1, got k={k}, n={n}")
    if k == n:
        return 1.0
    from scipy.stats import beta  # ~1 s to import: load_run_config's callers (export, compare) never need it

    return float(beta.ppf(confidence, k + 1, n - k))


def kernel_amplitude(spec: DisturbanceSpec, omega_max: float) -> tuple[float, str]:
    """The disturbance bound A the initial states must be robustly viable for, and a note on how it was chosen;
    ``omega_max`` (problem.omega_max) is the bound of the learned worst case (spec kind policy)."""
    if spec.kind == "none":
        return 0.0, "A = 0 (no disturbance)"
    if spec.kind == "uniform":
        return spec.amplitude, f"A = {spec.amplitude:g} (uniform bound)"
    if spec.kind == "policy":
        return omega_max, f"A = problem.omega_max = {omega_max:g} (learned worst case)"
    a = GAUSS_SDS * math.sqrt(spec.variance)
    return a, f"A = 3 standard deviations = {a:.4g} (gauss:{spec.variance:g}; larger samples are not covered)"


def spec_text(spec: DisturbanceSpec) -> str:
    """The CLI form of a spec: none, uniform:A, gauss:VAR, worst."""
    if spec.kind == "none":
        return "none"
    if spec.kind == "uniform":
        return f"uniform:{spec.amplitude:g}"
    if spec.kind == "gauss":
        return f"gauss:{spec.variance:g}"
    return "worst"


def load_run_config(directory: Path, overrides: list[str] | None = None) -> Config:
    """The validated config of a run directory (DIR/config.yaml), with ``key.sub=value`` overrides applied."""
    path = directory / "config.yaml"
    if not path.is_file():
        raise UserError(f"{directory}: no config.yaml (not a finished run directory)")
    raw = read_config_file(path)  # UTF-8 text of a sane size, well-formed YAML, a mapping (one-line errors)
    for section, retired in RETIRED_KEYS.items():  # keys of earlier versions that no longer exist
        if isinstance(raw.get(section), dict):
            raw = {**raw, section: {k: v for k, v in raw[section].items() if k not in retired}}
    refine = raw.get("refine")
    if isinstance(refine, dict) and refine.get("states_file") is not None:
        if not Path(str(refine["states_file"])).is_file():  # the states it was refined over: not needed to verify
            raw = {**raw, "refine": {**refine, "states_file": None}}
    data = raw.get("data")
    if isinstance(data, dict) and data.get("buffer") is not None and not Path(str(data["buffer"])).is_file():
        # the buffer the run was trained on is not needed to verify its policy, and may have moved
        raw = {**raw, "data": {**data, "buffer": None}}
    return config_from_dict(apply_overrides(raw, overrides, str(path)), source=str(path))


def verify_run(
    directory: str | Path,
    states: int = 1000,
    disturbance_spec: str = "uniform:0.05",
    steps: int = 300,
    seed: int = 0,
    *,
    grid: int = 1201,
    threads: int = 2,
    cache: bool = True,
    kernel: str = "plant",
    optimality: int = 0,
    policy_file: str | None = None,
    kernel_cache: str | Path | None = None,
) -> dict:
    """Closed-loop Monte-Carlo safety check of a run directory; returns the report as a dict (no printing).

    Args:
        directory: a finished run directory (config.yaml, policy.safetensors, and disturbance.safetensors for
            ``worst``).
        states: N initial states, drawn uniformly from the viability kernel.
        disturbance_spec: none | uniform:A | gauss:VAR | worst.
        steps: T closed-loop control steps.
        seed: seed of ``np.random.default_rng`` (initial states, then the disturbance samples).
        grid: r nodes of the viability kernel.
        threads: threads of the MuJoCo rollout pool.
        cache: keep the kernel in DIR/viability-<key>.npz (or ``kernel_cache``) and reuse it.
        kernel: plant | model (see the module docstring; model only for a model-based run).
        optimality: N > 0 adds the optimality gap over N kernel states (``sadp_mf.optimality``, over the run's
            eval_steps, from the first N states of the seed's fixed draw) under ``optimality`` and writes
            DIR/optimality.png (the gap over the (psi, r) plane; optimality-STEM.png for another policy file).
        policy_file: a policy file in DIR to check instead of policy.safetensors (e.g. policy_sadp.safetensors or
            iterates/policy_012.safetensors).
        kernel_cache: the directory of the kernel's cache file instead of DIR (a sweep keeps one for all its
            trials beside the references, ``sadp_mf.optimality.cache_dir()``).

    Returns:
        dict with ``states``, ``violations`` (runs with any violation), ``violation_rate``,
        ``violation_rate_upper95`` (one-sided Clopper-Pearson), ``max_abs_psi`` (over all runs and steps),
        ``mean_cost`` (mean over runs of sum_t gamma^t U_t, eq. (2) with eq. (3)), ``failing_states`` ([psi, r]
        of failing initial states, at most 50), ``disturbance``, ``steps``, ``seed``, ``viable_fraction`` (of
        Omega), ``kernel`` (one line); with ``optimality``, the gap report (``sadp_mf.optimality``).

    Raises:
        UserError: states < 1, steps < 1, seed < 0, optimality < 0, a bad spec, a bad kernel, a missing or invalid
            run directory, a policy file that is not an actor's file in the run directory.
    """
    if states < 1:
        raise UserError(f"--states {states}: must be >= 1")
    if steps < 1:
        raise UserError(f"--steps {steps}: must be >= 1")
    if seed < 0:
        raise UserError(f"--seed {seed}: must be >= 0")
    if optimality < 0:
        raise UserError(f"--optimality {optimality}: must be >= 0")
    if kernel not in ("plant", "model"):
        raise UserError(f"--kernel {kernel!r}: expected plant or model")
    spec = parse_spec(disturbance_spec)
    directory = Path(directory)
    if not directory.is_dir():
        raise UserError(f"{directory}: run directory not found")
    cfg = load_run_config(directory)
    if policy_file is not None:  # a file of the run: policy_sadp.safetensors, iterates/policy_NNN.safetensors
        policy_path = (directory / policy_file).resolve()
        if not policy_path.is_relative_to(directory.resolve()) or not policy_path.is_file():
            raise UserError(f"--policy {policy_file!r}: not a file in {directory}")
    if kernel == "model" and cfg.mode != "model_based":
        raise UserError(f"--kernel model: only for a model-based run (its model is eq. (67)); {directory}: {cfg.mode}")
    # imported after the checks above, so that a user mistake is reported without loading torch and MuJoCo
    from sadp_mf.evaluate import closed_loop, violations
    from sadp_mf.plants.auv import make_plant
    from sadp_mf.viability import viable_kernel

    if policy_file is not None:
        policy = load_file_policy(policy_path)
        if policy.kind != "actor":
            raise UserError(f"--policy {policy_file}: a {policy.kind} policy, not the controller (an actor)")
    else:
        policy = load_policy(directory)
    worst = load_disturbance(directory) if spec.kind == "policy" else None
    amplitude, note = kernel_amplitude(spec, cfg.problem.omega_max)

    cache_dir = (directory if kernel_cache is None else Path(kernel_cache)) if cache else None
    viable = viable_kernel(cfg, amplitude, grid, cache_dir=cache_dir, threads=threads)
    if kernel == "model":
        viable = viable.intersect(viable_kernel(cfg, amplitude, grid, dynamics="eq67", cache_dir=cache_dir))
    rng = np.random.default_rng(seed)
    x0 = viable.sample(states, rng)
    plant = make_plant(cfg, threads=threads)
    try:
        traj = closed_loop(
            plant, policy, x0, steps, problem=cfg.problem, disturbance=make_process(spec, worst), rng=rng
        )
    finally:
        plant.close()
    bad = violations(traj, cfg.problem) > 0
    k = int(bad.sum())
    disc = cfg.problem.gamma ** np.arange(steps)
    extra = {}
    if optimality:
        from sadp_mf.optimality import optimality_report, plot_gap_map, public  # CasADi (baselines.mpc): here only

        # over the evaluation's horizon (eval_steps), as metrics.json's, whatever --steps the safety runs take
        rep = optimality_report(cfg, policy, optimality, seed=seed, kernel_cache=cache_dir)
        name = "optimality.png" if policy_file is None else f"optimality-{Path(policy_file).stem}.png"
        plot_gap_map(rep, directory / name)
        extra = {"optimality": public(rep)}
    return {
        "states": states,
        "violations": k,
        "violation_rate": k / states,
        "violation_rate_upper95": clopper_pearson_upper(k, states),
        "max_abs_psi": float(np.abs(traj.states[..., 0]).max()),
        "mean_cost": float((traj.U * disc).sum(1).mean()),
        "failing_states": x0[bad][:MAX_FAILING].tolist(),
        "disturbance": spec_text(spec),
        "steps": steps,
        "seed": seed,
        "viable_fraction": viable.viable_fraction,
        "kernel": f"{viable.describe()}; {note}",
        **extra,
    }
