"""``sadp-mf sweep``: the trials of a plan (configs x grid points x seeds) as plain Ray tasks, then the aggregate.

Plain tasks, not Ray Tune: a trial is a whole run with its own checkpoint, resume and output checks
(``sadp_mf.run``); the sweep is a fixed product of settings and seeds with one shared step before it (D_M), which
is a task dependency; Tune's search, schedulers, trial directories and checkpointing would duplicate what the run
does and hide the run directory it writes.

The sweep directory DIR (every node of a cluster must see it: one machine, or a shared file system)::

    sweep-plan.json          the plan (sadp_mf.sweep_plan); --resume checks it
    data/<key>/buffer.h5     D_M of a data group, collected once by one task; the group's trials depend on it
    trials/<id>/run/         the trial's run directory (what `sadp-mf run` writes)
    trials/<id>/verify.json  its verify report;  trials/<id>/trial.log  everything it printed
    trials/<id>/trial.json   its record: status (finished, diverged, failed, killed), reason, summary
    sweep.json, sweep.md, sweep.png   the aggregate (sadp_mf.aggregate)

A trial that diverges or fails is recorded and the others go on; a worker that dies (killed, out of memory, its
node lost) is recorded as ``killed``. ``--resume`` keeps the finished and diverged trials (a seed diverges again)
and runs the others again: a run directory with a checkpoint is resumed from it (``run --resume``).
"""

from __future__ import annotations

import json
import logging
import re
import signal
import socket
import threading
from collections.abc import Callable
from pathlib import Path

from tqdm import tqdm

from sadp_mf.aggregate import OUTPUTS, RECORD_FILE, aggregate, record, write_report
from sadp_mf.atomic import atomic_write
from sadp_mf.errors import UserError
from sadp_mf.outputs import MANIFEST, Manifest, check_writable_dir
from sadp_mf.sweep_plan import PLAN_FILE, Plan, Trial, read_plan, write_plan

DATA_DIR = "data"
TRIALS_DIR = "trials"
KEPT = ("finished", "diverged")
"""Statuses --resume keeps; failed and killed trials run again."""
_ADDRESS = re.compile(r"auto|ray://[^\s/:]+:\d+|[^\s/:]+:\d+")
OBJECT_STORE = 256 * 2**20
"""Bytes of a local Ray's object store: the tasks pass paths and small records, never D_M itself."""
INSTALL = "sadp-mf sweep needs Ray: pip install -e '.[sweep]' (or pip install 'ray[default]')"


def check_address(address: str | None, cpus: int | None) -> None:
    """--address is auto, ray://HOST:PORT or HOST:PORT; --cpus only sizes a local Ray."""
    if address is not None and not _ADDRESS.fullmatch(address):
        raise UserError(f"--address {address!r}: expected auto, ray://HOST:PORT or HOST:PORT (a running Ray cluster)")
    if address is not None and cpus is not None:
        raise UserError("--cpus sizes a local Ray only; a cluster (--address) has the CPUs its nodes started with")
    if cpus is not None and cpus < 1:
        raise UserError(f"--cpus {cpus}: must be >= 1")


def prepare_dir(out: Path, plan: Plan, resume: bool, notify: Callable[[str], None]) -> None:
    """Check DIR before any work: a new sweep needs an empty (or new) directory, --resume one with this plan."""
    check_writable_dir(out, f"--out {out}")
    manifest = Manifest.load(out)
    entries = [p for p in out.iterdir() if p.name != MANIFEST]
    if resume and not entries:
        notify(f"{out}: nothing to resume yet: starting the sweep")
        resume = False
    if resume:
        diff = read_plan(out).difference(plan)
        if diff:
            raise UserError(
                f"{out}: this sweep has {diff} ({PLAN_FILE} has the sweep's own); resume with the same CONFIGs, "
                "--seeds, --grid, --set and --verify-* values, or with `--resume --out DIR` alone"
            )
    elif entries:
        raise UserError(f"{out}: exists and is not empty; pass --resume to continue the sweep in it, or another --out")
    manifest.add([PLAN_FILE, DATA_DIR, TRIALS_DIR, *OUTPUTS])
    if not resume:
        write_plan(plan, out)
    (out / DATA_DIR).mkdir(exist_ok=True)
    (out / TRIALS_DIR).mkdir(exist_ok=True)


def read_records(out: Path, plan: Plan) -> dict[str, dict | None]:
    """{trial id: its trial.json, or None for a trial without a readable record}."""
    records: dict[str, dict | None] = {}
    for trial in plan.trials:
        path = out / TRIALS_DIR / trial.id / RECORD_FILE
        try:
            rec = json.loads(path.read_text(encoding="utf-8"))
            records[trial.id] = rec if isinstance(rec, dict) and rec.get("id") == trial.id else None
        except (OSError, UnicodeDecodeError, ValueError):
            records[trial.id] = None
    return records


def _write_record(out: Path, rec: dict) -> None:
    path = out / TRIALS_DIR / rec["id"] / RECORD_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(rec, indent=1)
    atomic_write(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


def report(directory: Path) -> dict:
    """``sadp-mf sweep --report DIR``: sweep.json, sweep.md and sweep.png again from the trials' records."""
    directory = Path(directory)
    plan = read_plan(directory)
    manifest = Manifest.load(directory)
    foreign = manifest.foreign(OUTPUTS)
    if foreign:
        shown = ", ".join(foreign)
        raise UserError(f"{directory}: {shown} not written by sadp-mf (not in its {MANIFEST}); move it away first")
    manifest.add(OUTPUTS)
    result = aggregate(plan.to_json(), read_records(directory, plan))
    write_report(result, directory)
    return result


# ----------------------------------------------------------------------------------------------------------------
# the tasks (run in Ray's workers)


def _collect_task(resolved: dict, directory: str) -> str:
    """D_M of one data group (``sadp_mf.trial.collect_shared``)."""
    from sadp_mf.trial import collect_shared  # in the worker only: the driver never loads torch and MuJoCo

    return str(collect_shared(resolved, Path(directory)))


def _trial_task(
    trial_id: str, resolved: dict, out: str, buffer: str | None, states: int, optimality: int, threads: int
) -> dict:
    """One trial (``sadp_mf.trial.run_trial``), its record with the node and host it ran on."""
    import ray  # this runs in a Ray worker

    from sadp_mf.trial import run_trial  # in the worker only, as above

    where = {"node": ray.get_runtime_context().get_node_id(), "host": socket.gethostname()}
    if not (Path(out) / PLAN_FILE).is_file():
        reason = f"{out} is not on {where['host']}'s file system (--out must be a directory every node sees)"
        return {**record(trial_id, resolved["seed"], "failed", reason), **where}
    rec = run_trial(
        trial_id,
        resolved,
        Path(out) / TRIALS_DIR / trial_id,
        buffer=None if buffer is None else Path(buffer),
        verify_states=states,
        verify_optimality=optimality,
        threads=threads,
    )
    return {**rec, **where}


# ----------------------------------------------------------------------------------------------------------------
# the driver


def _connect(address: str | None, cpus: int | None):
    """Ray, connected: a running cluster (``address``), else a local Ray started here; returns (ray, whether we
    started or joined it and so must shut it down). A Ray already initialised in this process is used as it is."""
    try:
        import ray  # the optional [sweep] extra, imported only by the command that needs it
    except ImportError:
        raise UserError(INSTALL) from None
    if ray.is_initialized():
        return ray, False
    quiet = {"log_to_driver": False, "logging_level": logging.WARNING}
    main = threading.current_thread() is threading.main_thread()
    term = signal.getsignal(signal.SIGTERM) if main else None
    try:
        if address is None:  # "local": a new instance, never a cluster someone else started on this machine
            ray.init(address="local", num_cpus=cpus, include_dashboard=False, object_store_memory=OBJECT_STORE, **quiet)
        else:
            ray.init(address=address, **quiet)
    except (ConnectionError, RuntimeError, ValueError, TimeoutError) as e:
        ray.shutdown()
        what = f"--address {address}" if address else "the local Ray"
        why = str(e).splitlines()[0][:200] if str(e) else type(e).__name__
        raise UserError(f"{what}: could not start or connect ({why})") from None
    finally:
        if term is not None:  # Ray's driver puts its own SIGTERM handler (print, exit 1) over the caller's
            signal.signal(signal.SIGTERM, term)
    return ray, True


def _failed(ray, ref) -> bool:
    """Whether a finished task's result is an error (False while it runs)."""
    if not ray.wait([ref], timeout=0)[0]:
        return False
    try:
        ray.get(ref)
    except ray.exceptions.RayError:
        return True
    return False


def failure_record(ray, ref, trial: Trial, data_ref) -> dict:
    """The record of a trial whose task did not return one: its D_M's collection failed (``data_ref``, the
    collection's task), the task itself raised (not the trial: it records its own errors), or its worker died."""
    try:
        ray.get(ref)
    except ray.exceptions.RayTaskError as e:
        cause = e.cause if getattr(e, "cause", None) is not None else e
        text = str(cause).strip().splitlines()[-1][:300] if str(cause).strip() else type(cause).__name__
        what = "D_M collection failed" if data_ref is not None and _failed(ray, data_ref) else "its task failed"
        return record(trial.id, trial.seed, "failed", f"{what}: {type(cause).__name__}: {text}")
    except ray.exceptions.RayError as e:  # the worker died: killed, out of memory, its node lost, cancelled
        text = str(e).strip().splitlines()[0][:300] if str(e).strip() else ""
        return record(trial.id, trial.seed, "killed", f"{type(e).__name__}: {text}")
    raise AssertionError("unreachable: the task returned")


def run_sweep(
    plan: Plan,
    out: Path,
    *,
    resume: bool = False,
    address: str | None = None,
    cpus: int | None = None,
    cpus_per_trial: float = 1.0,
    progress: bool = False,
    notify: Callable[[str], None] | None = None,
) -> dict:
    """Run the plan's trials on Ray into ``out`` (checked first, see ``prepare_dir``) and aggregate them.

    Args:
        plan: the sweep (``sadp_mf.sweep_plan.build_plan``).
        out: the sweep directory.
        resume: continue a sweep in ``out`` (its finished and diverged trials kept).
        address: a running Ray cluster (auto, ray://HOST:PORT, HOST:PORT); None: a local Ray started here.
        cpus: CPUs of the local Ray (None: all of this machine's).
        cpus_per_trial: CPUs Ray reserves for each trial (and its D_M collection).
        progress: a progress bar over the trials, with an ETA.
        notify: receives one line per trial that did not finish (and, without the bar, per trial).

    Returns:
        sweep.json's content (``sadp_mf.aggregate.aggregate``).
    """
    notify = notify or (lambda msg: None)
    out = Path(out).resolve()  # the workers may not share the driver's working directory
    check_address(address, cpus)
    if cpus_per_trial <= 0:
        raise UserError(f"--cpus-per-trial {cpus_per_trial:g}: must be > 0")
    prepare_dir(out, plan, resume, notify)
    records = read_records(out, plan)
    todo = [t for t in plan.trials if (records[t.id] or {}).get("status") not in KEPT]
    if todo:
        _run(plan, out, todo, address, cpus, cpus_per_trial, progress, notify)
    result = aggregate(plan.to_json(), read_records(out, plan))
    write_report(result, out)
    return result


def _run(plan, out, todo, address, cpus, cpus_per_trial, progress, notify) -> None:
    ray, owned = _connect(address, cpus)
    try:
        have = float(ray.cluster_resources().get("CPU", 0))
        if cpus_per_trial > have:
            raise UserError(
                f"--cpus-per-trial {cpus_per_trial:g}: the Ray cluster has {have:g} CPUs; continue the sweep with "
                "--resume and a smaller --cpus-per-trial"
            )
        opts = {"num_cpus": cpus_per_trial, "max_retries": 0}  # a killed trial is recorded, not retried blindly
        collect = ray.remote(_collect_task).options(**opts)
        trial_task = ray.remote(_trial_task).options(**opts)
        groups = plan.data_groups()
        data: dict[str, object] = {}
        for key in dict.fromkeys(t.setting.data_key for t in todo if t.setting.data_key is not None):
            data[key] = collect.remote(groups[key], str(out / DATA_DIR / key))
        threads = max(1, int(cpus_per_trial))
        pending = {}
        for t in todo:
            ref = data.get(t.setting.data_key) if t.setting.data_key else None
            args = (t.id, t.resolved, str(out), ref, plan.verify_states, plan.verify_optimality, threads)
            pending[trial_task.remote(*args)] = (t, ref)
        total = len(plan.trials)
        bar = tqdm(total=total, initial=total - len(todo), desc="sweep", unit="trial", disable=not progress)
        tell = bar.write if progress else notify
        n_done = total - len(todo)
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    t, data_ref = pending.pop(ref)
                    try:
                        rec = ray.get(ref)
                    except ray.exceptions.RayError:
                        rec = failure_record(ray, ref, t, data_ref)
                    _write_record(out, rec)
                    bar.update(1)
                    n_done += 1
                    if rec["status"] != "finished":
                        tell(f"[{n_done}/{total}] {t.id}: {rec['status']}: {rec['reason']}")
                    elif not progress:
                        tell(f"[{n_done}/{total}] {t.id}: finished in {rec['seconds']:.1f} s")
        finally:
            bar.close()
    finally:  # interrupted, the trials still running stop with their Ray (local) or their job (a cluster's)
        if owned:
            ray.shutdown()
