"""The model-predictive controller's map of the obstacles, from the sonar alone: every echo is a
point on an obstacle surface; points within ``CLUSTER_LINK`` are one obstacle, whose centre
candidates lie r_0 beyond its points and survive only if they fit all of them and no echo-less
beam of the recent frames crosses their disc (``ModelPredictiveController``, step 2)."""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from ..world.scenario import OBSTACLE_RADIUS

# fixed by construction, not tuned:
CANDIDATES_PER_ECHO = 19  # centre candidates per echo, on the half circle beyond it (10 deg)
FIT_TOLERANCE = 0.15  # m: a centre fits an obstacle's echoes when all lie r_0 +- this from it
FREE_BEAM_FRAMES = 4  # the frames whose echo-less beams rule centres out
FREE_BEAM_SHRINK = 0.1  # m: ...tested against a disc this much smaller (grazing beams, odometry)
FREE_BEAM_TOLERANCE = 0.05  # m: ...and only when the beam would have hit this much nearer
ECHO_CELL = 0.1  # m: one echo point kept per cell of this grid
CLUSTER_LINK = 1.0  # m: echoes closer than this are one obstacle (their surfaces are >= 2 m apart)


class EchoMap:
    """Echo points (obstacle surface samples) of the episode in the goal-centred frame, and the
    obstacle centres they imply (see ``ModelPredictiveController``, step 2)."""

    def __init__(self, beam_angles: np.ndarray, sonar_range: float):
        self.beam_angles, self.sonar_range = beam_angles, sonar_range
        self._frames: deque = deque(maxlen=FREE_BEAM_FRAMES)
        offsets = np.linspace(-math.pi / 2, math.pi / 2, CANDIDATES_PER_ECHO)
        self._offsets = offsets
        self.reset()

    def reset(self) -> None:
        self._frames.clear()
        self.points = np.zeros((2, 0))
        self._directions = np.zeros(0)  # of the beam that saw each point
        self._cells: set[tuple[int, int]] = set()

    def add(self, position: tuple[float, float], heading: float, ranges: np.ndarray) -> None:
        """One frame: the vessel's position and heading, and its beam ranges [m]."""
        angles = heading + self.beam_angles
        self._frames.append((position, angles, ranges))
        hit = ranges < self.sonar_range - 1e-6
        x = position[0] + ranges[hit] * np.cos(angles[hit])
        y = position[1] + ranges[hit] * np.sin(angles[hit])
        cells = np.round(np.stack([x, y]) / ECHO_CELL).astype(np.int64).T
        new = []
        for i, cell in enumerate(map(tuple, cells)):
            if cell not in self._cells:
                self._cells.add(cell)
                new.append(i)
        if new:
            self.points = np.concatenate([self.points, np.stack([x[new], y[new]])], axis=1)
            self._directions = np.concatenate([self._directions, angles[hit][new]])

    def obstacles(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centre candidates (2, M); per obstacle the mean candidate (2, K) and the largest
        distance of a candidate from it (K,)."""
        candidates, means, spread = [np.zeros((2, 0))], [], []
        free = self._free_beams()
        for members in self._clusters():
            points = self.points[:, members]
            angles = self._directions[members][:, None] + self._offsets
            cx = (points[0][:, None] + OBSTACLE_RADIUS * np.cos(angles)).ravel()
            cy = (points[1][:, None] + OBSTACLE_RADIUS * np.sin(angles)).ravel()
            distances = np.hypot(cx[:, None] - points[0], cy[:, None] - points[1])
            misfit = np.abs(distances - OBSTACLE_RADIUS).max(axis=1)
            keep = misfit < FIT_TOLERANCE  # the beams are checked for these only: cheaper
            keep[keep] = self._consistent(cx[keep], cy[keep], *free)
            if not keep.any():  # noisy points: the best-fitting consistent candidates
                misfit = misfit + 1.0 * ~self._consistent(cx, cy, *free)
                keep = misfit <= misfit.min() + 0.05
            found = np.stack([cx[keep], cy[keep]])
            mean = found.mean(axis=1)
            candidates.append(found)
            means.append(mean)
            spread.append(float(np.hypot(*(found - mean[:, None])).max()))
        means = np.array(means).T.reshape(2, -1)
        return np.concatenate(candidates, axis=1), means, np.array(spread)

    def _clusters(self) -> list[np.ndarray]:
        """Indices of the points of each obstacle: connected within ``CLUSTER_LINK``."""
        n = self.points.shape[1]
        if n == 0:
            return []
        x, y = self.points
        linked = np.hypot(x[:, None] - x, y[:, None] - y) < CLUSTER_LINK
        label = np.arange(n)
        while True:  # each point takes the smallest label among its links until none changes
            smaller = np.where(linked, label[None, :], n).min(axis=1)
            if np.array_equal(smaller, label):
                break
            label = smaller
        return [np.flatnonzero(label == value) for value in np.unique(label)]

    def _free_beams(self):
        """Origins, angles and ranges of every beam of the recent frames, flat."""
        if not self._frames:
            return np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0)
        ox = np.concatenate([np.full(len(a), p[0]) for p, a, _ in self._frames])
        oy = np.concatenate([np.full(len(a), p[1]) for p, a, _ in self._frames])
        angles = np.concatenate([a for _, a, _ in self._frames])
        ranges = np.concatenate([r for _, _, r in self._frames])
        return ox, oy, angles, ranges

    def _consistent(self, cx, cy, ox, oy, angles, ranges) -> np.ndarray:
        """Whether a disc round each centre leaves every beam its reading: none would have
        echoed nearer. The disc is shrunk a little, for grazing beams and odometry errors."""
        if len(angles) == 0:
            return np.ones(len(cx), dtype=bool)
        dx, dy = np.cos(angles)[:, None], np.sin(angles)[:, None]
        rx, ry = cx[None, :] - ox[:, None], cy[None, :] - oy[:, None]
        along = rx * dx + ry * dy
        radius = OBSTACLE_RADIUS - FREE_BEAM_SHRINK
        half_chord_sq = radius**2 - (rx * rx + ry * ry - along**2)
        root = np.sqrt(np.maximum(half_chord_sq, 0.0))
        hit = (half_chord_sq >= 0.0) & (along + root >= 0.0)
        echo = np.where(hit, np.maximum(along - root, 0.0), np.inf)
        return np.all(echo >= ranges[:, None] - FREE_BEAM_TOLERANCE, axis=0)
