"""One trial of a sweep, as it runs in a worker: ``sadp-mf run`` into DIR/trials/<id>/run, then ``verify``.

The run is ``sadp_mf.run.run_experiment`` itself (the same directory, files and checks as ``sadp-mf run``), on the
shared D_M (``data.buffer``) when the trial has one; a run directory left by a killed trial is resumed from its
checkpoint, a finished one is kept. ``verify_run`` then checks safety over ``verify_states`` disturbed closed
loops and the gap over ``verify_optimality`` kernel states; its report is DIR/trials/<id>/verify.json (and SADP's
own policy's, where a refinement follows it, DIR/trials/<id>/verify_sadp.json, over at most 1000). Everything
the trial prints, C libraries included, goes to DIR/trials/<id>/trial.log. Nothing here knows about Ray.

A trial's own failure is its result, never an exception: :func:`run_trial` returns a record with status
``finished``, ``diverged`` (DivergenceError: the run's exit 3) or ``failed`` (any other error, its traceback in
the log), and the reason.
"""

from __future__ import annotations

import json
import os
import sys
import time
import traceback
from collections.abc import Iterator
from contextlib import contextmanager, redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np

from sadp_mf.aggregate import METRIC_KEYS, record
from sadp_mf.atomic import atomic_write
from sadp_mf.config import Config, config_from_dict, write_resolved
from sadp_mf.errors import DivergenceError, UserError
from sadp_mf.optimality import cache_dir, reference_costs
from sadp_mf.plants.auv import make_plant
from sadp_mf.policy import SADP_POLICY_FILE, read_metrics
from sadp_mf.run import load_or_collect, run_experiment
from sadp_mf.verify import verify_run

RUN_DIR = "run"
VERIFY_FILE = "verify.json"
SADP_VERIFY_FILE = "verify_sadp.json"  # the same for SADP's own policy, where a refinement follows it
SADP_VERIFY_STATES = 1000  # its disturbed runs: at most these (its safety is not the deployed one's)
LOG_FILE = "trial.log"
BUFFER_FILE = "buffer.h5"


@contextmanager
def output_to(path: Path) -> Iterator[None]:
    """Send this process's output to ``path``, appended, until the block ends: sys.stdout and sys.stderr, and
    file descriptors 1 and 2 (what C libraries print: MuJoCo, IPOPT)."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = (os.dup(1), os.dup(2))
    try:
        with open(path, "a", encoding="utf-8", buffering=1) as log:
            os.dup2(log.fileno(), 1)
            os.dup2(log.fileno(), 2)
            try:
                with redirect_stdout(log), redirect_stderr(log):
                    yield
            finally:
                os.dup2(saved[0], 1)
                os.dup2(saved[1], 2)
    finally:
        os.close(saved[0])
        os.close(saved[1])


def collect_shared(resolved: dict, directory: Path) -> Path:
    """D_M of one data group in ``directory``/buffer.h5 (``run.load_or_collect`` with the group's config, its
    own seed), with the resolved config beside it; a buffer already there (a resumed sweep) is kept. Its output
    goes to ``directory``/collect.log."""
    directory = Path(directory)
    path = directory / BUFFER_FILE
    if path.is_file():
        return path
    directory.mkdir(parents=True, exist_ok=True)
    cfg = config_from_dict(resolved, source=str(directory))
    with output_to(directory / "collect.log"):
        write_resolved(cfg, directory)
        plant = make_plant(cfg)
        try:
            load_or_collect(cfg, plant, directory)
        finally:
            plant.close()
    return path


def trial_config(resolved: dict, buffer: Path | None) -> Config:
    """The trial's validated config, on the shared D_M when it has one."""
    if buffer is not None:
        resolved = {**resolved, "data": {**resolved["data"], "buffer": str(buffer)}}
    return config_from_dict(resolved, source="the sweep plan")


def summarise(cfg: Config, metrics: dict, report: dict, own: dict | None = None) -> dict:
    """The trial's numbers (``aggregate.METRICS``) from its metrics.json, its verify report and that of SADP's own
    policy (``own``: policy_sadp.safetensors; None where the run has no refinement, SADP's own being the
    deployed one)."""
    j_x0, solved = reference_costs(cfg, np.array([cfg.problem.x0], dtype=np.float64), cfg.eval_steps)
    cost = metrics["closed_loop_discounted"]
    gap = report.get("optimality") or {}
    summary = {
        "cost_x0": cost,
        "gap_x0": cost / float(j_x0[0]) - 1.0 if bool(solved[0]) else None,  # None: x0's NLP not solved
        "gap_states_mean": gap.get("gap_mean"),  # None: no --verify-optimality, or no state kept the box
        "gap_states_p90": gap.get("gap_p90"),
        "failing_states": report["violations"],
        "sadp_gap_states_mean": (own or report).get("optimality", {}).get("gap_mean"),
        "sadp_failing_states": (own or report)["violations"],
        "seconds_per_pi_iteration": metrics["seconds_per_pi_iteration"],
        "run_seconds": metrics.get("run_seconds"),
    }
    assert tuple(summary) == METRIC_KEYS
    return summary


def _verify(run_dir: Path, path: Path, states: int, optimality: int, threads: int, policy: str | None = None) -> dict:
    """The verify report of this size (of ``policy``, a policy file of the run, default the deployed one), from
    ``path`` if a killed trial had written it already."""
    if path.is_file():
        try:
            report = json.loads(path.read_text(encoding="utf-8"))
            gap = report.get("optimality") or {}
            if report.get("states") == states and gap.get("states", 0) == optimality:
                return report
        except (OSError, UnicodeDecodeError, ValueError, AttributeError):
            pass  # unreadable: verified again
    report = verify_run(
        run_dir, states, optimality=optimality, threads=threads, kernel_cache=cache_dir(), policy_file=policy
    )
    text = json.dumps(report, indent=1)
    atomic_write(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
    return report


def run_trial(
    trial_id: str,
    resolved: dict,
    directory: Path,
    *,
    buffer: Path | None = None,
    verify_states: int = 1000,
    verify_optimality: int = 200,
    threads: int = 1,
) -> dict:
    """Run (or resume) one trial in ``directory`` (DIR/trials/<id>) and verify it; returns its record.

    Args:
        trial_id: the trial's name (DIR/trials/<id>).
        resolved: its config as a plain dict (``Trial.resolved``).
        directory: the trial's directory; its run directory is ``directory``/run.
        buffer: the shared D_M (``data.buffer``), or None to collect its own (or use the config's).
        verify_states, verify_optimality: ``verify --states`` and ``--optimality``.
        threads: threads of verify's MuJoCo rollouts (the CPUs reserved for the trial).

    Returns:
        {"format", "id", "seed", "status": finished | diverged | failed, "reason" (None when finished), "resumed" (the
        run continued from a checkpoint or was already finished), "seconds" (this call's wall time), "summary"
        (``aggregate.METRICS`` of a finished trial, else {})}.
    """
    t0 = time.perf_counter()
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    run_dir = directory / RUN_DIR
    resumed = run_dir.is_dir() and any(run_dir.iterdir())
    status, reason, summary = "finished", None, {}
    with output_to(directory / LOG_FILE):
        print(f"== trial {trial_id}, pid {os.getpid()}, {time.strftime('%Y-%m-%d %H:%M:%S')}", flush=True)
        try:
            cfg = trial_config(resolved, buffer)
            if (run_dir / "metrics.json").is_file():
                print(f"{run_dir}: finished before; kept", flush=True)
                metrics = read_metrics(run_dir)
            else:
                print(f"{run_dir}: {'resumed' if resumed else 'run'} (seed {cfg.seed})", flush=True)
                notify = lambda msg: print(f"sadp-mf: {msg}", flush=True)  # noqa: E731
                metrics = run_experiment(cfg, run_dir, resume=resumed, notify=notify)
            report = _verify(run_dir, directory / VERIFY_FILE, verify_states, verify_optimality, threads)
            own = None
            if (run_dir / SADP_POLICY_FILE).is_file():  # SADP's own policy before the refinement, on the same states
                own_states = min(verify_states, SADP_VERIFY_STATES)
                own_path = directory / SADP_VERIFY_FILE
                own = _verify(run_dir, own_path, own_states, verify_optimality, threads, SADP_POLICY_FILE)
            summary = summarise(cfg, metrics, report, own)
            print(f"finished: {json.dumps(summary)}", flush=True)
        except DivergenceError as e:
            status, reason = "diverged", str(e)
        except UserError as e:
            status, reason = "failed", str(e)
        except Exception as e:  # noqa: BLE001 - one trial's bug or crash must not stop the sweep: it is recorded
            status, reason = "failed", f"{type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"
            traceback.print_exc()
        if reason is not None:
            print(f"{status}: {reason}", flush=True)
    seconds = time.perf_counter() - t0
    return record(trial_id, resolved["seed"], status, reason, resumed=resumed, seconds=seconds, summary=summary)
