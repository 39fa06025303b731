"""The model-predictive controller's cost-to-go: the length of the shortest way round the
obstacles to the goal, on a visibility graph of ``RING_NODES`` nodes round each obstacle disc
(``ModelPredictiveController``, step 3)."""

from __future__ import annotations

import math

import numpy as np

RING_NODES = 8  # route-map nodes round each obstacle


class RouteMap:
    """Cost-to-go to the goal round discs (centres (2, K), radii (K,)): a visibility graph of
    ``RING_NODES`` nodes round each disc and the goal, solved once; a point's cost-to-go is the
    shortest of its straight legs to a visible node plus that node's distance to the goal."""

    def __init__(self, goal: tuple[float, float], centres: np.ndarray, radii: np.ndarray):
        self.goal, self.cx, self.cy = goal, centres[0], centres[1]
        self.radii = np.asarray(radii, dtype=float).reshape(len(self.cx))
        gx, gy = goal
        if len(self.cx) == 0:
            self.nx, self.ny, self.to_goal = np.array([gx]), np.array([gy]), np.zeros(1)
            return
        angles = np.linspace(0.0, 2.0 * math.pi, RING_NODES, endpoint=False)
        # a ring whose polygon edges stay outside its disc, a little beyond
        ring = self.radii[:, None] / math.cos(math.pi / RING_NODES) * 1.02
        nx = (self.cx[:, None] + ring * np.cos(angles)).ravel()
        ny = (self.cy[:, None] + ring * np.sin(angles)).ravel()
        inside = (np.hypot(nx[:, None] - self.cx, ny[:, None] - self.cy) < self.radii).any(1)
        nx, ny = np.append(nx[~inside], gx), np.append(ny[~inside], gy)
        blocked = segments_blocked(
            nx[:, None, None],
            ny[:, None, None],
            nx[None, :, None],
            ny[None, :, None],
            self.cx,
            self.cy,
            self.radii,
        ).any(axis=2)
        edges = np.where(blocked, np.inf, np.hypot(nx[:, None] - nx, ny[:, None] - ny))
        to_goal = edges[:, -1].copy()  # the goal is the last node
        to_goal[-1] = 0.0
        for _ in range(len(nx)):  # Bellman-Ford: at most one relaxation per node
            shorter = np.minimum(to_goal, (edges + to_goal[None, :]).min(axis=1))
            if np.array_equal(shorter, to_goal):
                break
            to_goal = shorter
        self.nx, self.ny, self.to_goal = nx, ny, to_goal

    def cost_to_go(self, px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per point: the cost-to-go [m] and the direction of its first leg [rad]."""
        dx, dy = self.nx[None, :] - px[:, None], self.ny[None, :] - py[:, None]
        legs = np.hypot(dx, dy)
        if len(self.cx):
            # closest approach of each leg p -> node to each centre c, from dot products
            # (the hot loop of the search: cheaper than _segments_blocked)
            cx, cy = self.cx, self.cy
            pc = px[:, None] * cx + py[:, None] * cy  # (points, discs)
            pp = px * px + py * py
            nc = self.nx[:, None] * cx + self.ny[:, None] * cy  # (nodes, discs)
            pn = px[:, None] * self.nx + py[:, None] * self.ny  # (points, nodes)
            length_sq = legs * legs + 1e-12
            along = nc[None] - pc[:, None, :] - (pn - pp[:, None])[:, :, None]  # (c - p).(n - p)
            t = np.clip(along / length_sq[:, :, None], 0.0, 1.0)
            own_sq = np.maximum(pp[:, None] - 2.0 * pc + cx * cx + cy * cy, 0.0)  # |p - c|^2
            closest_sq = own_sq[:, None, :] - t * (2.0 * along - t * length_sq[:, :, None])
            # from inside an inflated disc only the way out is open: its radius shrinks to
            # just under the point's own distance from the centre
            radii = np.clip(np.minimum(self.radii, np.sqrt(own_sq) - 0.05), 0.0, None)
            blocked = (closest_sq < (radii * radii)[:, None, :]).any(axis=2)
            legs = np.where(blocked, np.inf, legs)
        total = legs + self.to_goal[None, :]
        best = np.argmin(total, axis=1)
        rows = np.arange(len(px))
        cost, heading = total[rows, best], np.arctan2(dy[rows, best], dx[rows, best])
        # nowhere visible (boxed in): straight at the goal, with a detour allowance
        lost = np.isinf(cost)
        gx, gy = self.goal
        cost = np.where(lost, np.hypot(gx - px, gy - py) + 10.0, cost)
        heading = np.where(lost, np.arctan2(gy - py, gx - px), heading)
        return cost, heading


def segments_blocked(ax, ay, bx, by, cx, cy, radius):
    """Whether the segment a -> b passes within ``radius`` of the centre c (broadcasting)."""
    dx, dy = bx - ax, by - ay
    t = np.clip(((cx - ax) * dx + (cy - ay) * dy) / (dx * dx + dy * dy + 1e-12), 0.0, 1.0)
    ex, ey = ax + t * dx - cx, ay + t * dy - cy
    return ex * ex + ey * ey < radius * radius
