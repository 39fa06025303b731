"""Proportional prioritised experience replay (Schaul et al. 2016, "Prioritized Experience
Replay"): a window is drawn with probability ``p_i / sum p``, ``p_i = (|delta_i| + eps)**alpha``
with ``delta_i`` its last TD error, and its loss is weighted by ``(N * P(i))**-beta`` over the
batch's largest weight, which undoes the bias (fully at beta = 1). A new transition gets the
largest priority seen so far, so it is replayed at least once soon.

Rare transitions with large errors (here: the collisions, one step in a long episode) are
replayed far more often than uniformly. The priorities live in a sum tree over the ring's slots:
drawing a batch and updating its priorities are ``log2(capacity)`` vectorised steps each.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .replay import ReplayBuffer, ReplaySample

PRIORITY_EPSILON = 1e-3  # keeps a window with a zero TD error drawable


class SumTree:
    """Leaf ``i`` holds a non-negative weight; every inner node the sum of its two children
    (computed as that sum, so that a descent never meets a parent larger than its children)."""

    def __init__(self, capacity: int) -> None:
        self.leaves = 1 << max(0, int(capacity - 1).bit_length())
        self.depth = self.leaves.bit_length() - 1
        self.nodes = np.zeros(2 * self.leaves, dtype=np.float64)  # node 1 is the root

    @property
    def total(self) -> float:
        return float(self.nodes[1])

    def get(self, indices: np.ndarray) -> np.ndarray:
        return self.nodes[self.leaves + indices]

    def set(self, indices: np.ndarray, values: np.ndarray) -> None:
        node = self.leaves + np.asarray(indices, dtype=np.int64)
        self.nodes[node] = values  # a repeated index: its last value, as numpy assigns
        for _ in range(self.depth):  # a parent met twice is written twice, with the same sum
            node >>= 1
            self.nodes[node] = self.nodes[2 * node] + self.nodes[2 * node + 1]

    def set_one(self, index: int, value: float) -> None:
        """``set`` for one leaf, in scalar steps (a new transition's, every env step)."""
        nodes, node = self.nodes, self.leaves + int(index)
        nodes[node] = value
        for _ in range(self.depth):
            node >>= 1
            nodes[node] = nodes[2 * node] + nodes[2 * node + 1]

    def rebuild(self) -> None:
        """Every inner node anew from the leaves (after they were written directly)."""
        for level in range(self.depth - 1, -1, -1):
            lo, hi = 1 << level, 2 << level
            self.nodes[lo:hi] = (
                self.nodes[2 * lo : 2 * hi : 2] + self.nodes[2 * lo + 1 : 2 * hi : 2]
            )

    def find(self, mass: np.ndarray) -> np.ndarray:
        """For each ``mass`` in [0, total): the leaf whose cumulative range holds it."""
        node = np.ones(len(mass), dtype=np.int64)
        mass = np.array(mass, dtype=np.float64)
        for _ in range(self.depth):
            left = 2 * node
            right = mass >= self.nodes[left]
            mass -= np.where(right, self.nodes[left], 0.0)
            node = left + right
        return node - self.leaves


class PrioritizedReplayBuffer(ReplayBuffer):
    """``ReplayBuffer`` whose ``sample_weighted`` draws windows by priority (stratified: one
    draw in each of ``batch_size`` equal slices of the total) and returns their loss weights;
    ``update_priorities`` takes the batch's new TD errors."""

    def __init__(
        self, capacity: int, obs_shape: tuple[int, ...], *, alpha: float = 0.6, **kwargs
    ) -> None:
        super().__init__(capacity, obs_shape, **kwargs)
        if not (np.isfinite(alpha) and alpha >= 0):
            raise ValueError(f"alpha must be a finite number >= 0, got {alpha}")
        self.alpha = float(alpha)
        self.tree = SumTree(self.capacity)
        self.max_priority = 1.0

    def add(self, obs, action: int, reward: float, next_obs, terminated: bool, truncated: bool):
        slot = self.pos
        super().add(obs, action, reward, next_obs, terminated, truncated)
        self.tree.set_one(slot, self.max_priority)

    def sample_weighted(self, batch_size: int, beta: float) -> tuple[ReplaySample, np.ndarray]:
        """``batch_size`` windows drawn by priority, and their importance weights
        ``(N * P(i))**-beta`` divided by the batch's largest (float32)."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty ReplayBuffer")
        total = self.tree.total
        mass = (np.arange(batch_size) + self.rng.random(batch_size)) * (total / batch_size)
        # rounding can put the last draw on the total itself, or a leaf past the filled slots
        indices = np.minimum(
            self.tree.find(np.minimum(mass, np.nextafter(total, 0))), self.size - 1
        )
        probabilities = self.tree.get(indices) / total
        weights = (self.size * probabilities) ** -beta
        return self.get(indices), (weights / weights.max()).astype(np.float32)

    def update_priorities(self, indices: np.ndarray, td_errors: np.ndarray) -> None:
        errors = np.abs(np.asarray(td_errors, dtype=np.float64))
        if not np.isfinite(errors).all():
            raise ValueError("update_priorities: a TD error is not finite")
        priorities = (errors + PRIORITY_EPSILON) ** self.alpha
        self.tree.set(np.asarray(indices, dtype=np.int64), priorities)
        self.max_priority = max(self.max_priority, float(priorities.max(initial=0.0)))

    # -- state: the priorities are one more per-slot array -------------------------------------

    _ARRAYS = (*ReplayBuffer._ARRAYS, "priorities")

    @property
    def priorities(self) -> np.ndarray:
        """The tree's leaves, one per slot (a view; the sums follow on ``tree.rebuild``)."""
        return self.tree.nodes[self.tree.leaves : self.tree.leaves + self.capacity]

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "alpha": self.alpha, "max_priority": self.max_priority}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if "priorities" not in state:
            raise ValueError("replay state has no priorities: it was saved by a uniform replay")
        if state["alpha"] != self.alpha:
            raise ValueError(
                f"replay state has alpha={state['alpha']}, this buffer has {self.alpha}"
            )
        super().load_state_dict(state)
        self.tree.rebuild()
        self.max_priority = float(state["max_priority"])
