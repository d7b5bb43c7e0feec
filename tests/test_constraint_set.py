"""The constraint set (sadp/constraint_set.py): each constraint state's bound against hand-computed values, the
admission, the pool and the states the J_c fit samples."""

from __future__ import annotations

import pytest
import torch

from sadp_mf.config import Config, ProblemConfig
from sadp_mf.errors import UserError
from sadp_mf.problem import make_box
from sadp_mf.sadp.constraint_set import BoundRule, PoolSpec, admit, bounds, draw_pool, fit_picks, robust


def t(*v: float) -> torch.Tensor:
    return torch.tensor(v, dtype=torch.float64)


def test_without_the_ratchet_every_bound_is_the_tolerance():
    rule = BoundRule(tolerance=-0.02, ratchet=False, slack=0.002)
    assert not rule.reads_current and not rule.reads_rollouts
    b = bounds(rule, t(-0.5, 0.0, 0.3))  # the initial J_c gives the shape only; no J_c now is read
    assert torch.equal(b, t(-0.02, -0.02, -0.02))
    assert bounds(BoundRule(-0.02), t()).shape == (0,)  # no constraint states: nothing to bound


def test_the_ratchet_holds_a_state_above_the_tolerance_at_its_current_safe_cost_plus_the_slack():
    rule = BoundRule(tolerance=-0.02, slack=0.002)
    assert rule.reads_current and not rule.reads_rollouts
    now = t(-0.05, -0.02, 0.01)  # below, at, above the tolerance
    b = bounds(rule, initial=t(-0.1, -0.1, -0.1), now=now)
    assert torch.allclose(b, t(-0.02, -0.02, 0.012), rtol=0, atol=1e-15)
    assert torch.equal(bounds(BoundRule(-0.02), t(0.0), t(0.01)), t(0.01))  # no slack: held where it is


def test_the_ceiling_on_the_current_safe_cost_stops_the_slack_and_never_pushes_down():
    rule = BoundRule(tolerance=-0.02, slack=0.002, ceiling=0.0)
    initial = t(-0.03, 0.0, 0.005)  # ceilings max(initial, tolerance) + 0: -0.02, 0.0, 0.005
    now = t(-0.01, -0.001, 0.02)  # all above the tolerance: room -0.01, 0.001, -0.015
    b = bounds(rule, initial, now)
    assert torch.allclose(b, t(-0.01, 0.0, 0.02), rtol=0, atol=1e-15)  # held, risen by the room, held


def test_the_ceiling_by_rollouts_pushes_a_state_above_it_back_by_at_most_the_slack():
    rule = BoundRule(tolerance=-0.02, slack=0.002, ceiling=0.0, ceiling_by="rollouts")
    assert rule.reads_rollouts
    initial = t(-0.03, 0.0, 0.005, -0.05)  # ceilings -0.02, 0.0, 0.005, -0.02
    rollouts = t(-0.03, 0.004, 0.001, -0.019)  # room 0.01, -0.004, 0.004, -0.001
    now = t(-0.01, -0.001, -0.03, -0.025)
    b = bounds(rule, initial, now, rollouts)
    # 0: above the tolerance, room for the whole slack; 1: above its ceiling by the rollouts, pushed down by the
    # slack; 2: below the tolerance, room left: the tolerance; 3: below the tolerance, yet over its ceiling by the
    # rollouts: pushed below the tolerance by its excess
    assert torch.allclose(b, t(-0.008, -0.003, -0.02, -0.026), rtol=0, atol=1e-15)


def test_admission_keeps_the_states_at_or_below_the_level_with_their_safe_cost():
    pool = t(0.1, 0.2, 0.3, 0.4).reshape(4, 1)
    states, initial = admit(pool, t(-0.1, 0.03, 0.02, -0.5), 0.02)
    assert torch.equal(states, t(0.1, 0.3, 0.4).reshape(3, 1)) and torch.equal(initial, t(-0.1, 0.02, -0.5))


def test_robust_is_the_max_over_the_adversaries_per_state():
    jc = t(1.0, -2.0, 3.0, 0.0, 5.0, -1.0)  # two adversaries, three states, adversary-major
    assert torch.equal(robust(jc, 3), t(1.0, 5.0, 3.0))


def test_the_fit_samples_the_states_nearest_their_bound_first():
    margin = t(-0.3, 0.0, -0.1, 0.2, -0.2)
    pick = fit_picks(5, margin, 8, 0.25, torch.Generator().manual_seed(0))
    uniform = torch.randint(5, (8,), generator=torch.Generator().manual_seed(0))
    assert pick[:2].tolist() == [3, 1] and torch.equal(pick[2:], uniform[2:])
    assert torch.equal(fit_picks(5, None, 8, 0.25, torch.Generator().manual_seed(0)), uniform)  # no PIM yet


def _spec(**kw) -> PoolSpec:
    cfg = Config()
    return PoolSpec.from_config(cfg.training.model_copy(update=kw), cfg.problem)


def test_the_pool_takes_its_share_from_the_boundary_layer():
    box = make_box(ProblemConfig())
    x = (torch.rand(5000, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * 2 - 1) * 0.348
    spec = _spec(constraint_pool=400, pool_edge_fraction=0.5, pool_edge_width=0.05)
    pool = draw_pool(x, box, torch.Generator().manual_seed(0), spec)
    assert pool.shape == (400, 2) and torch.unique(pool, dim=0).shape[0] == 400
    assert int((box.h(pool) > -0.05).sum()) >= 200  # 200 from the layer, the rest uniform (some in it too)


def test_the_pool_over_omega_is_uniform_in_omega_and_the_box():
    box = make_box(ProblemConfig())
    spec = _spec(constraint_pool=1000, pool_states="omega")
    pool = draw_pool(torch.zeros(10, 2, dtype=torch.float64), box, torch.Generator().manual_seed(0), spec)
    assert pool.shape == (1000, 2) and bool((box.h(pool) <= 0).all())
    with pytest.raises(UserError, match="do not overlap"):
        far = PoolSpec(10, "omega", 0.0, 0.05, (0.5, 0.5), (0.6, 0.6))
        draw_pool(torch.zeros(10, 2, dtype=torch.float64), box, torch.Generator(), far)
