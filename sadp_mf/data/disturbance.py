"""Disturbance processes w_t: none, uniform +-A, Gaussian N(0, var), or a disturbance policy w(x).

A process is a callable ``w = process(x, rng)`` with x: (B, n) -> w: (B, 1). Specs are the config's
:class:`~sadp_mf.config.DisturbanceSpec` or the CLI strings ``none``, ``uniform:A``, ``gauss:VAR``, ``worst``.
A fixed sequence (seeded samples, :func:`disturbance_samples`) is replayed by :class:`ReplayProcess`, so that
several controllers meet the same disturbances.
"""

from __future__ import annotations

import math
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


class ReplayProcess:
    """A disturbance process that replays a fixed sequence: w_t = W[:, t] (W: (B, T, 1)), for common random
    numbers across controllers."""

    def __init__(self, W: np.ndarray):
        self.W = np.asarray(W, dtype=np.float64)
        self.t = 0

    def __call__(self, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if x.shape[0] != self.W.shape[0] or self.t >= self.W.shape[1]:
            raise ValueError(f"replay of {self.W.shape} asked for batch {x.shape[0]} at step {self.t}")
        w = self.W[:, self.t]
        self.t += 1
        return w


def disturbance_samples(spec: DisturbanceSpec, runs: int, steps: int, seed: int) -> np.ndarray:
    """Seeded samples (runs, steps, 1) of a uniform or Gaussian spec; the same for every controller."""
    rng = np.random.default_rng([seed, {"uniform": 0, "gauss": 1}[spec.kind]])
    if spec.kind == "uniform":
        return rng.uniform(-spec.amplitude, spec.amplitude, size=(runs, steps, 1))
    return rng.normal(0.0, math.sqrt(spec.variance), size=(runs, steps, 1))
