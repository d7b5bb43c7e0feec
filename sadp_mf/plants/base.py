"""The plant interface the algorithm depends on, and the state box h(x) <= 0 it is constrained to.

A plant is a batched, stateful simulator: ``reset(x)`` puts B instances in given states, ``step(u, w)`` advances
them one control period. The learner never looks inside; it sees dimensions, bounds and the data it produces.
"""

from __future__ import annotations

import abc
import contextlib
from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class StateBox:
    """The hard state constraints |x_i| <= b_i aggregated into ONE inequality (eq. 12), plus soft penalties.

    h(x) = max_i |x_i| / b_i - 1 over the hard components: h(x) <= 0 exactly when the state is inside the box,
    and h is dimensionless (1 % outside the bound gives h = 0.01).

    Attributes:
        hard_index: indices of the hard components.
        hard_bound: their bounds b_i.
        soft_index, soft_bound, soft_weight: soft components, penalised by w * relu(|x_i|/b_i - 1)^2 in U.
    """

    hard_index: tuple[int, ...]
    hard_bound: tuple[float, ...]
    soft_index: tuple[int, ...] = ()
    soft_bound: tuple[float, ...] = ()
    soft_weight: tuple[float, ...] = ()

    def h(self, x):
        """Constraint function h(x), eq. (7). x: (..., n) array or tensor -> (...,)."""
        if not self.hard_index:
            return x[..., 0] * 0 - 1.0
        if isinstance(x, torch.Tensor):
            b = torch.as_tensor(self.hard_bound, dtype=x.dtype)
            return (x[..., list(self.hard_index)].abs() / b).amax(-1) - 1.0
        return np.max(np.abs(x[..., list(self.hard_index)]) / np.asarray(self.hard_bound), axis=-1) - 1.0

    def soft_penalty(self, x):
        """Penalty of the soft constraints, added to U. x: (..., n) -> (...,)."""
        if not self.soft_index:
            return x[..., 0] * 0
        if isinstance(x, torch.Tensor):
            b = torch.as_tensor(self.soft_bound, dtype=x.dtype)
            w = torch.as_tensor(self.soft_weight, dtype=x.dtype)
            return (w * torch.relu(x[..., list(self.soft_index)].abs() / b - 1.0) ** 2).sum(-1)
        excess = np.maximum(np.abs(x[..., list(self.soft_index)]) / np.asarray(self.soft_bound) - 1.0, 0.0)
        return (np.asarray(self.soft_weight) * excess**2).sum(-1)

    def violated(self, x, tol: float = 0.0):
        """True where any hard OR soft bound is exceeded by more than tol (relative). x: (..., n) -> (...,)."""
        idx = list(self.hard_index) + list(self.soft_index)
        b = np.asarray(self.hard_bound + self.soft_bound)
        return np.any(np.abs(np.asarray(x)[..., idx]) > b * (1 + tol), axis=-1)


class Plant(abc.ABC):
    """A batched discrete-time plant x_{t+1} = F(x_t, u_t, w_t) with one control period per step.

    Attributes:
        state_names: names of the state components, e.g. ("psi", "r").
        dt: control period in seconds.
        action_bound: (m,) actuator limits |u_p| <= action_bound[p].
        box: the state constraint h(x) <= 0.
    """

    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    disturbance_names: tuple[str, ...]
    dt: float
    action_bound: np.ndarray
    box: StateBox

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def action_dim(self) -> int:
        return len(self.action_names)

    @property
    def disturbance_dim(self) -> int:
        return len(self.disturbance_names)

    @abc.abstractmethod
    def reset(self, x: np.ndarray) -> np.ndarray:
        """Put B instances in the states x: (B, n); returns a copy of x."""

    @abc.abstractmethod
    def step(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Advance every instance one control period with inputs u: (B, m), w: (B, k); returns x_next: (B, n)."""

    def transition(self, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """One control period from given states: reset(x) then step(u, w). Returns (B, n)."""
        self.reset(x)
        return self.step(u, w)

    def serial(self) -> contextlib.AbstractContextManager:
        """Within the block the plant steps on the calling thread only (a plant without threads of its own: no-op),
        for episodes run while another process has the other cores. The results are the same."""
        return contextlib.nullcontext()

    def h(self, x):
        """Constraint function of the plant's state box; h(x) <= 0 is safe. (..., n) -> (...,)."""
        return self.box.h(x)

    def close(self) -> None:  # noqa: B027 - optional hook, a no-op unless a plant holds resources
        """Release resources (thread pools)."""
