"""The plant's data budget: a Plant that counts the transitions it is stepped through and the wall time spent in it.

``run`` wraps the plant in a meter for the collection of D_M and for training (the Monte-Carlo-return mode's
episodes, its selection's closed loops from x0); the evaluation and ``verify`` use the plant itself, so they are
not counted. Each count is booked under the meter's current ``phase``.

Examples:
    >>> meter = PlantMeter(plant)  # doctest: +SKIP
    >>> with meter.phase("buffer"):  # doctest: +SKIP
    ...     meter.reset(x); meter.step(u, w)
    >>> meter.counts["buffer"]  # doctest: +SKIP
    {'transitions': 4, 'seconds': 0.002}
"""

from __future__ import annotations

import contextlib
import time

import numpy as np

from sadp_mf.plants.base import Plant


class PlantMeter(Plant):
    """A Plant that delegates to ``plant`` and books, per phase, the transitions stepped (B per ``step`` of B
    instances) and the seconds spent in ``reset`` and ``step``.

    Args:
        plant: the plant to meter.
        phase: the phase counted until ``phase(...)`` says otherwise.
    """

    def __init__(self, plant: Plant, phase: str = "rollouts"):
        self.plant = plant
        self.current = phase
        self.counts: dict[str, dict[str, float]] = {}

    def __getattr__(self, name: str):  # box, dt, action_bound, state_names, xml_digest ... of the plant
        if name == "plant":
            raise AttributeError(name)
        return getattr(self.plant, name)

    @contextlib.contextmanager
    def phase(self, name: str):
        """Book the counts of the block under ``name``."""
        before, self.current = self.current, name
        try:
            yield self
        finally:
            self.current = before

    def _book(self, transitions: int, seconds: float) -> None:
        c = self.counts.setdefault(self.current, {"transitions": 0, "seconds": 0.0})
        c["transitions"] += transitions
        c["seconds"] += seconds

    def reset(self, x: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        out = self.plant.reset(x)
        self._book(0, time.perf_counter() - t0)
        return out

    def step(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        out = self.plant.step(u, w)
        self._book(int(out.shape[0]), time.perf_counter() - t0)
        return out

    def serial(self):
        """The metered plant's ``serial`` (its steps are booked as any)."""
        return self.plant.serial()

    def count(self, phase: str) -> dict[str, float]:
        """{"transitions", "seconds"} booked under ``phase`` (zeros if none)."""
        c = self.counts.get(phase, {"transitions": 0, "seconds": 0.0})
        return {"transitions": int(c["transitions"]), "seconds": float(c["seconds"])}

    def state_dict(self) -> dict:
        """The counts, for a checkpoint (a resumed run continues them)."""
        return {k: dict(v) for k, v in self.counts.items()}

    def load_state_dict(self, state: dict) -> None:
        self.counts = {
            k: {"transitions": int(v["transitions"]), "seconds": float(v["seconds"])} for k, v in state.items()
        }

    def close(self) -> None:
        self.plant.close()
