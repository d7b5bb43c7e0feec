"""``sadp-mf run``: YAML -> config -> plant -> D_M -> (learned model) -> SADP -> evaluation -> files.

The run directory holds: config.yaml (resolved), metrics.json, policy.safetensors, disturbance.safetensors,
log.csv (one row per PI iteration), iterates/policy_NNN.safetensors (the actor after PI iteration NNN, 000 the
initial policy), checkpoint.pt, buffer.h5, trajectories.npz, and the figures trajectory.png and cost_to_go.png;
with refine.steps > 0 also policy_sadp.safetensors (SADP's own policy; policy.safetensors is the refined one),
and .sadp-mf-manifest.json, the list of those files, written before them: --force removes only what it lists.
"""

from __future__ import annotations

import csv
import json
import math
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from sadp_mf.atomic import atomic_write
from sadp_mf.config import (
    Config,
    DisturbanceSpec,
    check_trainable,
    config_digest,
    config_from_dict,
    config_to_dict,
    read_config_file,
    write_resolved,
)
from sadp_mf.data.buffer import load_h5, save_h5
from sadp_mf.data.collect import collect
from sadp_mf.data.disturbance import make_process
from sadp_mf.errors import DivergenceError, UserError
from sadp_mf.evaluate import closed_loop, cost_to_go, metrics
from sadp_mf.nets import DynamicsEnsemble
from sadp_mf.optimality import cache_dir, optimality_report, public
from sadp_mf.outputs import MANIFEST, Manifest, check_writable_dir
from sadp_mf.plants.auv import make_plant
from sadp_mf.plants.meter import PlantMeter
from sadp_mf.policy import (
    DISTURBANCE_FILE,
    POLICY_FILE,
    SADP_POLICY_FILE,
    load_disturbance,
    load_file_policy,
    load_policy,
    save_module,
)
from sadp_mf.sadp.algorithm import SADP
from sadp_mf.sadp.checkpoint import CHECKPOINT, load_checkpoint, save_checkpoint
from sadp_mf.sadp.dynamics import fit_dynamics
from sadp_mf.sadp.refine import refine as refine_actor

# what a run writes into its directory (removed first by --force)
OUTPUTS = (
    "metrics.json",
    "policy.safetensors",
    "policy_sadp.safetensors",
    "disturbance.safetensors",
    "log.csv",
    "trajectories.npz",
    "checkpoint.pt",
    "iterates",
    "trajectory.png",
    "cost_to_go.png",
    "buffer.h5",
    "config.yaml",
    "optimality.png",  # written by verify --optimality, cleared with the run's other outputs
    "optimality-policy_sadp.png",
)

# the keys of metrics.json that other tools read
METRIC_KEYS = (
    "mode",
    "closed_loop_cost",
    "closed_loop_discounted",
    "violations",
    "max_abs_psi",
    "max_abs_r",
    "max_abs_u",
    "final_state",
    "pi_iterations",
    "seconds_per_pi_iteration",
    "train_seconds",
)


def planned_outputs(cfg: Config) -> list[str]:
    """Every file (relative path) a run of ``cfg`` may write into its directory: the manifest lists them first."""
    iterates = [f"iterates/policy_{i:03d}.safetensors" for i in range(cfg.training.pi_iterations + 1)]
    return [*OUTPUTS, *iterates]


def _is_stray_temporary(p: Path) -> bool:
    return p.name.startswith(".") and p.name.endswith(".tmp")


def _prepare_dir(
    out: Path,
    force: bool,
    resume: bool,
    cfg: Config,
    *,
    config_path: Path | None = None,
    notify: Callable[[str], None] | None = None,
) -> bool:
    """Check and prepare the run directory before any work; returns whether to resume from its checkpoint.

    The directory must be creatable and writable. --force removes only the files of the directory's manifest
    (never a user's file) and refuses if a user's file bears an output's name or the input config is the
    directory's own config.yaml. --resume on a directory with nothing in it yet, or without a checkpoint yet (a
    run stopped before its first one), starts from scratch and says so (``notify``).
    """
    notify = notify or (lambda msg: None)
    planned = planned_outputs(cfg)
    keep = [Path(cfg.data.buffer)] if cfg.data.buffer is not None else []  # reused data, never an output
    keep_names = {n for n in planned if any((out / n).resolve() == k.resolve() for k in keep)}
    check_writable_dir(out, f"--out {out}")
    manifest = Manifest.load(out)
    entries = [p for p in out.iterdir() if p.name != MANIFEST and not _is_stray_temporary(p)]
    if resume and not entries:
        notify(f"{out}: nothing to resume yet (the run stopped before writing anything): starting from scratch")
        resume = False
    if resume:
        saved = out / "config.yaml"
        if not saved.is_file():
            raise UserError(f"{out}: nothing to resume (no config.yaml, not a run directory of sadp-mf)")
        if config_digest(config_from_dict(read_config_file(saved), str(saved))) != config_digest(cfg):
            raise UserError(
                f"{out}: the config differs from the run's own config.yaml; resume with the same "
                "config and --set values"
            )
        manifest.add(planned)  # a run directory of an earlier version (no manifest): its files are the run's
        manifest.remove_stray_temporaries(planned)
        if not (out / CHECKPOINT).is_file():
            notify(f"{out}: no checkpoint yet (the run stopped before its first one): starting from scratch")
            return False
        return True
    if entries and not force:
        raise UserError(
            f"{out}: run directory exists and is not empty; pass --resume to continue it or --force to overwrite it"
        )
    if force:  # no stale result of an earlier run may survive a new one that stops early
        own_config = out / "config.yaml"
        if config_path is not None and own_config.exists() and own_config.resolve() == Path(config_path).resolve():
            raise UserError(
                f"{config_path}: is the run directory's own config.yaml, which --force would replace; copy it out of "
                f"{out} first (or continue the run with --resume)"
            )
        foreign = manifest.foreign(n for n in planned if n not in keep_names)
        if foreign:
            shown = ", ".join(foreign[:4]) + (f" and {len(foreign) - 4} more" if len(foreign) > 4 else "")
            raise UserError(
                f"{out}: --force would overwrite {shown}, which sadp-mf did not write (not in its {MANIFEST}); "
                f"move {'them' if len(foreign) > 1 else 'it'} away or choose another --out"
            )
        manifest.remove_owned(keep)
        manifest.remove_stray_temporaries(planned)
    manifest.add(n for n in planned if n not in keep_names)
    return False


def _check_buffer(path, data, attrs: dict, cfg: Config, plant) -> None:
    """A reused D_M must come from this plant (MJCF and overrides) and have this problem's widths."""
    digest = attrs.get("plant_xml_digest")
    if digest is not None and digest != plant.xml_digest:
        raise UserError(
            f"{path}: plant_xml_digest {str(digest)[:12]}... is not this run's plant ({plant.xml_digest[:12]}...): "
            "the buffer was collected on another plant (MJCF or plant.overrides); collect it again"
        )
    if digest is None:  # no digest (removed, or another tool's file): the plant named in its config, if any
        _check_buffer_plant(path, attrs, cfg)
    widths = {"x": len(cfg.problem.x0), "u": len(cfg.problem.input_bound), "w": 1}
    for key, n in widths.items():
        if data[key].shape[-1] != n:
            raise UserError(f"{path}: dataset {key} has width {data[key].shape[-1]}, the config needs {n}")
    check_trainable(cfg, int(data.shape[0]), source=str(path))


def _check_buffer_plant(path, attrs: dict, cfg: Config) -> None:
    """A buffer without plant_xml_digest: refused unless its config attribute names this run's plant."""
    try:
        plant = json.loads(attrs["config"])["plant"]
    except (KeyError, TypeError, ValueError):
        raise UserError(
            f"{path}: no plant_xml_digest attribute and no readable config attribute: cannot tell which plant it "
            "was collected on; collect it with `sadp-mf collect`"
        ) from None
    if plant != config_to_dict(cfg)["plant"]:
        raise UserError(
            f"{path}: no plant_xml_digest attribute, and its config attribute names another plant ({plant}) than "
            f"this run's ({config_to_dict(cfg)['plant']}); collect it again"
        )


def _buffer_budget(data, attrs: dict | None, seconds: float | None, source: str) -> dict:
    """D_M's share of the plant budget: its transitions, the seconds the plant spent producing them (None for a
    file that does not say), and where it came from."""
    if seconds is None and attrs is not None and "plant_seconds" in attrs:
        seconds = float(attrs["plant_seconds"])
    return {"transitions": int(data.shape[0]), "seconds": seconds, "source": source}


def load_or_collect(cfg: Config, plant, out: Path | None, *, progress: bool = False, resume: bool = False):
    """D_M from ``data.buffer``, from the run's own out/buffer.h5 when resuming, or freshly collected (and saved
    as out/buffer.h5, with the seconds spent in the plant as its attribute plant_seconds). Returns (D_M, its
    share of the plant budget, ``_buffer_budget``)."""
    if cfg.data.buffer is not None:
        data, attrs = load_h5(cfg.data.buffer)
        _check_buffer(cfg.data.buffer, data, attrs, cfg, plant)
        return data, _buffer_budget(data, attrs, None, "data.buffer")
    if resume and out is not None and (out / "buffer.h5").is_file():
        data, attrs = load_h5(out / "buffer.h5")
        _check_buffer(out / "buffer.h5", data, attrs, cfg, plant)
        return data, _buffer_budget(data, attrs, None, "collected")
    meter = plant if isinstance(plant, PlantMeter) else PlantMeter(plant)
    with meter.phase("buffer"):
        data = collect(meter, cfg.data, np.random.default_rng(cfg.seed), problem=cfg.problem, progress=progress)
    plant_seconds = meter.count("buffer")["seconds"]
    if out is not None:
        save_h5(
            out / "buffer.h5",
            data,
            force=True,
            attrs={
                "config_digest": config_digest(cfg),
                "plant_xml_digest": plant.xml_digest,
                "seed": cfg.seed,
                "config": json.dumps(config_to_dict(cfg)),
                "plant_seconds": plant_seconds,
            },
        )
    return data, _buffer_budget(data, None, plant_seconds, "collected")


def make_dynamics(cfg: Config, data, gen: torch.Generator, *, fit: bool = True):
    """The rollout model of the mode: eq. (67), the learned ensemble, or none (Monte-Carlo on the plant).
    With fit=False the ensemble is built untrained (its weights come from a checkpoint)."""
    if cfg.mode == "model_based":
        # only a model-based run imports the analytic model (tests/test_sadp.py: model-free runs with it blocked)
        from sadp_mf.plants.auv_model import AnalyticModel

        return AnalyticModel(), None
    if cfg.training.targets == "monte_carlo":
        return None, None
    if not fit:
        n, m, k = data["x"].shape[1], data["u"].shape[1], data["w"].shape[1]
        net = cfg.networks
        model = DynamicsEnsemble(torch.ones(n + m + k), torch.ones(n), net.dynamics, net.dynamics_members)
        return model.to(getattr(torch, net.dynamics_dtype)), None
    model, report = fit_dynamics(data, cfg.dynamics, cfg.networks, gen)
    return model, report


def train(cfg: Config, data, plant, *, out: Path | None = None, resume: bool = False, progress: bool = False):
    """Fit the model (model-free) and run Algorithm 1, checkpointing into ``out`` after every PI iteration.

    ``plant`` is what the learner may step (the Monte-Carlo-return mode's episodes): a ``PlantMeter`` counts the
    transitions under the phase "rollouts", and the count is checkpointed with the run.

    With resume, the learner is restored from out/checkpoint.pt and continues where it stopped; the result is the
    same policy as an uninterrupted run with the same seed. Returns (sadp, info).
    """
    t0 = time.perf_counter()
    state = load_checkpoint(out) if resume else None
    dynamics, report = make_dynamics(cfg, data, torch.Generator().manual_seed(cfg.seed + 1), fit=state is None)
    sadp = SADP(cfg, data, dynamics=dynamics, plant=plant)
    before = 0.0
    bar = None
    try:  # the J_c worker process (training.constraint_worker) is closed however this ends: divergence, Ctrl-C
        if state is None:
            sadp.initialise()
            dyn_info = None if report is None else report.__dict__
        else:
            try:
                sadp.load_state_dict(state)
                before, dyn_info = float(state["train_seconds"]), state["dynamics_report"]
                if isinstance(plant, PlantMeter) and state.get("plant_rollouts") is not None:
                    plant.counts["rollouts"] = dict(state["plant_rollouts"])
            except (RuntimeError, KeyError, ValueError, TypeError, IndexError, AttributeError) as e:
                msg = str(e).splitlines()[0][:200] if str(e) else type(e).__name__
                raise UserError(f"{out}/checkpoint.pt: does not fit this run's config ({msg})") from None
        bar = tqdm(
            total=cfg.training.pi_iterations, initial=sadp.iteration, desc="SADP", unit="PI", disable=not progress
        )

        def checkpoint() -> None:
            if out is not None:
                elapsed = before + time.perf_counter() - t0
                try:  # atomic: on failure the temporary file is gone and the last good checkpoint is untouched
                    rollouts = plant.count("rollouts") if isinstance(plant, PlantMeter) else None
                    save_checkpoint(
                        out,
                        {
                            **sadp.state_dict(),
                            "train_seconds": elapsed,
                            "dynamics_report": dyn_info,
                            "plant_rollouts": rollouts,
                        },
                    )
                except OSError as e:
                    had = (out / "checkpoint.pt").is_file()
                    kept = "the last good checkpoint is kept; resume with --resume" if had else "no checkpoint yet"
                    raise UserError(
                        f"{out}/checkpoint.pt: could not be written after PI iteration {sadp.iteration} "
                        f"({e.strerror or e}); {kept} once it is fixed"
                    ) from None

        def save_iterate(i: int) -> None:
            if out is not None:  # the actor of every PI iteration, for figures of the iterates (paper Fig. 3)
                (out / "iterates").mkdir(exist_ok=True)
                save_module(sadp.actor, out / "iterates" / f"policy_{i:03d}.safetensors", "actor")

        def on_iteration(row: dict) -> None:
            save_iterate(row["iteration"])
            checkpoint()
            bar.update(1)
            bar.set_postfix(
                i=row["iteration"],
                pev=f"{row['pev_residual']:.1e}",
                Jc=f"{row['pim_c']:+.4f}",
                case=row["pim_case"],
                V=f"{row['v_monitor']:.3f}",
            )

        if state is None:
            checkpoint()  # iteration 0: resumable right after the initial policy
            save_iterate(0)
        if not (sadp.log and sadp.converged()):
            sadp.train(on_iteration)
    finally:
        sadp.close()
        if bar is not None:
            bar.close()
    selected = sadp.select_policy()
    if selected is None:  # select: last, or no admissible iterate
        selected = sadp.iteration
    info = {
        "train_seconds": before + time.perf_counter() - t0,
        "initial_policy": sadp.init_info,
        "dynamics": dyn_info,
        "selected_iteration": selected,
        "selection_screen": sadp.selection.screened,  # select_screen_steps: the iterates screened, cheapest first
    }
    return sadp, info


def refine(cfg: Config, plant, sadp, out: Path, *, progress: bool = False) -> dict:
    """Refine the returned policy over initial states (refine.steps > 0, see sadp/refine.py): SADP's own policy is
    kept as DIR/policy_sadp.safetensors and evaluated nominally from x0 on the plant, the refined actor replaces the
    learner's. Returns the report for metrics.json."""
    save_module(sadp.actor, out / SADP_POLICY_FILE, "actor")
    own = closed_loop(
        plant,
        load_file_policy(out / SADP_POLICY_FILE),
        np.array([cfg.problem.x0]),
        cfg.eval_steps,
        problem=cfg.problem,
        disturbance=make_process(DisturbanceSpec(kind="none"), None),
        rng=np.random.default_rng(cfg.seed),
    )
    sadp.actor, report = refine_actor(
        sadp,
        cfg.refine,
        constraint=cfg.constraint,
        problem=cfg.problem,
        networks=cfg.networks,
        gen=torch.Generator().manual_seed(cfg.seed + 2),
        progress=progress,
    )
    own_metrics = metrics(own, cfg.problem)
    return {
        **report,
        # the worst-case evaluation, disturbance.safetensors and the critic's cost-to-go are SADP's game solution,
        # trained against SADP's policy, not re-fitted to the refined one
        "disturbance": "SADP's disturbance player, trained against SADP's policy",
        "sadp_policy": SADP_POLICY_FILE,
        "sadp_closed_loop_discounted": own_metrics["closed_loop_discounted"],
        "sadp_violations": own_metrics["violations"],
    }


def evaluate_run(cfg: Config, plant, out: Path, sadp=None) -> dict:
    """300 steps from x0 on the MuJoCo plant with no disturbance and with the learned worst-case disturbance."""
    policy = load_policy(out)
    worst = load_disturbance(out)
    x0 = np.array([cfg.problem.x0])
    runs = {}
    for name, spec, fn in (
        ("nominal", DisturbanceSpec(kind="none"), None),
        ("worst", DisturbanceSpec(kind="policy"), worst),
    ):
        runs[name] = closed_loop(
            plant,
            policy,
            x0,
            cfg.eval_steps,
            problem=cfg.problem,
            disturbance=make_process(spec, fn),
            rng=np.random.default_rng(cfg.seed),
        )
    extra = {}
    if sadp is not None:
        extra = sadp.diagnostics(runs["nominal"].states[0], runs["worst"].states[0])
    np.savez(
        out / "trajectories.npz",
        **{f"{n}_{k}": getattr(t, k)[0] for n, t in runs.items() for k in ("states", "inputs", "disturbances", "U")},
        worst_actual_cost_to_go=cost_to_go(runs["worst"], cfg.problem.gamma)[0],
        **extra,
    )
    return {n: metrics(t, cfg.problem) for n, t in runs.items()}


def optimality(cfg: Config, plant, out: Path, refined: bool) -> dict:
    """The gap to each state's optimum over eval_gap_states kernel states (sadp_mf.optimality) of the deployed
    policy and, when refined, of SADP's own; {} with eval_gap_states 0."""
    if not cfg.eval_gap_states:
        return {}

    def report(path: Path) -> dict:
        policy = load_file_policy(path)  # the kernel is cached beside the references, not in the run directory
        rep = public(optimality_report(cfg, policy, cfg.eval_gap_states, plant=plant, kernel_cache=cache_dir()))
        return {k: v for k, v in rep.items() if k != "worst"}  # verify --optimality lists the worst states

    result = {"optimality": report(out / POLICY_FILE)}
    if refined:
        result["optimality_sadp"] = report(out / SADP_POLICY_FILE)
    return result


def plant_budget(buffer: dict, rollouts: dict) -> dict:
    """What the run took from the plant, evaluation excluded: D_M (``_buffer_budget``) and the learner's own
    rollouts (the Monte-Carlo-return mode's episodes and closed loops; 0 in the other modes), transitions and
    seconds in the plant; the total's seconds are None if D_M's are unknown."""
    seconds = None if buffer["seconds"] is None else buffer["seconds"] + rollouts["seconds"]
    return {
        "transitions": buffer["transitions"] + rollouts["transitions"],
        "seconds": seconds,
        "buffer": buffer,
        "rollouts": rollouts,
    }


def _non_finite(obj, key: str = "") -> list[str]:
    """The keys (dotted) of the non-finite floats in a JSON-like result."""
    if isinstance(obj, float):
        return [] if math.isfinite(obj) else [key or "(value)"]
    if isinstance(obj, dict):
        return [k for name, v in obj.items() for k in _non_finite(v, f"{key}.{name}" if key else str(name))]
    if isinstance(obj, list | tuple):
        return [k for i, v in enumerate(obj) for k in _non_finite(v, f"{key}[{i}]")]
    return []


def run_experiment(
    cfg: Config,
    out: Path,
    *,
    force: bool = False,
    resume: bool = False,
    progress: bool = False,
    config_path: Path | None = None,
    notify: Callable[[str], None] | None = None,
) -> dict:
    """The whole pipeline; returns metrics.json's content.

    ``config_path`` (the input YAML) is never overwritten; ``notify`` receives one-line notes (a --resume that
    starts from scratch)."""
    t_start = time.perf_counter()
    if cfg.data.buffer is None:  # a reused buffer's size is checked when it is loaded
        check_trainable(cfg, source=f"{config_path}: data.transitions" if config_path else "data.transitions")
    from_checkpoint = _prepare_dir(out, force, resume, cfg, config_path=config_path, notify=notify)
    if not (resume and (out / "config.yaml").is_file()):
        write_resolved(cfg, out)
    torch.set_num_threads(cfg.training.threads)
    plant = make_plant(cfg)
    meter = PlantMeter(plant)  # the plant budget: D_M and the learner's own episodes; the evaluation uses `plant`
    try:
        data, buffer_budget = load_or_collect(cfg, meter, out, progress=progress, resume=resume)
        sadp, info = train(cfg, data, meter, out=out, resume=from_checkpoint, progress=progress)
        refined = refine(cfg, plant, sadp, out, progress=progress) if cfg.refine.steps else None
        save_module(sadp.actor, out / POLICY_FILE, "actor")
        save_module(sadp.disturbance, out / DISTURBANCE_FILE, "disturbance")
        with open(out / "log.csv", "w", newline="") as f:
            # every row's columns in order of appearance: a run resumed from an older checkpoint adds some
            writer = csv.DictWriter(f, fieldnames=list(dict.fromkeys(k for row in sadp.log for k in row)))
            writer.writeheader()
            writer.writerows(sadp.log)
        ev = evaluate_run(cfg, plant, out, sadp)
        gap = optimality(cfg, plant, out, refined is not None)
    finally:
        plant.close()
    per_iter = [r["seconds"] for r in sadp.log]
    result = {
        "mode": cfg.mode if cfg.mode == "model_based" else f"model_free/{cfg.training.targets}",
        **{k: ev["nominal"][k] for k in METRIC_KEYS if k in ev["nominal"]},  # the evaluation's own figures
        "pi_iterations": len(sadp.log),
        "selected_iteration": info["selected_iteration"],
        "selection_screen": info["selection_screen"],
        "seconds_per_pi_iteration": statistics.median(per_iter),
        "train_seconds": info["train_seconds"] + (refined["seconds"] if refined else 0.0),  # with the refinement
        "worst_case_disturbance": ev["worst"],
        "initial_policy": info["initial_policy"],
        "dynamics_model": info["dynamics"],
        "refine": refined,  # refine.steps > 0: the refinement's report and SADP's own policy's figures
        **gap,  # the optimality gap over eval_gap_states initial states (and SADP's own, when refined)
        "plant_budget": plant_budget(buffer_budget, meter.count("rollouts")),
        "run_seconds": time.perf_counter() - t_start,  # this call's wall time: collection to evaluation
    }
    bad = _non_finite(result)
    if bad:  # never an exit 0 beside a NaN or an Infinity (NaN compares false: "violations": 0 would pass)
        raise DivergenceError(f"the evaluation's {', '.join(bad[:4])} is not finite")
    text = json.dumps(result, indent=2, allow_nan=False)
    atomic_write(out / "metrics.json", lambda tmp: Path(tmp).write_text(text))  # its presence marks a finished run
    from sadp_mf.plots import plot_run  # matplotlib (~1 s) only here: make_dynamics' callers (bench) never plot

    plot_run(out)
    return result
