"""One closed-loop episode as arrays: what every validator path (onnxruntime in the loop, the
batched path, the FMU co-simulation, libcosim) produces, so they can be compared exactly."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class EpisodeTrace:
    states: np.ndarray  # (T + 1, 6): x, y, psi, u, v, r; row 0 is the start
    actions: np.ndarray  # (T,) int
    taus: np.ndarray  # (T, 2): tau_u, tau_r applied over each interval
    collided: np.ndarray  # (T + 1,) bool
    reached: np.ndarray  # (T + 1,) bool
    min_clearance: np.ndarray  # (T + 1,)
    distance_to_goal: np.ndarray  # (T + 1,)
    order: str = "gauss-seidel"

    def until(self, steps: int) -> EpisodeTrace:
        """The first ``steps`` steps of the episode (the mission ended there)."""
        n = steps + 1
        return EpisodeTrace(
            self.states[:n],
            self.actions[:steps],
            self.taus[:steps],
            self.collided[:n],
            self.reached[:n],
            self.min_clearance[:n],
            self.distance_to_goal[:n],
            self.order,
        )
