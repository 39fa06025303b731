"""One closed-loop episode as arrays: what every validator path (onnxruntime in the loop, the
batched path, the FMU co-simulation, libcosim, the C on the emulated target) produces, so they
can be compared exactly.

Rows are control instants t_k = k T (T the policy's control interval); a co-simulation at a
shorter communication step H = T / m gives one row per communication point, and
``at_control_instants(m)`` keeps every m-th: what the validator judges."""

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
    # (T,) guest instructions of each control step on a processor-in-the-loop target; else None
    instructions: np.ndarray | None = None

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
            None if self.instructions is None else self.instructions[:steps],
        )

    def at_control_instants(self, every: int) -> EpisodeTrace:
        """Every ``every``-th row: a trace per communication step H = T / every seen at the
        control instants only -- the states and outcomes there, the decision taken there and
        the command acting at the start of each control interval."""
        if every == 1:
            return self
        if len(self.actions) % every:
            raise ValueError(f"{len(self.actions)} steps are not a multiple of {every}")
        return EpisodeTrace(
            self.states[::every],
            self.actions[::every],
            self.taus[::every],
            self.collided[::every],
            self.reached[::every],
            self.min_clearance[::every],
            self.distance_to_goal[::every],
            self.order,
            None if self.instructions is None else self.instructions[::every],
        )
