"""The J_c fit in a worker process (training.constraint_worker): the same run bit for bit (the PIM then on the idle
worker's threads too), failures reported."""

import numpy as np
import pytest
import torch

from sadp_mf.config import load_config

from .conftest import SMOKE, smoke_learner

pytestmark = pytest.mark.slow  # trains smoke runs

WORKER_SETS = ["mode=model_free", "training.batch=256", "constraint.steps=40"]


def _state(sadp):
    nets = {k: {n: t.clone() for n, t in getattr(sadp, k).state_dict().items()} for k in ("actor", "jc_net")}
    rows = [{k: v for k, v in r.items() if k != "seconds"} for r in sadp.log]
    return nets, rows


@pytest.mark.parametrize("head", ["value", "sequence"])
def test_the_worker_gives_the_same_run_bit_for_bit(head):
    runs = {}
    for worker in (False, True):
        sets = [*WORKER_SETS, f"networks.constraint_head={head}", f"training.constraint_worker={str(worker).lower()}"]
        sadp = smoke_learner(sets)
        try:
            for _ in range(2):
                sadp.step()
            assert (sadp.worker is not None) == worker
            proc = sadp.worker._proc if worker else None
        finally:
            sadp.close()
        assert proc is None or not proc.is_alive()  # the worker process has exited
        runs[worker] = _state(sadp)
    (nets_a, rows_a), (nets_b, rows_b) = runs[False], runs[True]
    assert rows_a == rows_b  # J_c fit error, PIM case, c, predicted cost: every logged figure
    assert all(rows_a[i]["jc_fit_mae"] > 0 for i in range(2))  # a fit happened, in the worker for run b
    for k in nets_a:
        assert all(torch.equal(nets_a[k][n], nets_b[k][n]) for n in nets_a[k]), k


MC_SETS = ["training.targets=monte_carlo", "training.initial_gain=[[5.0, 10.0]]", "training.pool_states=omega",
           "training.constraint_pool=64", "returns.episodes=16", "returns.episode_steps=6",
           "returns.constraint_episodes=16", "constraint.n_c=8", "constraint.steps=40", "constraint.warmup_steps=40",
           "networks.constraint_head=sequence", "constraint.slope_weight=0.05", "returns.continuation_steps=3",
           "pim.method=lagrangian"]  # fmt: skip


def test_the_worker_gives_the_same_monte_carlo_run_bit_for_bit():
    """The Monte-Carlo-return mode's fit on the plant episodes' targets, in the worker while the value episodes
    and PEV run."""
    from sadp_mf.data.collect import collect
    from sadp_mf.plants.auv import make_plant
    from sadp_mf.sadp.algorithm import SADP

    runs = {}
    for worker in (False, True):
        on = str(worker).lower()  # borrow_worker_threads on in both: the same threads with or without the worker
        cfg = load_config(SMOKE, [*MC_SETS, f"training.constraint_worker={on}", "training.borrow_worker_threads=true"])
        plant = make_plant(cfg)
        data = collect(plant, cfg.data, np.random.default_rng(0), problem=cfg.problem)
        sadp = SADP(cfg, data, plant=plant)
        threads, pim, init = [], sadp._improve_policy, sadp._initial_policy_and_states
        sadp._improve_policy = lambda *a, t=threads, f=pim, **k: (t.append(torch.get_num_threads()), f(*a, **k))[1]
        sadp._initial_policy_and_states = lambda t=threads, f=init: (t.append(torch.get_num_threads()), f())[1]
        serial, plain = [], plant.serial
        plant.serial = lambda s=serial, f=plain: (s.append(1), f())[1]
        try:
            sadp.initialise()
            assert torch.get_num_threads() == 1  # given back
            sadp.step()
            assert (sadp.worker is not None) == worker
            assert len(serial) == worker  # the value episodes on one plant thread beside the worker's fit
            assert threads == [2, 2]  # the initialisation and the PIM on the idle worker's thread too, or on the
            # one it would take
        finally:
            sadp.close()
            plant.close()
        runs[worker] = _state(sadp)
    (nets_a, rows_a), (nets_b, rows_b) = runs[False], runs[True]
    assert rows_a == rows_b and rows_a[0]["jc_fit_mae"] > 0  # a fit happened, in the worker for run b
    for k in nets_a:
        assert all(torch.equal(nets_a[k][n], nets_b[k][n]) for n in nets_a[k]), k


def test_a_failing_fit_in_the_worker_is_reported_with_its_cause():
    sadp = smoke_learner([*WORKER_SETS, "training.constraint_worker=true"])
    try:
        x, u, batches = sadp._jc_inputs(sadp.rb.sample()["x"].double(), 3)
        sadp.worker.submit(sadp.jc_fit.job(x, u, batches + 10**9))  # indices past the targets' rows
        with pytest.raises(RuntimeError, match="J_c fit failed in the worker process(.|\n)*IndexError"):
            sadp.worker.result()
        sadp.worker.submit(sadp.jc_fit.job(x, u, batches))  # the worker goes on serving
        mae, _ = sadp.jc_fit.load(sadp.worker.result())
        assert mae > 0
        with pytest.raises(RuntimeError, match="no J_c fit was submitted"):
            sadp.worker.result()
        worker = sadp.worker
    finally:
        sadp.close()
    assert sadp.worker is None
    with pytest.raises(RuntimeError, match="J_c worker process is gone"):  # a closed worker says so
        worker.submit(sadp.jc_fit.job(x, u, batches))


def test_the_fits_minibatch_is_its_own_or_the_pevs():
    for sets, rows in ((["constraint.minibatch=64", "pev.minibatch=32"], 64), (["pev.minibatch=32"], 32)):
        sadp = smoke_learner([*WORKER_SETS, *sets])
        _, _, batches = sadp._jc_inputs(sadp.rb.sample()["x"].double(), 7)
        assert batches.shape == (7, rows)
