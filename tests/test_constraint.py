"""The safe cost J_c: J_c <= 0 means no step of the horizon leaves the box; N_c covers the braking distance."""

import numpy as np
import torch

from sadp_mf.config import Config
from sadp_mf.plants.auv_model import eq67
from sadp_mf.sadp.constraint import safe_cost, smooth_max


def test_plain_sum_can_hide_a_violation_but_safe_cost_does_not():
    h0 = torch.tensor([-0.5])
    h = torch.tensor([[-0.5, -0.4, 0.05, -0.5, -0.6]])  # one step outside the box
    assert float(h.sum()) < 0  # the paper's sum (11) says "safe"
    assert float(safe_cost(h0, h, gamma_c=0.5, tau=0.005)) > 0


def test_safe_cost_nonpositive_implies_every_step_inside():
    g = torch.Generator().manual_seed(0)
    h0 = -torch.rand(20000, generator=g)
    h = torch.rand(20000, 12, generator=g) * 0.6 - 0.55
    jc = safe_cost(h0, h, gamma_c=0.3, tau=0.002)
    safe = jc <= 0
    assert safe.any() and (~safe).any()
    assert bool((h[safe] <= 0).all())
    # and the CBF condition (10) unrolled holds on every step
    w = (1 - 0.3) ** torch.arange(1, 13, dtype=h.dtype)
    assert bool((h[safe] <= w * h0[safe, None] + 1e-12).all())


def test_smooth_max_bounds_the_max_from_above():
    v = torch.tensor([-0.3, -0.01, -0.02, -0.5])
    m = float(smooth_max(v, 0.01))
    assert -0.01 <= m <= -0.01 + 0.01 * np.log(4) + 1e-12


def test_horizon_covers_the_braking_distance():
    """From r = 0.348 (the bound) with full opposite rudder, r reaches 0 within N_c steps (eq. 67)."""
    n_c = Config().constraint.n_c
    x = np.array([0.0, 0.348])
    for k in range(1, 100):  # noqa: B007 - k is checked after the loop
        x = eq67(x, np.array([-0.79]), np.array([0.0]))
        if x[1] <= 0:
            break
    assert k <= n_c


def test_tightened_safe_cost_keeps_the_tightened_box_and_lets_states_approach_it():
    """J_c(level) <= level: from a state in the tightened box every step has h <= level, from a state between it
    and the box every step stays in the box (h <= h_0 <= 0); and a trajectory that approaches h = level at the CBF
    rate is admitted, where comparing the untightened J_c with the level would stop it at level / gamma_c."""
    g = torch.Generator().manual_seed(1)
    level, gamma_c = -0.02, 0.3
    h0 = -0.1 * torch.rand(20000, generator=g, dtype=torch.float64)
    h = torch.rand(20000, 12, generator=g, dtype=torch.float64) * 0.12 - 0.11
    jc = safe_cost(h0, h, gamma_c=gamma_c, tau=0.002, level=level)
    safe = jc <= level
    assert safe.any() and (~safe).any()
    inner = safe & (h0 <= level)
    assert inner.any() and bool((h[inner] <= level + 1e-12).all())
    band = safe & (h0 > level)
    assert band.any() and bool((h[band] <= h0[band, None] + 1e-12).all())
    # a state at h = -0.04 that approaches the tightened boundary more slowly than the CBF rate (1 - gamma_c):
    # to within 0.001 of it: h_l - (level - 0.001) = 0.8^l (h_0 - level + 0.001)
    h_start = torch.tensor([-0.04], dtype=torch.float64)
    approach = (level - 0.001 + 0.8 ** torch.arange(1, 26, dtype=torch.float64) * (h_start - level + 0.001))[None]
    tau = 1e-4
    assert float(safe_cost(h_start, approach, gamma_c, tau, level=level)) <= level
    # the untightened form with the level as a bound rejects it (and any approach below |level| / gamma_c)
    assert float(safe_cost(h_start, approach, gamma_c, tau)) > level
