"""The model-free mode's dynamics model: an ensemble fitted to D_M only, with its held-out one-step error."""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch
from tensordict import TensorDict

from sadp_mf.config import DynamicsFitConfig, NetworksConfig
from sadp_mf.nets import DynamicsEnsemble


@dataclass(frozen=True)
class DynamicsReport:
    """Held-out one-step error of the learned model, per state component."""

    rmse: list[float]
    max_abs: list[float]
    train_transitions: int
    holdout_transitions: int
    seconds: float


def fit_dynamics(
    data: TensorDict, fit: DynamicsFitConfig, net: NetworksConfig, gen: torch.Generator
) -> tuple[DynamicsEnsemble, DynamicsReport]:
    """Fit x_{t+1} - x_t from (x_t, u_t, w_t) on D_M (MSE, Adam; the dynamics section's settings, the networks
    section's widths); report the error on a held-out split."""
    t0 = time.perf_counter()
    M = data.shape[0]
    perm = torch.randperm(M, generator=gen)
    n_hold = max(1, int(fit.holdout * M))
    hold, train = perm[:n_hold], perm[n_hold:]
    x, u, w, xn = data["x"], data["u"], data["w"], data["x_next"]
    dx = xn - x
    in_scale = torch.cat([x[train].abs().amax(0), u[train].abs().amax(0), w[train].abs().amax(0)]).clamp_min(1e-6)
    dx_scale = dx[train].std(0).clamp_min(1e-9)
    with torch.random.fork_rng():  # initial weights from the run's generator, global RNG untouched
        torch.manual_seed(int(torch.randint(2**31 - 1, (1,), generator=gen)))
        model = DynamicsEnsemble(in_scale, dx_scale, net.dynamics, net.dynamics_members)
        model = model.to(getattr(torch, net.dynamics_dtype))
    # the target in the model's precision (scaled by the float64 dx_scale: a float32 model's own copy is 1e-8
    # relatively off, far below the fit's error; float64 is bit-identical to the model's buffer)
    dx_scaled = (dx / dx_scale).to(model.dx_scale.dtype)
    opt = torch.optim.Adam(model.parameters(), lr=fit.lr, fused=True)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, fit.steps)
    E = net.dynamics_members
    for _ in range(fit.steps):
        idx = train[torch.randint(train.numel(), (E, min(fit.batch, train.numel())), generator=gen)]
        # every member sees its own minibatch (bootstrap-like diversity)
        pred = model.members_delta(x[idx], u[idx], w[idx])  # (E, batch, n)
        loss = ((pred - dx_scaled[idx]) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        err = model(x[hold], u[hold], w[hold]) - xn[hold]
    report = DynamicsReport(
        rmse=[float(v) for v in err.pow(2).mean(0).sqrt()],
        max_abs=[float(v) for v in err.abs().amax(0)],
        train_transitions=int(train.numel()),
        holdout_transitions=int(n_hold),
        seconds=time.perf_counter() - t0,
    )
    return model, report
