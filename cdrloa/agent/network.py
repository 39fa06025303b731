"""Q-network: the paper's CNN "data fusion" module (§3.1) followed by a (dueling) Q head (§3.2).

Layout for the paper observation, a stack of ``T = 4`` frames (newest first) of ``F = 9`` features
``[sigma, u, v, r, x, y, psi, tau_u_prev, tau_r_prev]``, i.e. ``obs.shape == (4, 9)``::

    obs (B, 4, 9) ── (obs - offset) / scale ──> (B, 4, 9)     normalisation buffers, in the graph
      TemporalConv(9 -> 32, kernel 2) + ReLU ──> (B, 3, 32)   each filter fuses all 9 features of
      TemporalConv(32 -> 64, kernel 2) + ReLU ──> (B, 2, 64)  2 consecutive frames
      flatten ──> (B, 128)                    "StateID_t" of the paper
      Linear(128 -> 128) + ReLU
      dueling:  V = Linear(128 -> 1),  A = Linear(128 -> n_actions),  Q = V + A - mean(A)
      plain:    Q = Linear(128 -> n_actions)

``TemporalConv`` is a 1-D convolution over time with the features as channels (stride 1, no
padding, eq. 13-15), i.e. ``Conv1d(F, C, k)`` on ``(B, F, T)``. Why over time and not a Conv2d over
the 4x9 matrix: the 9 columns are heterogeneous quantities with no spatial order, so a kernel
sliding *across* them would impose a meaningless neighbourhood; sliding over time with all features
in every filter is exactly the "joint information across the different types of variables" of
§3.1, with weights shared over time. It is computed as one matmul over ``k`` concatenated frames
rather than with ``nn.Conv1d`` because oneDNN's convolution on length-4 sequences is ~2x slower
for a training step on CPU (measured: 0.42 vs 0.89 ms forward+backward, batch 64).

Other observation shapes: a 2-D observation ``(T, F)`` uses the same layout; any other shape is
flattened to ``(1, N)`` (one "frame" of ``N`` features). Kernel sizes are clipped to the remaining
length, so short stacks (``T = 1``) degrade to pointwise (dense) layers instead of failing.

Given the observation's port-starboard ``mirror`` (``cdrloa.env.mirror``), the network is
symmetric by construction: its Q-values are the mean of those of the observation and of its
mirror image mapped back, ``(Q(x) + P Q(M x)) / 2``, so a situation and its mirror always get
mirrored actions. ``M`` and ``P`` are constant signed permutation matrices (MatMul nodes in the
graph, not parameters); the weights are the plain network's, so such a network loads the
weights of a plain one and the other way round.

The forward pass has no data-dependent control flow, so ``torch.onnx.export`` traces it as is and
the exported graph carries the normalisation.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from math import prod

import numpy as np
import torch
from torch import nn


class TemporalConv(nn.Module):
    """Conv1d over the time axis of a time-major input: (B, L, C_in) -> (B, L - k + 1, C_out)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, length: int) -> None:
        super().__init__()
        self.kernel_size = int(kernel_size)
        # Fixed at build time so the exported graph has constant slices, no Shape ops.
        self.out_length = int(length) - self.kernel_size + 1
        self.linear = nn.Linear(in_channels * self.kernel_size, out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        windows = [x[:, i : i + self.out_length] for i in range(self.kernel_size)]
        return self.linear(torch.cat(windows, dim=2))


def _as_buffer(value, obs_shape: tuple[int, ...], name: str, default: float) -> torch.Tensor:
    """Broadcast a per-feature or per-element array to ``obs_shape`` (float32); clear errors."""
    if value is None:
        return torch.full(obs_shape, default, dtype=torch.float32)
    arr = np.asarray(value, dtype=np.float64)
    try:
        arr = np.broadcast_to(arr, obs_shape)
    except ValueError:
        raise ValueError(
            f"{name} has shape {arr.shape}, which does not broadcast to the observation shape "
            f"{obs_shape}"
        ) from None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if name == "obs_scale" and np.any(arr <= 0):
        raise ValueError(f"obs_scale must be > 0 everywhere, got {value!r}")
    return torch.tensor(arr, dtype=torch.float32)


class QNetwork(nn.Module):
    """Maps a batch of observations ``(B, *obs_shape)`` to Q-values ``(B, n_actions)``."""

    def __init__(
        self,
        obs_shape: Sequence[int],
        n_actions: int,
        *,
        obs_scale=None,
        obs_offset=None,
        conv_channels: Sequence[int] = (32, 64),
        kernel_sizes: Sequence[int] = (2, 2),
        hidden: int = 128,
        dueling: bool = True,
        mirror=None,
    ) -> None:
        super().__init__()
        self.obs_shape = tuple(int(d) for d in obs_shape)
        if not self.obs_shape or min(self.obs_shape) < 1:
            raise ValueError(f"obs_shape must be non-empty with positive sizes, got {obs_shape}")
        if n_actions < 1:
            raise ValueError(f"n_actions must be >= 1, got {n_actions}")
        if len(conv_channels) != len(kernel_sizes):
            raise ValueError(
                f"conv_channels {tuple(conv_channels)} and kernel_sizes {tuple(kernel_sizes)} "
                "must have the same length"
            )
        self.n_actions = int(n_actions)
        self.dueling = bool(dueling)
        # (T, F): frames x features; everything that is not 2-D is one frame of all elements.
        if len(self.obs_shape) == 2:
            self.frames, self.features = self.obs_shape
        else:
            self.frames, self.features = 1, prod(self.obs_shape)

        # Buffers, not parameters: saved in state_dict and exported into the ONNX graph.
        self.register_buffer("obs_offset", _as_buffer(obs_offset, self.obs_shape, "obs_offset", 0))
        self.register_buffer("obs_scale", _as_buffer(obs_scale, self.obs_shape, "obs_scale", 1))

        layers: list[nn.Module] = []
        channels, length = self.features, self.frames
        for out_channels, kernel in zip(conv_channels, kernel_sizes, strict=True):
            if kernel < 1 or out_channels < 1:
                raise ValueError(
                    f"conv layer needs kernel >= 1 and channels >= 1, got "
                    f"kernel={kernel}, channels={out_channels}"
                )
            kernel = min(int(kernel), length)  # eq. 15 with no padding, stride 1
            layers += [TemporalConv(channels, int(out_channels), kernel, length), nn.ReLU()]
            channels, length = int(out_channels), length - kernel + 1
        self.fusion = nn.Sequential(*layers, nn.Flatten())
        self.state_dim = channels * length
        self.trunk = nn.Sequential(nn.Linear(self.state_dim, hidden), nn.ReLU())
        if self.dueling:
            self.value = nn.Linear(hidden, 1)
            self.advantage = nn.Linear(hidden, self.n_actions)
        else:
            self.q = nn.Linear(hidden, self.n_actions)
        self.mirror = mirror  # an ObservationMirror, or None: not symmetrised
        if mirror is not None:
            self._register_mirror(mirror)

    @property
    def symmetric(self) -> bool:
        return self.mirror is not None

    def with_mirror(self, mirror) -> QNetwork:
        """The same weights, symmetrised with ``mirror``."""
        symmetric = copy.deepcopy(self)
        symmetric.mirror = mirror
        symmetric._register_mirror(mirror)
        return symmetric

    def without_mirror(self) -> QNetwork:
        """The same weights, not symmetrised: what a runtime evaluates at the observation and
        at its mirror image to compute this network (the C runtime does)."""
        plain = copy.deepcopy(self)
        plain.mirror = None
        return plain

    def _register_mirror(self, mirror) -> None:
        if len(self.obs_shape) != 2 or (mirror.n_features, mirror.n_actions) != (
            self.features,
            self.n_actions,
        ):
            raise ValueError(
                f"the mirror maps {mirror.n_features} features and {mirror.n_actions} actions; "
                f"the network reads frames of shape {self.obs_shape} and has {self.n_actions} "
                "actions"
            )
        features = torch.zeros(self.features, self.features)
        for j, (i, sign) in enumerate(zip(mirror.feature_order, mirror.feature_signs, strict=True)):
            features[i, j] = sign  # (x @ M)[..., j] = sign_j * x[..., i]
        actions = torch.zeros(self.n_actions, self.n_actions)
        for a, b in enumerate(mirror.action_order):
            actions[b, a] = 1.0  # (q @ P)[:, a] = q[:, b]
        # not persistent: derived from the mirror map, so state dicts stay those of a plain net
        self.register_buffer("mirror_features", features, persistent=False)
        self.register_buffer("mirror_actions", actions, persistent=False)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        q = self._q_values(obs)
        if not self.symmetric:
            return q
        mirrored = obs.reshape(-1, self.frames, self.features) @ self.mirror_features
        return 0.5 * (q + self._q_values(mirrored) @ self.mirror_actions)

    def _q_values(self, obs: torch.Tensor) -> torch.Tensor:
        x = (obs - self.obs_offset) / self.obs_scale
        x = x.reshape(-1, self.frames, self.features)  # (B, T, F)
        h = self.trunk(self.fusion(x))
        if self.dueling:
            adv = self.advantage(h)
            return self.value(h) + adv - adv.mean(dim=1, keepdim=True)
        return self.q(h)
