"""How accurate is the model-free J_c network's fit for what it costs? A diagnostic of a finished model-free run.

Along the run's own policy sequence (``DIR/iterates/policy_000..``), a fresh J_c network is fitted as the learner
fits it: the warm-up fit on the initial policy, then one fit per PI iteration on the tuples of ``SADP._jc_inputs``
with targets from the learned model's rollouts (``constraint_fit.constraint_targets``). After each of the last
20 fits its J_c at the run's constraint states (the policy's own action, max over the adversaries) is compared
with the rollouts' J_c; the figures are means over those 20 fits, for the states within 0.1 of the box's edge
(J_c > -0.1), where the constraint is decided. A negative error is an under-estimate, the unsafe side.

    python benchmarks/jc_fit.py runs/final_model_free value:300x1024 value:300x256 sequence:300x1024@5e-3

Each case is HEAD:STEPSxROWS[@LR][/W,W] (head value or sequence, Adam steps per fit, rows per step, learning
rate, default the run's constraint.lr; hidden widths, default the run's networks.constraint). Prints per case
the regression's seconds per fit and the near-edge mean absolute error and 1st / 0.1st percentiles.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from direct_optimum import load_learner
from safetensors.numpy import load_file

from sadp_mf.sadp.algorithm import DTYPE, constraint_cost_net
from sadp_mf.sadp.constraint_set import robust
from sadp_mf.sadp.pev import fit_constraint_cost, minibatches


def set_iterate(learner, path: Path) -> None:
    """Load an exported iterate (W0, b0, W1, b1, ...: the centring already folded in, and idempotent) into the
    learner's actor."""
    t = load_file(str(path))
    linears = [m for m in learner.actor.net if isinstance(m, torch.nn.Linear)]
    with torch.no_grad():
        for k, lin in enumerate(linears):
            lin.weight.copy_(torch.from_numpy(t[f"W{k}"]))
            lin.bias.copy_(torch.from_numpy(t[f"b{k}"]))


def fit_once(learner, net, opt, steps: int, rows: int) -> float:
    """One fit as the learner does it, on fresh tuples; returns the regression's seconds."""
    xc, uc, _ = learner._jc_inputs(learner.rb.sample()["x"].to(DTYPE), steps)
    croll, target = learner.jc_fit.targets(xc, uc)
    batches = minibatches(target.shape[0], steps, rows, learner.gen)
    t0 = time.perf_counter()
    fit_constraint_cost(net, opt, croll, target, batches=batches)
    return time.perf_counter() - t0


@torch.no_grad()
def near_edge_error(learner, net) -> tuple[float, float, float]:
    """(mean abs, 1st, 0.1st percentile) of J_c_net - J_c_rollouts at the constraint states with J_c > -0.1."""
    x = learner.cstates
    u = learner.actor(x)
    _, target = learner.jc_fit.targets(x, u)
    target = robust(target, x.shape[0])
    advs = learner._adversaries(learner.actor)
    pred = torch.stack([net(x, u, a(x)) for a in advs]).amax(0).to(target.dtype)
    e = (pred - target)[target > -0.1]
    return float(e.abs().mean()), float(torch.quantile(e, 0.01)), float(torch.quantile(e, 0.001))


def parse_case(case: str) -> tuple[str, int, int, float | None, list[int] | None]:
    """HEAD:STEPSxROWS[@LR][/W,W] -> (head, steps, rows, lr or None, hidden widths or None)."""
    try:
        spec, _, widths = case.partition("/")
        head, rest = spec.split(":")
        size, _, lr = rest.partition("@")
        steps, rows = (int(v) for v in size.split("x"))
        hidden = [int(w) for w in widths.split(",")] if widths else None
        if head not in ("value", "sequence") or min(steps, rows, *(hidden or [1])) < 1 or (lr and not float(lr) > 0):
            raise ValueError
        return head, steps, rows, float(lr) if lr else None, hidden
    except ValueError:
        raise SystemExit(
            f"jc_fit.py: case {case!r}: expected HEAD:STEPSxROWS[@LR][/W,W], HEAD value or sequence, "
            "positive numbers (e.g. value:300x1024@2e-3/32,32)"
        ) from None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("cases", nargs="+", help="HEAD:STEPSxROWS[@LR][/W,W], e.g. value:300x1024 sequence:300x1024@5e-3")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg, learner = load_learner(args.run, select=False)  # it sets each iterate's actor itself
    if cfg.mode != "model_free":
        raise SystemExit(f"{args.run}: a model-free run is needed (the model-based mode fits no J_c network)")
    iterates = sorted((args.run / "iterates").glob("policy_*.safetensors"))
    if len(iterates) < 21:
        raise SystemExit(f"{args.run}: needs >= 21 saved iterates, found {len(iterates)}")
    c = cfg.constraint
    cases = [(case, parse_case(case)) for case in args.cases]  # all checked before the first fit
    for case, (head, steps, rows, lr, hidden) in cases:
        net_cfg = cfg
        if hidden:  # another hidden size of the J_c network
            net_cfg = cfg.model_copy(update={"networks": cfg.networks.model_copy(update={"constraint": hidden})})
        torch.manual_seed(0)
        net = constraint_cost_net(net_cfg.constraint, net_cfg.networks, learner.jc_net.scale, learner.box, head)
        opt = torch.optim.Adam(net.parameters(), lr=lr or c.lr, fused=True)
        learner.gen.manual_seed(0)
        set_iterate(learner, iterates[0])
        fit_once(learner, net, opt, c.warmup_steps, rows)
        seconds, errors = 0.0, []
        for k, path in enumerate(iterates[:-1]):  # the policy each PI iteration's fit saw
            set_iterate(learner, path)
            seconds += fit_once(learner, net, opt, steps, rows)
            if k >= len(iterates) - 21:
                errors.append(near_edge_error(learner, net))
        mae, p1, p01 = (sum(e[i] for e in errors) / len(errors) for i in range(3))
        print(
            f"{case:28s} regression {seconds / (len(iterates) - 1):.3f} s per fit; near the edge: mean abs "
            f"{mae:.4f}, 1st percentile {p1:+.4f}, 0.1st {p01:+.4f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
