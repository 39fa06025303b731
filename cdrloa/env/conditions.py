"""Episode conditions that are fixed or drawn per episode: a number, or a range ``[low, high]``
drawn uniformly at every reset from the env's ``np_random`` (after the scenario, so a fixed
setting leaves the episodes' scenario stream as it was)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Drawn:
    """A condition's range; ``low == high``: fixed."""

    low: float
    high: float

    @classmethod
    def parse(cls, name: str, value: object, check: Callable[[str, object], float]) -> Drawn:
        """A number (fixed) or ``[low, high]`` with ``low <= high``, each passing ``check``."""
        if isinstance(value, Sequence) and not isinstance(value, str | bytes):
            if len(value) != 2:
                raise ValueError(f"{name} = {value!r} must be a number or [low, high]")
            low, high = check(f"{name}[0]", value[0]), check(f"{name}[1]", value[1])
            if low > high:
                raise ValueError(f"{name} = {value!r} must have low <= high")
            return cls(low, high)
        fixed = check(name, value)
        return cls(fixed, fixed)

    @property
    def fixed(self) -> bool:
        return self.low == self.high

    def draw(self, rng: np.random.Generator) -> float:
        return self.low if self.fixed else float(rng.uniform(self.low, self.high))

    def as_config(self) -> float | list[float]:
        return self.low if self.fixed else [self.low, self.high]
