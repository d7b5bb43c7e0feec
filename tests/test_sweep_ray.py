"""sadp-mf sweep on Ray: 2 seeds x 2 grid values across a two-node cluster on this machine (1 + 1 CPUs), a sweep on
its own local Ray (the default) killed midway and resumed on the cluster to the same aggregate, a dead worker
recorded as killed.

One Ray cluster serves the module (its workers, once they have imported torch and MuJoCo, serve every test: they
start and import while the killed sweep runs); the trials are smoke runs with tiny verifications.
"""

import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sadp_mf.aggregate import DETERMINISTIC
from sadp_mf.sweep import failure_record, run_sweep
from sadp_mf.sweep_plan import build_plan, parse_grid

from .conftest import SMOKE

ray = pytest.importorskip("ray")
pytestmark = pytest.mark.slow  # Ray and smoke trainings

SEEDS, GRID, VERIFY = "0-1", "pev.max_iters=2,3", ("8", "2")


def _plan():
    states, optimality = map(int, VERIFY)
    return build_plan([SMOKE], [0, 1], parse_grid([GRID]), verify_states=states, verify_optimality=optimality)


@pytest.fixture(scope="module")
def cluster():
    from ray.cluster_utils import Cluster

    small = {"num_cpus": 1, "object_store_memory": 100 * 2**20}
    c = Cluster(initialize_head=True, head_node_args={**small, "include_dashboard": False})
    c.add_node(**small)
    ray.init(address=c.address, log_to_driver=False, logging_level=logging.WARNING)
    _start_workers()
    yield c
    ray.shutdown()
    c.shutdown()


def _start_workers() -> None:
    """A worker on each node of the cluster, started now and importing what a trial imports (torch, MuJoCo; about
    6 s each), not waited for: the killed sweep's own Ray runs meanwhile on the other CPU, and the sweeps of this
    process (the same Ray job) on the cluster find their workers started (an idle worker is kept, one per CPU)."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    @ray.remote(num_cpus=1, max_retries=0)
    def start():
        import sadp_mf.trial  # noqa: F401

    for node in ray.nodes():
        start.options(scheduling_strategy=NodeAffinitySchedulingStrategy(node["NodeID"], soft=False)).remote()


def _midway(out):
    """The runs of ``out`` past their first PI iteration and not finished, once some trial has its record."""
    if not list(out.glob("trials/*/trial.json")):
        return []
    runs = out.glob("trials/*/run")
    return [d for d in runs if (d / "iterates/policy_001.safetensors").is_file() and not (d / "metrics.json").is_file()]


def _kill_session(sid: int) -> None:
    """kill -9 every process of the session ``sid``: the sweep, its Ray and Ray's workers (each worker is a
    process group of its own: a group's kill leaves it to finish its trial before it notices). The sweep (the
    session's leader) first: a worker killed before it would be recorded as killed by it (pids wrap around, so
    /proc's order is not the order they were started in), and --resume runs a killed trial again."""
    with contextlib.suppress(ProcessLookupError):  # it ended on its own: the caller says so
        os.kill(sid, signal.SIGKILL)
    for pid in (int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit()):
        try:
            if os.getsid(pid) == sid:
                os.kill(pid, signal.SIGKILL)
        except OSError:  # gone meanwhile
            pass


@pytest.fixture(scope="module")
def killed(request, tmp_path_factory):
    """``sadp-mf sweep --cpus 1`` on its default, a local Ray (with 1 CPU) started by the command (not the module's
    cluster, though this process is connected to it), killed with that Ray (kill -9 of its session) once a
    trial has finished and the next is in the middle of its training: (its directory, the runs left midway, the
    records left {path: text}). One CPU: one worker to start, the trials one after the other (the first finished
    and the second midway as with two CPUs, with half the work), the other CPU for the cluster's workers.

    It starts before the module's cluster, which starts meanwhile (the sweep reaches its second trial well after;
    should it be further on, a later trial is the one caught midway). It runs before the uninterrupted sweep, so
    that the resume here finds this process's workers started (Ray stops the idle workers beyond one per CPU while
    another job runs: they would import torch again)."""
    out = tmp_path_factory.mktemp("killed") / "s"
    cmd = [sys.executable, "-m", "sadp_mf.cli", "sweep", str(SMOKE), "--seeds", SEEDS, "--grid", GRID, "--cpus", "1"]
    cmd += ["--verify-states", VERIFY[0], "--verify-optimality", VERIFY[1], "--out", str(out)]
    err = (out.parent / "stderr").open("w+")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
    try:
        request.getfixturevalue("cluster")
        deadline, midway = time.time() + 240, []
        while time.time() < deadline and proc.poll() is None and not midway:
            midway = _midway(out)
            time.sleep(0.01)
        alive = proc.poll() is None
    finally:
        _kill_session(proc.pid)
        proc.wait()
    assert alive and midway, f"the sweep ended before it could be killed midway: {err.seek(0) or err.read()[-2000:]}"
    kept = {p: p.read_text() for p in out.glob("trials/*/trial.json")}
    assert 1 <= len(kept) < 4
    assert all(json.loads(text)["status"] == "finished" for text in kept.values()), kept  # resumed as they are
    ours = {n["NodeID"] for n in ray.nodes()}
    assert all(json.loads(text)["node"] not in ours for text in kept.values())  # its own Ray, not the cluster
    return out, midway, kept


@pytest.fixture(scope="module")
def uninterrupted(killed, cluster, tmp_path_factory):  # killed first: it starts before the cluster
    out = tmp_path_factory.mktemp("sweep") / "s"
    return out, run_sweep(_plan(), out)


def _deterministic(result):
    return [{k: s["metrics"][k]["values"] for k in DETERMINISTIC} for s in result["settings"]]


def test_two_seeds_two_grid_values_across_two_nodes_finish_and_aggregate(uninterrupted):
    out, result = uninterrupted
    assert result["counts"]["finished"] == result["counts"]["trials"] == 4
    for s in result["settings"]:
        for key, stat in s["metrics"].items():
            assert stat["n"] == 2 and stat["low"] <= stat["mean"] <= stat["high"], (s["setting"], key)
    assert all((out / name).is_file() for name in ("sweep.json", "sweep.md", "sweep.png"))
    assert json.loads((out / "sweep.json").read_text()) == result
    (data,) = (out / "data").iterdir()  # D_M collected once, by one task, for all four trials
    records = [json.loads(p.read_text()) for p in sorted(out.glob("trials/*/trial.json"))]
    assert len({r["node"] for r in records}) == 2  # the trials ran on both nodes
    for r in records:
        run = out / "trials" / r["id"] / "run"
        assert (run / "metrics.json").is_file() and not (run / "buffer.h5").exists()
        assert f"buffer: {data / 'buffer.h5'}" in (run / "config.yaml").read_text()
        assert "finished:" in (out / "trials" / r["id"] / "trial.log").read_text()


def test_a_killed_sweep_resumes_to_the_same_aggregate(killed, uninterrupted):
    out, midway, kept = killed
    result = run_sweep(_plan(), out, resume=True)
    assert result["counts"]["finished"] == 4
    assert all(p.read_text() == text for p, text in kept.items())  # the finished trials kept as they were
    assert f"{midway[0]}: resumed" in (midway[0].parent / "trial.log").read_text()  # from its checkpoint
    assert _deterministic(result) == _deterministic(uninterrupted[1])


def test_a_trial_whose_worker_dies_is_recorded_as_killed(cluster):
    trial = _plan().trials[0]

    @ray.remote(max_retries=0)
    def dies():
        os.kill(os.getpid(), signal.SIGKILL)

    @ray.remote(max_retries=0)
    def raises():
        raise ValueError("no plant")

    @ray.remote(max_retries=0)
    def trains(buffer):
        return buffer

    killed = failure_record(ray, dies.remote(), trial, None)
    assert killed["status"] == "killed" and killed["id"] == trial.id and "Error" in killed["reason"]
    data = raises.remote()
    failed = failure_record(ray, trains.remote(data), trial, data)
    assert failed["status"] == "failed" and failed["reason"] == "D_M collection failed: ValueError: no plant"
    own = failure_record(ray, raises.remote(), trial, trains.remote("buffer.h5"))
    assert own["reason"] == "its task failed: ValueError: no plant"
