"""Obstacle geometry seen from the vessel: sonar, clearance, collision (eqs. 28-29).

Obstacles are an (N, 3) array of centre x, y and radius r_0. Following the paper, the vessel
collides with an obstacle when its centre is closer than 2 r_0 to the obstacle's centre."""

from __future__ import annotations

import math

import numpy as np


def centre_distances(x: float, y: float, obstacles: np.ndarray) -> np.ndarray:
    return np.hypot(obstacles[:, 0] - x, obstacles[:, 1] - y)


def clearance(distances: np.ndarray, obstacles: np.ndarray) -> float:
    """Distance to the nearest collision boundary (negative inside it); inf without obstacles."""
    if len(distances) == 0:
        return math.inf
    return float(np.min(distances - 2.0 * obstacles[:, 2]))


def sonar_flag(distances: np.ndarray, obstacles: np.ndarray, sonar_range: float) -> float:
    """sigma of eq. (12): 1 when any obstacle's surface is within the detection radius r_d."""
    return float(np.any(distances - obstacles[:, 2] < sonar_range))


def sonar_ranges(
    x: float, y: float, psi: float, obstacles: np.ndarray, beam_angles: np.ndarray, max_range: float
) -> np.ndarray:
    """Multi-beam sonar: distance along each body-frame beam to the first obstacle surface,
    ``max_range`` where a beam hits nothing within range."""
    angles = psi + beam_angles
    dirs = np.stack([np.cos(angles), np.sin(angles)], axis=1)  # (K, 2)
    if len(obstacles) == 0:
        return np.full(len(beam_angles), max_range)
    rel = obstacles[:, :2] - (x, y)  # (N, 2)
    along = dirs @ rel.T  # (K, N) projection of each centre on each beam
    perp_sq = np.sum(rel * rel, axis=1) - along**2
    half_chord_sq = obstacles[:, 2] ** 2 - perp_sq
    root = np.sqrt(np.maximum(half_chord_sq, 0.0))
    near, far = along - root, along + root
    # a disc entirely behind the vessel is no hit; from inside a disc the surface is at 0
    hit = (half_chord_sq >= 0.0) & (far >= 0.0)
    entry = np.where(hit, np.maximum(near, 0.0), np.inf)
    return np.minimum(entry.min(axis=1), max_range)


def wrap_angle(angle: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi
