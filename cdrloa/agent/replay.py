"""Experience replay D_e (paper §3.2) as preallocated numpy ring arrays, with n-step returns.

Each slot holds one transition ``(obs, action, reward, next_obs, terminated, truncated)``. Storing
``next_obs`` explicitly (instead of reading ``obs[i + 1]``) costs memory but keeps the real final
observation of a time-limit-truncated episode, which is what we must bootstrap from.

n-step returns are assembled at sample time. The window starting at slot ``i`` covers
``i, i+1, ..., i+n-1`` and stops *after* the first slot that

* terminated  -> no bootstrap (discount 0),
* truncated   -> bootstrap from that slot's ``next_obs`` (the episode did not really end),
* is the newest transition in the buffer (the rest of the episode is not stored yet, and beyond it
  lies the oldest data of the ring) -> bootstrap from its ``next_obs``.

With ``k`` the number of slots in the window, the sample is
``R = sum_j gamma**j * r_{i+j}`` (j < k), ``next_obs = next_obs[i+k-1]`` and
``discount = gamma**k`` (0 if the window ended in a termination), so the TD target is simply
``R + discount * max_a Q(next_obs, a)``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np


class ReplaySample(NamedTuple):
    obs: np.ndarray  # (B, *obs_shape) float32
    actions: np.ndarray  # (B,) int64
    rewards: np.ndarray  # (B,) float32, n-step discounted return
    next_obs: np.ndarray  # (B, *obs_shape) float32, observation to bootstrap from
    discounts: np.ndarray  # (B,) float32, gamma**k or 0 after a termination
    indices: np.ndarray  # (B,) int64, start slot of each window
    n_steps: np.ndarray  # (B,) int64, k = slots in each window (1..n)


class ReplayBuffer:
    """Fixed-capacity FIFO of transitions; sampling is uniform with replacement."""

    def __init__(
        self,
        capacity: int,
        obs_shape: tuple[int, ...],
        *,
        n_step: int = 1,
        gamma: float = 0.99,
        seed: int | None = None,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        if n_step < 1:
            raise ValueError(f"n_step must be >= 1, got {n_step}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        self.capacity = int(capacity)
        self.obs_shape = tuple(int(d) for d in obs_shape)
        self.n_step = int(n_step)
        self.gamma = float(gamma)
        self.rng = np.random.default_rng(seed)
        # np.zeros is calloc-backed: untouched pages of a large buffer cost no memory.
        self.obs = np.zeros((self.capacity, *self.obs_shape), dtype=np.float32)
        self.next_obs = np.zeros_like(self.obs)
        self.actions = np.zeros(self.capacity, dtype=np.int64)
        self.rewards = np.zeros(self.capacity, dtype=np.float32)
        self.terminated = np.zeros(self.capacity, dtype=bool)
        self.truncated = np.zeros(self.capacity, dtype=bool)
        self.pos = 0  # next slot to write
        self.size = 0
        # gamma**j for the reward sum and gamma**k for the bootstrap, computed once.
        self._gamma_pows = self.gamma ** np.arange(self.n_step + 1, dtype=np.float64)

    def __len__(self) -> int:
        return self.size

    def add(self, obs, action: int, reward: float, next_obs, terminated: bool, truncated: bool):
        i = self.pos
        self.obs[i] = obs
        self.next_obs[i] = next_obs
        self.actions[i] = action
        self.rewards[i] = reward
        self.terminated[i] = terminated
        self.truncated[i] = truncated
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int) -> ReplaySample:
        """``batch_size`` windows with uniformly drawn start slots (with replacement)."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty ReplayBuffer")
        # Slots [0, size) are valid whether or not the ring has wrapped.
        return self.get(self.rng.integers(0, self.size, size=batch_size))

    def get(self, indices) -> ReplaySample:
        """The (n-step) samples whose windows start at the given slots."""
        idx = np.asarray(indices, dtype=np.int64)
        if idx.ndim != 1 or (len(idx) and (idx.min() < 0 or idx.max() >= self.size)):
            raise IndexError(f"indices must be a 1-D array in [0, {self.size}), got {indices}")
        if self.n_step == 1:  # fast path: no window to assemble
            disc = np.where(self.terminated[idx], 0.0, self.gamma).astype(np.float32)
            k = np.ones(len(idx), dtype=np.int64)
            obs, actions, rewards = self.obs[idx], self.actions[idx], self.rewards[idx]
            return ReplaySample(obs, actions, rewards, self.next_obs[idx], disc, idx, k)
        window = (idx[:, None] + np.arange(self.n_step)) % self.capacity  # (B, n)
        newest = (self.pos - 1) % self.capacity
        stop = self.terminated[window] | self.truncated[window] | (window == newest)
        # Slot j belongs to the window iff no earlier slot stopped it (slot 0 always does).
        included = np.ones_like(stop)
        included[:, 1:] = np.cumsum(stop[:, :-1], axis=1) == 0
        k = included.sum(axis=1)
        last = window[np.arange(len(idx)), k - 1]
        rewards = (self.rewards[window] * included * self._gamma_pows[: self.n_step]).sum(axis=1)
        discounts = np.where(self.terminated[last], 0.0, self._gamma_pows[k])
        return ReplaySample(
            self.obs[idx],
            self.actions[idx],
            rewards.astype(np.float32),
            self.next_obs[last],
            discounts.astype(np.float32),
            idx,
            k.astype(np.int64),
        )

    # -- state -------------------------------------------------------------------------------

    _ARRAYS = ("obs", "next_obs", "actions", "rewards", "terminated", "truncated")

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bit-identically; only the filled slots are copied."""
        return {
            "capacity": self.capacity,
            "obs_shape": self.obs_shape,
            "n_step": self.n_step,
            "gamma": self.gamma,
            "pos": self.pos,
            "size": self.size,
            "rng": self.rng.bit_generator.state,
            **{name: getattr(self, name)[: self.size].copy() for name in self._ARRAYS},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for key in ("capacity", "obs_shape", "n_step", "gamma"):
            theirs, ours = state[key], getattr(self, key)
            if (tuple(theirs) if key == "obs_shape" else theirs) != ours:
                raise ValueError(f"replay state has {key}={theirs}, this buffer has {ours}")
        size = int(state["size"])
        for name in self._ARRAYS:
            arr = getattr(self, name)
            arr[:] = 0
            arr[:size] = np.asarray(state[name])
        self.pos, self.size = int(state["pos"]), size
        self.rng.bit_generator.state = state["rng"]
