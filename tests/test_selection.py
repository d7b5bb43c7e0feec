"""The selection of the returned iterate (sadp/selection.py): the prediction from x0 and the screen against plain
loops through a linear model, and which candidate is kept and loaded."""

from __future__ import annotations

import math

import torch
from torch import nn

from sadp_mf.config import ProblemConfig
from sadp_mf.problem import make_box, make_utility
from sadp_mf.sadp.rollout import ModelSource
from sadp_mf.sadp.selection import Selection, predicted_cost, predicted_costs, screen_max_h, state_score

DT = torch.float64
W_BOUND = torch.tensor([0.05], dtype=DT)


class Linear(nn.Module):
    """x' = A x + B u + E w."""

    def forward(self, x, u, w):
        A = torch.tensor([[1.0, 0.2], [0.0, 0.9]], dtype=DT)
        return x @ A.T + u * torch.tensor([0.0, 0.1], dtype=DT) + w * torch.tensor([0.0, 0.5], dtype=DT)


def gain_actor(k1: float, k2: float) -> nn.Module:
    actor = nn.Linear(2, 1, bias=False).to(DT)
    with torch.no_grad():
        actor.weight.copy_(torch.tensor([[-k1, -k2]], dtype=DT))
    return actor


def test_the_prediction_from_x0_is_the_discounted_nominal_cost_of_the_models_loop():
    problem = ProblemConfig()
    model, actor, utility, box = Linear(), gain_actor(1.0, 2.0), make_utility(problem), make_box(problem)
    x0 = torch.tensor([[0.3, -0.3]], dtype=DT)
    cost, max_h = predicted_cost(ModelSource(model), actor, utility, box, W_BOUND, x0, 40, 0.95)
    x, zero, want, want_h = x0, torch.zeros(1, 1, dtype=DT), 0.0, -math.inf
    with torch.no_grad():
        for step in range(40):
            u = actor(x)
            want += 0.95**step * float(utility(x, u, zero))
            x = model(x, u, zero)
            want_h = max(want_h, float(box.h(x)))
    assert abs(cost - want) < 1e-12 and abs(max_h - want_h) < 1e-15


def test_the_screen_is_the_worst_h_under_either_held_extreme():
    box, model, actor = make_box(ProblemConfig()), Linear(), gain_actor(0.0, 0.0)
    x = torch.tensor([[0.0, 0.0], [0.3, 0.0]], dtype=DT)
    worst = torch.full((2,), -math.inf, dtype=DT)
    with torch.no_grad():
        for w in (0.05, -0.05):
            z, W = x.clone(), torch.full((2, 1), w, dtype=DT)
            for _ in range(6):
                z = model(z, actor(z), W)
                worst = torch.maximum(worst, box.h(z))
    assert torch.allclose(screen_max_h(ModelSource(model), actor, box, W_BOUND, x, 6), worst, rtol=0, atol=1e-15)


def _selection(by_cost: bool = True) -> tuple[Selection, nn.Module, nn.Module]:
    actor, disturbance = gain_actor(0.0, 0.0), gain_actor(0.0, 0.0)
    return Selection(actor, disturbance, by_cost=by_cost), actor, disturbance


def _set(net: nn.Module, value: float) -> None:
    with torch.no_grad():
        net.weight.fill_(value)


def test_the_cheapest_admissible_iterate_is_loaded_with_its_disturbance_player():
    sel, actor, disturbance = _selection()
    # (score, predicted max h, PIM violation) of iterations 0..5; 5 is the last
    script = [(3.0, -0.1, 0.0), (1.0, 0.01, 0.0), (0.5, -0.1, 1e-3), (math.nan, -0.1, 0.0), (2.0, -0.1, 0.0)]
    for i, (cost, max_h, violation) in enumerate([*script, (2.5, -0.1, 0.0)]):
        _set(actor, i)
        _set(disturbance, 10 * i)
        sel.consider(i, cost, max_h, violation)
    assert [c["iteration"] for c in sel.candidates] == [0, 2, 4, 5]  # out of the box, nan: not kept
    assert sel.select(lambda x: torch.zeros(0)) == 4  # 2 is less feasible than the last; no screen states
    assert float(actor.weight[0, 0]) == 4.0 and float(disturbance.weight[0, 0]) == 40.0
    assert sel.screened == []
    _set(actor, 6)
    sel.consider(6, 2.5, -0.1, 2e-3)  # a last iterate above its bounds by more than 2's: 2 is no less feasible
    assert sel.select(lambda x: torch.zeros(0)) == 2 and float(actor.weight[0, 0]) == 2.0
    _set(actor, 7)
    sel.consider(7, 0.1, -0.1, 1e-2)  # the cheapest, but no candidate is less feasible: the last stays the pick
    assert sel.select(lambda x: torch.zeros(0)) == 7


def test_the_screen_passes_over_a_cheaper_iterate_that_loses_a_state_and_falls_back_to_the_fewest_lost():
    sel, actor, _ = _selection()
    sel.screen_states = torch.zeros(3, 2, dtype=DT)
    for i, cost in enumerate([2.0, 1.0, 1.5]):
        _set(actor, i)
        sel.consider(i, cost, -0.1)
    lost = {0.0: 0, 1.0: 2, 2.0: 1}  # states each iterate loses, by its actor's weight

    def max_h(x):
        k = lost[float(actor.weight[0, 0])]
        return torch.tensor([0.1] * k + [-0.1] * (x.shape[0] - k), dtype=DT)

    assert sel.select(max_h) == 0  # the cheapest keeping every state, screened cheapest first
    assert [(r["iteration"], r["lost"]) for r in sel.screened] == [(1, 2), (2, 1), (0, 0)]
    sel.candidates = sel.candidates[1:]  # none keeps them all: the one that loses the fewest
    assert sel.select(max_h) == 2 and float(actor.weight[0, 0]) == 2.0 and "fallback" in sel.screened[-1]


def test_select_last_keeps_nothing_and_leaves_the_last_iterate():
    sel, actor, _ = _selection(by_cost=False)
    _set(actor, 7.0)
    sel.consider(1, 1.0, -0.1)
    assert sel.candidates == [] and sel.select(lambda x: x) is None and float(actor.weight[0, 0]) == 7.0


def test_the_batched_predictions_are_each_states_own_and_the_score_is_their_mean_ratio():
    """predicted_costs from B states is predicted_cost from each; state_score is mean_k J_i(x_k) / J_0(x_k)."""
    problem = ProblemConfig()
    model, utility, box = Linear(), make_utility(problem), make_box(problem)
    x = torch.tensor([[0.3, -0.3], [0.0, 0.2], [-0.1, 0.05]], dtype=DT)
    fast, slow = gain_actor(1.0, 2.0), gain_actor(0.3, 0.5)
    cost, max_h = predicted_costs(ModelSource(model), fast, utility, box, W_BOUND, x, 40, 0.95)
    for k in range(3):
        one = predicted_cost(ModelSource(model), fast, utility, box, W_BOUND, x[k : k + 1], 40, 0.95)
        assert abs(float(cost[k]) - one[0]) < 1e-12 and float(max_h[k]) == one[1]
    ref, _ = predicted_costs(ModelSource(model), slow, utility, box, W_BOUND, x, 40, 0.95)
    want = sum(float(cost[k]) / float(ref[k]) for k in range(3)) / 3
    assert abs(state_score(cost, ref) - want) < 1e-14 and state_score(ref, ref) == 1.0
    assert state_score(torch.ones(1, dtype=DT), torch.zeros(1, dtype=DT)) == 1e12  # a state at the origin: no nan
