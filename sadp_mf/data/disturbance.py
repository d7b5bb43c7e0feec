"""Disturbance processes w_t: none, uniform +-A, Gaussian N(0, var), or a disturbance policy w(x).

A process is a callable ``w = process(x, rng)`` with x: (B, n) -> w: (B, 1). Specs are the config's
:class:`~sadp_mf.config.DisturbanceSpec` or the CLI strings ``none``, ``uniform:A``, ``gauss:VAR``, ``worst``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from sadp_mf.config import DisturbanceSpec
from sadp_mf.errors import UserError

Process = Callable[[np.ndarray, np.random.Generator], np.ndarray]
PolicyFn = Callable[[np.ndarray], np.ndarray]


def make_process(spec: DisturbanceSpec, policy: PolicyFn | None = None) -> Process:
    """The disturbance process of a spec; ``policy`` (x: (B, n) -> (B, 1)) is needed for kind 'policy'."""
    if spec.kind == "none":
        return lambda x, rng: np.zeros((x.shape[0], 1))
    if spec.kind == "uniform":
        a = spec.amplitude
        return lambda x, rng: rng.uniform(-a, a, size=(x.shape[0], 1))
    if spec.kind == "gauss":
        std = float(np.sqrt(spec.variance))
        return lambda x, rng: rng.normal(0.0, std, size=(x.shape[0], 1))
    if policy is None:
        raise UserError("disturbance kind 'policy' needs a learned disturbance policy (none is available here)")
    return lambda x, rng: np.asarray(policy(x), dtype=np.float64).reshape(x.shape[0], 1)


def parse_spec(text: str) -> DisturbanceSpec:
    """Parse ``none``, ``uniform:A``, ``gauss:VAR`` or ``worst`` (the learned policy)."""
    kind, _, arg = text.partition(":")
    try:
        if kind == "none" and not arg:
            return DisturbanceSpec(kind="none")
        if kind == "worst" and not arg:
            return DisturbanceSpec(kind="policy")
        if kind == "uniform" and arg:
            return DisturbanceSpec(kind="uniform", amplitude=float(arg))
        if kind == "gauss" and arg:
            return DisturbanceSpec(kind="gauss", variance=float(arg))
    except ValueError:
        pass
    raise UserError(f"--disturbance {text!r}: expected none, uniform:A, gauss:VAR or worst (A, VAR >= 0 numbers)")
