"""The observation of many episodes at once, bit for bit what ``cdrloa.env.observation`` computes
for each on its own: the validator's fast path.

Exactness rests on three facts, each checked by the tests: every elementwise numpy operation
gives the same bits on an array as on its elements one at a time; numpy's batched ``matmul``
gives each slice the same bits as the single ``matmul`` of that slice's shape (so lanes are
grouped by obstacle count); and the goal distance and bearing, which ``measure`` computes with
``math.hypot`` / ``math.atan2`` (not numpy's), are computed here with the same functions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ..env.observation import ACTIONS, ObservationConfig
from ..world.scenario import Scenario

_SIGNS = np.array(ACTIONS)  # (4, 2): thrust change sign, rudder sign


class LaneBatch:
    """Sensors, frame stacks and thrusts of ``len(scenarios)`` episodes stepped together."""

    def __init__(self, config: ObservationConfig, scenarios: Sequence[Scenario]):
        self.config = config
        n = len(scenarios)
        self.goals = np.array([s.goal for s in scenarios], dtype=float).reshape(n, 2)
        self.tolerances = np.array([s.goal_tolerance for s in scenarios], dtype=float)
        by_count: dict[int, list[int]] = {}
        for i, s in enumerate(scenarios):
            by_count.setdefault(len(s.obstacles), []).append(i)
        # lanes with equal obstacle counts: one batched matmul of the per-lane shape each
        self.groups = [
            (np.array(idx), np.stack([scenarios[i].obstacle_array() for i in idx]))
            for _, idx in sorted(by_count.items())
        ]
        self.stack = np.zeros((n, config.frames, config.n_features), np.float32)
        self.tau_u = np.zeros(n)
        self.tau_r = np.zeros(n)

    def measure(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sensors (n, n_sensors) and outcome (n, 4): collided, reached, min clearance,
        distance to goal, for states (n, 6) = x, y, psi, u, v, r."""
        cfg, n = self.config, len(states)
        x, y, psi = states[:, 0], states[:, 1], states[:, 2]
        sigma = np.zeros(n)
        clearance = np.full(n, math.inf)
        ranges = np.full((n, cfg.n_beams), cfg.sonar_range) if cfg.obs_mode == "relative" else None
        for idx, obstacles in self.groups:
            if obstacles.shape[1] == 0:
                continue
            ox, oy, radius = obstacles[:, :, 0], obstacles[:, :, 1], obstacles[:, :, 2]
            dists = np.hypot(ox - x[idx, None], oy - y[idx, None])
            sigma[idx] = np.any(dists - radius < cfg.sonar_range, axis=1)
            clearance[idx] = np.min(dists - 2.0 * radius, axis=1)
            if ranges is not None:
                ranges[idx] = self._ranges(states[idx], obstacles)
        distance = np.empty(n)
        bearing = np.empty(n)
        for i in range(n):  # math.hypot / math.atan2, as measure() uses
            dx, dy = self.goals[i, 0] - float(x[i]), self.goals[i, 1] - float(y[i])
            distance[i] = math.hypot(dx, dy)
            bearing[i] = math.atan2(dy, dx) - float(psi[i])
        outcome = np.stack([clearance < 0.0, distance < self.tolerances, clearance, distance], 1)
        u, v, r = states[:, 3], states[:, 4], states[:, 5]
        if ranges is None:
            sensors = np.stack([sigma, u, v, r, x, y, psi], axis=1)
        else:
            sensors = np.concatenate([np.stack([distance, bearing, u, v, r], 1), ranges], 1)
        return sensors, outcome

    def _ranges(self, states: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
        """``geometry.sonar_ranges`` for lanes with the same number of obstacles."""
        cfg = self.config
        angles = states[:, 2, None] + cfg.beam_angles  # (g, K)
        dirs = np.stack([np.cos(angles), np.sin(angles)], axis=2)  # (g, K, 2)
        rel = obstacles[:, :, :2] - states[:, None, :2]  # (g, N, 2)
        along = dirs @ rel.transpose(0, 2, 1)  # (g, K, N)
        perp_sq = np.sum(rel * rel, axis=2)[:, None, :] - along**2
        half_chord_sq = obstacles[:, None, :, 2] ** 2 - perp_sq
        root = np.sqrt(np.maximum(half_chord_sq, 0.0))
        near, far = along - root, along + root
        hit = (half_chord_sq >= 0.0) & (far >= 0.0)
        entry = np.where(hit, np.maximum(near, 0.0), np.inf)
        return np.minimum(entry.min(axis=2), cfg.sonar_range)

    def observe(self, sensors: np.ndarray) -> np.ndarray:
        """Pushes every lane's frame (from its sensors and last thrusts); returns the stacks."""
        cfg = self.config
        if cfg.obs_mode == "paper":
            heading = np.mod(sensors[:, 6] + math.pi, 2.0 * math.pi) - math.pi  # wrap_angle
            frame = np.concatenate(
                [sensors[:, :6], heading[:, None], self.tau_u[:, None], self.tau_r[:, None]], 1
            )
        else:
            b = sensors[:, 1]
            frame = np.concatenate(
                [
                    sensors[:, :1],
                    np.sin(b)[:, None],
                    np.cos(b)[:, None],
                    sensors[:, 2:5],
                    self.tau_u[:, None],
                    self.tau_r[:, None],
                    sensors[:, 5:] / cfg.sonar_range,
                ],
                1,
            )
        self.stack[:, 1:] = self.stack[:, :-1]
        self.stack[:, 0] = frame
        return self.stack

    def act(self, actions: np.ndarray) -> np.ndarray:
        """Applies each lane's action: (n, 2) commands tau_u, tau_r (thrust saturated)."""
        cfg = self.config
        if actions.min(initial=0) < 0 or actions.max(initial=0) >= len(ACTIONS):
            raise ValueError(f"actions {actions} outside [0, {len(ACTIONS)})")
        signs = _SIGNS[actions]
        lo, hi = cfg.thrust_range
        self.tau_u = np.minimum(np.maximum(self.tau_u + signs[:, 0] * cfg.delta_thrust, lo), hi)
        self.tau_r = signs[:, 1] * cfg.rudder_moment
        return np.stack([self.tau_u, self.tau_r], axis=1)
