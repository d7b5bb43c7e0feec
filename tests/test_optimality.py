"""The optimality gap over initial states (sadp_mf/optimality.py): references, cache, report, symmetry."""

import json
import time

import numpy as np
import pytest

from sadp_mf.baselines.mpc import reference_optimum
from sadp_mf.config import load_config
from sadp_mf.lqr import discounted_lqr
from sadp_mf.optimality import (
    draw_states,
    odd_error,
    optimality_report,
    origin_gain,
    plot_gap_map,
    public,
    reference_costs,
    reference_key,
)
from sadp_mf.plants import auv_model

from .conftest import SMOKE


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("SADP_MF_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def lqr_policy(cfg):
    """The clipped discounted LQR of eq. (67)'s linear part: u = -K x. (B, 2) -> (B, 1)."""
    A, B, _ = auv_model.linearisation()
    _, K = discounted_lqr(A, B, np.diag(cfg.problem.Q), np.diag(cfg.problem.R), cfg.problem.gamma)
    bound = cfg.problem.input_bound[0]
    return K, lambda x: np.clip(-np.atleast_2d(x) @ K.T, -bound, bound)


def test_references_are_cached_per_state_and_keyed_by_the_problem(cache):
    cfg = load_config(SMOKE)
    x = np.array([[0.3, -0.3], [0.1, 0.05], [-0.2, 0.1]])
    t0 = time.perf_counter()
    first, ok = reference_costs(cfg, x, 100)
    cold = time.perf_counter() - t0
    assert ok.all() and np.all(first > 0)
    t0 = time.perf_counter()
    again, _ = reference_costs(cfg, x[::-1], 100)  # the same states in another order: all from the cache
    assert time.perf_counter() - t0 < 0.2 * cold
    np.testing.assert_array_equal(again, first[::-1])
    # the optimum from x0 is the compare's reference (the same NLP), and a cheaper input makes it cheaper
    assert first[0] == pytest.approx(reference_optimum(cfg, horizon=100)["discounted_cost"], rel=1e-9)
    other = load_config(SMOKE, ["problem.R=[0.5]"])
    assert reference_key(other, 100) != reference_key(cfg, 100)
    assert reference_key(cfg, 101) != reference_key(cfg, 100)
    heavier = load_config(SMOKE, ["plant.overrides.added_mass_scale=1.1"])
    assert reference_key(heavier, 100) != reference_key(cfg, 100)
    cheaper, _ = reference_costs(other, x, 100)
    assert np.all(cheaper < first)
    assert len(list(cache.glob("optimum-*.npz"))) == 2


def test_gain_and_odd_symmetry_of_known_laws():
    K = np.array([[0.3, 0.9]])
    assert origin_gain(lambda x: -np.atleast_2d(x) @ K.T) == pytest.approx([0.3, 0.9], rel=1e-9)
    x = np.random.default_rng(0).uniform(-0.3, 0.3, (50, 2))
    assert odd_error(lambda x: np.tanh(x @ K.T), x) == pytest.approx(0.0, abs=1e-15)
    assert odd_error(lambda x: np.tanh(x @ K.T) + 0.05, x) > 0.1


def test_report_of_the_lqr_law_against_each_states_optimum(cache, tmp_path):
    """The clipped LQR ignores the box: from states near the kernel's edge it leaves the box (counted, not
    averaged), elsewhere it costs at least the optimum (gap >= -1e-3: the NLP is the plant's optimum)."""
    cfg = load_config(SMOKE)
    K, policy = lqr_policy(cfg)
    rep = optimality_report(cfg, policy, 24, steps=120, kernel_cache=tmp_path)
    assert rep["states"] == 24 and rep["unsolved"] == 0
    assert rep["gap_min"] >= -1e-3 and rep["gap_mean"] >= rep["gap_min"] and rep["gap_max"] >= rep["gap_p90"]
    assert rep["gain_at_origin"] == pytest.approx(K[0].tolist(), rel=1e-6)
    assert rep["odd_error"] == pytest.approx(0.0, abs=1e-12)
    worst = rep["worst"][0]
    assert worst["gap"] == pytest.approx(rep["gap_max"]) and worst["cost"] / worst["optimum"] - 1 == pytest.approx(
        worst["gap"]
    )
    # the states are a prefix of one draw in the kernel, so a smaller report reuses the larger one's references
    states, _ = draw_states(cfg, 5000, cache_in=tmp_path)  # beyond one chunk of the draw
    for n in (5, 4096):
        np.testing.assert_array_equal(draw_states(cfg, n, cache_in=tmp_path)[0], states[:n])
    json.dumps(public(rep))  # the report without its arrays is JSON
    assert plot_gap_map(rep, tmp_path / "gap.png").stat().st_size > 1000


def test_an_odd_policy_costs_the_same_from_a_state_and_its_mirror_image():
    """The plant is odd, f(-x, -u) = -f(x, u), and U is even: an odd law's closed loops from x and -x mirror each
    other, so their costs agree; a law that is not odd breaks it."""
    import torch

    from sadp_mf.config import DisturbanceSpec
    from sadp_mf.data.disturbance import make_process
    from sadp_mf.evaluate import closed_loop
    from sadp_mf.nets import Actor
    from sadp_mf.plants.auv import make_plant

    cfg = load_config(SMOKE)
    torch.manual_seed(0)
    odd = Actor(torch.tensor([0.348, 0.348]), torch.tensor([0.79]), [16], "relu", odd=True).double()
    x = np.random.default_rng(1).uniform(-0.2, 0.2, (16, 2))

    def costs(policy):
        plant = make_plant(cfg)
        try:
            traj = closed_loop(
                plant,
                policy,
                np.concatenate([x, -x]),
                60,
                problem=cfg.problem,
                disturbance=make_process(DisturbanceSpec(kind="none"), None),
                rng=np.random.default_rng(0),
            )
        finally:
            plant.close()
        J = (traj.U * cfg.problem.gamma ** np.arange(60)).sum(1)
        return J[:16], J[16:]

    with torch.no_grad():
        a, b = costs(lambda s: odd(torch.as_tensor(s)).numpy())
    np.testing.assert_allclose(a, b, rtol=1e-9)
    K, lqr = lqr_policy(cfg)
    a, b = costs(lambda s: lqr(s) + 0.05)  # an offset breaks the symmetry
    assert np.abs(a / b - 1).max() > 1e-3


def test_a_policy_asking_beyond_the_input_bound_is_a_violation_though_the_actuator_clips_it():
    from sadp_mf.config import DisturbanceSpec
    from sadp_mf.data.disturbance import make_process
    from sadp_mf.evaluate import closed_loop, violations
    from sadp_mf.plants.auv import make_plant

    cfg = load_config(SMOKE)
    plant = make_plant(cfg)
    try:
        traj = closed_loop(
            plant,
            lambda s: np.full((s.shape[0], 1), 2.0),
            np.zeros((2, 2)),
            3,
            problem=cfg.problem,
            disturbance=make_process(DisturbanceSpec(kind="none"), None),
            rng=np.random.default_rng(0),
        )
    finally:
        plant.close()
    assert np.abs(traj.inputs).max() <= cfg.problem.input_bound[0]  # applied: clipped
    assert violations(traj, cfg.problem).tolist() == [3, 3]  # but asked for beyond the bound at every step
