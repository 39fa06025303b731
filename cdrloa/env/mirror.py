"""Port-starboard mirror symmetry of an observation and of the actions (pure numpy).

Reflecting the whole world in the vessel's centre line maps one episode onto another that is
just as possible: the hull, the plant and the sonar are symmetric, so a transition seen with an
obstacle to port is, mirrored, a transition with it to starboard. ``DQNConfig.mirror_augment``
trains on both; the map itself (which feature goes where, which change sign, which action
becomes which) comes from the observation layout (``ObservationConfig.mirror``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ObservationMirror:
    """``observations(obs)[..., j] = feature_signs[j] * obs[..., feature_order[j]]`` on the last
    axis (the features of a frame), and ``actions(a) = action_order[a]``. Both maps are
    involutions: mirroring twice gives back what was mirrored."""

    feature_order: tuple[int, ...]
    feature_signs: tuple[float, ...]
    action_order: tuple[int, ...]

    def __post_init__(self) -> None:
        order, signs, actions = (
            tuple(x) for x in (self.feature_order, self.feature_signs, self.action_order)
        )
        n = len(order)
        problems = []
        if sorted(order) != list(range(n)):
            problems.append(f"feature_order {order} is not a permutation of 0..{n - 1}")
        elif any(order[order[j]] != j for j in range(n)):
            problems.append(f"feature_order {order} does not map back onto itself")
        if len(signs) != n or any(s not in (1.0, -1.0) for s in signs):
            problems.append(f"feature_signs {signs} must be {n} values of +1 or -1")
        elif n and any(signs[j] != signs[order[j]] for j in range(n)):
            problems.append(f"feature_signs {signs} differ between features that swap")
        m = len(actions)
        if sorted(actions) != list(range(m)) or any(actions[actions[a]] != a for a in range(m)):
            problems.append(
                f"action_order {actions} is not a permutation that maps back onto itself"
            )
        if problems:
            raise ValueError("ObservationMirror: " + "; ".join(problems))
        object.__setattr__(self, "feature_order", tuple(int(j) for j in order))
        object.__setattr__(self, "feature_signs", tuple(float(s) for s in signs))
        object.__setattr__(self, "action_order", tuple(int(a) for a in actions))
        object.__setattr__(self, "_order", np.array(self.feature_order, dtype=np.int64))
        object.__setattr__(self, "_signs", np.array(self.feature_signs, dtype=np.float32))
        object.__setattr__(self, "_actions", np.array(self.action_order, dtype=np.int64))

    @property
    def n_features(self) -> int:
        return len(self.feature_order)

    @property
    def n_actions(self) -> int:
        return len(self.action_order)

    def observations(self, obs: np.ndarray) -> np.ndarray:
        """The mirrored observation(s), a new float32 array of ``obs``'s shape."""
        obs = np.asarray(obs)
        if obs.shape[-1:] != (self.n_features,):
            raise ValueError(
                f"obs has shape {obs.shape}; the mirror maps {self.n_features} features on the "
                "last axis"
            )
        return (obs[..., self._order] * self._signs).astype(np.float32, copy=False)

    def actions(self, actions) -> np.ndarray:
        """The mirrored action index(es), int64."""
        return self._actions[np.asarray(actions, dtype=np.int64)]

    def to_dict(self) -> dict[str, list]:
        return {
            "feature_order": list(self.feature_order),
            "feature_signs": list(self.feature_signs),
            "action_order": list(self.action_order),
        }

    @classmethod
    def from_dict(cls, data: dict) -> ObservationMirror:
        return cls(data["feature_order"], data["feature_signs"], data["action_order"])
