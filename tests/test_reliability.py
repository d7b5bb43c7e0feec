"""Crash safety: checkpoints after every PI iteration, resume after kill -9 to the same policy, determinism,
refused tampered checkpoints, divergence guard."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from sadp_mf.errors import UserError
from sadp_mf.sadp.checkpoint import CHECKPOINT, load_checkpoint
from sadp_mf.sadp.constraint_set import PoolSpec, draw_pool

from .conftest import SMOKE, cli_main, cli_run, smoke_learner

pytestmark = pytest.mark.slow  # trains smoke runs

PI = 5  # PI iterations of the runs here: the kill lands after iteration 2 and before the last (a window of 3)
SETS = ["--set", f"training.pi_iterations={PI}"]


def _same_policy(a, b):
    pa, pb = load_file(str(a / "policy.safetensors")), load_file(str(b / "policy.safetensors"))
    return pa.keys() == pb.keys() and all(np.array_equal(pa[k], pb[k]) for k in pa)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """``sadp-mf run smoke.yaml`` with PI iterations, in this process (the runs compared with it are in this
    process and in another one)."""
    out = tmp_path_factory.mktemp("ref") / "run"
    code, _, err = cli_run("run", SMOKE, "--out", out, *SETS)
    assert code == 0, err
    assert load_checkpoint(out)["iteration"] == PI  # not converged early: every iteration ran
    return out


def test_runs_are_deterministic(capsys, reference, tmp_path):
    out = tmp_path / "again"
    code, _, err = cli_main(capsys, "run", SMOKE, "--out", out, *SETS)
    assert code == 0, err
    assert _same_policy(reference, out)


def _iteration_when_changed(out, seen):
    """The checkpoint's PI iteration if DIR/checkpoint.pt was replaced since ``seen`` (its last stat), else None."""
    try:
        st = os.stat(out / CHECKPOINT)
    except FileNotFoundError:
        return None
    key = (st.st_ino, st.st_mtime_ns, st.st_size)
    if key == seen.get("key"):
        return None
    seen["key"] = key
    try:
        return load_checkpoint(out)["iteration"]
    except UserError:  # replaced again while it was read
        seen.clear()
        return None


def test_resume_after_kill_9_gives_the_same_policy(capsys, reference, tmp_path):
    # killed (in a process of its own) with the J_c fit in its worker process, resumed (in this process) without
    # it (a result-neutral key, left out of the config digest): the same policy as the reference, which never had it
    sets = [*SETS, "--set", "training.constraint_worker=true"]
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "sadp_mf.cli", "run", str(SMOKE), "--out", str(out), *sets]
    log = (tmp_path / "stderr").open("w+")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log)
    deadline, seen, it = time.time() + 300, {}, None
    try:  # kill it in the middle of training, after at least two PI iterations
        while time.time() < deadline and proc.poll() is None:
            it = _iteration_when_changed(out, seen)
            if it is not None and it >= 2:
                break
            time.sleep(0.01)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    log.seek(0)
    assert proc.returncode == -signal.SIGKILL, f"the run ended before it was killed: {log.read()[-2000:]}"
    it = load_checkpoint(out)["iteration"]
    assert 2 <= it < PI and not (out / "metrics.json").exists()  # killed in the middle of training
    code, _, err = cli_main(capsys, "run", SMOKE, "--out", out, "--resume", *SETS)
    assert code == 0, err
    assert _same_policy(reference, out)


def test_existing_run_is_not_overwritten_and_resume_needs_same_config(capsys, reference):
    before = (reference / "policy.safetensors").read_bytes()
    code, _, err = cli_main(capsys, "run", SMOKE, "--out", reference, *SETS)
    assert code == 2 and "--resume" in err and err.strip().count("\n") == 0, err
    code, _, err = cli_main(
        capsys, "run", SMOKE, "--out", reference, "--resume", "--set", f"training.pi_iterations={PI + 1}"
    )
    assert code == 2 and "config differs" in err and err.strip().count("\n") == 0, err
    assert (reference / "policy.safetensors").read_bytes() == before


def test_tampered_checkpoint_is_refused(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    torch.save({"format": "sadp-mf-checkpoint-1", "x": Evil()}, tmp_path / CHECKPOINT)
    with pytest.raises(UserError, match="unsafe checkpoint"):
        load_checkpoint(tmp_path)
    (tmp_path / CHECKPOINT).write_bytes(b"\x00" * 64)
    with pytest.raises(UserError, match="checkpoint"):
        load_checkpoint(tmp_path)


def test_nan_weights_stop_the_run_naming_the_iteration(smoke_cfg):
    from sadp_mf.data.collect import collect
    from sadp_mf.errors import DivergenceError
    from sadp_mf.plants.auv import make_plant
    from sadp_mf.run import make_dynamics
    from sadp_mf.sadp.algorithm import SADP

    data = collect(make_plant(smoke_cfg), smoke_cfg.data, np.random.default_rng(0), problem=smoke_cfg.problem)
    dyn, _ = make_dynamics(smoke_cfg, data, torch.Generator().manual_seed(0))
    sadp = SADP(smoke_cfg, data, dynamics=dyn)
    sadp.initialise()
    sadp.step()
    with torch.no_grad():
        sadp.critic.net[0].weight.fill_(float("nan"))
    with pytest.raises(DivergenceError, match="PI iteration 2"):
        sadp.step()


def test_exploding_pev_residual_stops_the_run():
    from sadp_mf.errors import DivergenceError

    sadp = smoke_learner(["pev.max_residual=1e-12"])
    with pytest.raises(DivergenceError, match="PI iteration 1: PEV residual"):
        sadp.step()


def test_repeated_infeasible_pim_steps_stop_the_run(monkeypatch):
    # every PIM reports an infeasible constraint it could not reduce: the run stops after max_infeasible of them
    from sadp_mf.errors import DivergenceError
    from sadp_mf.sadp import algorithm
    from sadp_mf.sadp.improvement import PIMLog

    sadp = smoke_learner(["pim.max_infeasible=2"])
    stuck = PIMLog("recovery", 0.0, 0.0, 1.0, 0.0, 1.0, 0.5, 0.0, 12, False, 1.0, 1.0, 0.5, 0.0, 1)
    monkeypatch.setattr(algorithm, "improve_policy", lambda *a, **k: stuck)
    sadp.step()  # one stalled step is tolerated
    with pytest.raises(DivergenceError, match="PI iteration 2: 2 infeasible PIM steps"):
        sadp.step()


def test_constraint_pool_takes_its_share_from_the_boundary_layer():
    sadp = smoke_learner(["training.constraint_pool=200", "training.pool_edge_fraction=0.25"])
    assert sadp.inside_states.shape[0] > 200
    pool = draw_pool(sadp.inside_states, sadp.box, sadp.gen, PoolSpec.from_config(sadp.cfg.training, sadp.cfg.problem))
    h = sadp.box.h(pool)
    assert pool.shape[0] == 200 and bool((h <= 0).all()) and torch.unique(pool, dim=0).shape[0] == 200
    layer = int((h > -0.05).sum())
    uniform_share = float((sadp.box.h(sadp.inside_states) > -0.05).float().mean())
    assert layer >= 50 and layer / 200 > uniform_share + 0.1  # 50 drawn from the layer, the rest uniform


def test_constraint_pool_drawn_uniformly_over_omega():
    sadp = smoke_learner(["training.constraint_pool=4000", "training.pool_states=omega"])
    pool = draw_pool(sadp.inside_states, sadp.box, sadp.gen, PoolSpec.from_config(sadp.cfg.training, sadp.cfg.problem))
    assert pool.shape[0] == 4000 and bool((sadp.box.h(pool) <= 0).all())
    high_r = float((pool[:, 1].abs() > 0.9 * 0.348).float().mean())
    assert abs(high_r - 0.1) < 0.02  # uniform: |r| > 0.9 b_r is a tenth of the box (binomial sd 0.005)
    buffer_high_r = float((sadp.inside_states[:, 1].abs() > 0.9 * 0.348).float().mean())
    assert buffer_high_r < 0.07  # where the buffer is thin (the damping pulls r back): the reason for the option
