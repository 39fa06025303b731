"""The beam search over action sequences that both model-predictive controllers run: the
sensor-only ``ModelPredictiveController`` (in the body frame of the decision, against the
obstacle centres its echoes imply) and the privileged ``PrivilegedMPC`` (in the earth frame,
against the true obstacles).

A sequence of ``horizon`` actions is simulated with the vessel model (one RK4 step per control
interval) from a start state and thrust. It scores its penalties -- ``COLLISION_PENALTY`` per
predicted point (step ends and midpoints) inside a collision disc, ``w_clear`` per m of
clearance under ``margin``, ``SPEED_PENALTY`` per m/s of surge above ``max_speed`` -- plus the
route map's cost-to-go from its end and ``w_heading`` per rad between its final heading and the
route's first leg; entering the goal disc earns ``REACH_BONUS`` and is scored by when. After
each expansion past ``width`` sequences the best ``width`` are kept (with ``per_action``, the
best ``width / 4`` of each first action, so that every first action keeps a score).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..env.observation import ACTIONS
from ..plant.model import VesselModel
from ..util import checks
from ..world.geometry import wrap_angle

COLLISION_PENALTY = 1000.0  # per predicted point inside a collision disc
REACH_BONUS = 1000.0  # for a plan that enters the goal disc
GOAL_MARGIN = 0.1  # m: a plan reaches the goal this far inside its disc
SPEED_PENALTY = 50.0  # per step and m/s above max_speed
_SIGNS = np.array(ACTIONS)


@dataclass(frozen=True)
class SearchSettings:
    horizon: int = 6
    width: int = 32
    max_speed: float = 0.9  # m/s
    margin: float = 0.15  # m of clearance wanted beyond a collision disc
    w_clear: float = 10.0  # per m of clearance under the margin
    w_heading: float = 0.5  # m per rad off the route's first leg

    def __post_init__(self) -> None:
        object.__setattr__(self, "horizon", checks.count("horizon", self.horizon))
        object.__setattr__(self, "width", checks.count("width", self.width))
        object.__setattr__(self, "max_speed", checks.positive("max_speed", self.max_speed))
        for name in ("margin", "w_clear", "w_heading"):
            object.__setattr__(self, name, checks.non_negative(name, getattr(self, name)))


class ActionSearch:
    """The beam search of one controller: its model, settings and action table."""

    def __init__(
        self,
        model: VesselModel,
        settings: SearchSettings,
        dt: float,
        delta_thrust: float,
        rudder_moment: float,
        thrust_range: tuple[float, float],
        *,
        per_action: bool = False,
    ):
        self.model, self.settings, self.dt = model, settings, dt
        self.thrust_steps = _SIGNS[:, 0] * delta_thrust
        self.rudder = _SIGNS[:, 1] * rudder_moment
        self.thrust_range = thrust_range
        self.per_action = per_action
        if per_action and settings.width % len(ACTIONS):
            raise ValueError(f"width = {settings.width} must be a multiple of {len(ACTIONS)}")

    @classmethod
    def for_observation(
        cls, model: VesselModel, settings: SearchSettings, dt: float, observation, **kwargs
    ) -> ActionSearch:
        """The search over the actions of an observation config (``ObservationConfig``)."""
        return cls(
            model,
            settings,
            dt,
            observation.delta_thrust,
            observation.rudder_moment,
            observation.thrust_range,
            **kwargs,
        )

    def run(
        self,
        state,
        thrust: float,
        centres,
        collision,
        goal,
        goal_radius,
        route,
        disturbance=(0.0, 0.0, 0.0),
        t: float = 0.0,
    ):
        """(first action, score) of every sequence kept at the end.

        ``state``: six one-element arrays (x, y, psi, u, v, r) in the planning frame;
        ``thrust``: the thrust before the first action; ``centres`` (2, M) and ``collision``
        (a distance, or one per centre): the collision discs; ``goal`` and ``goal_radius``: the
        goal disc; ``route``: a ``RouteMap`` in the same frame; ``disturbance``: a generalised
        force, or a function of the time (from ``t``) giving one."""
        s = self.settings
        gx, gy = goal
        lo, hi = self.thrust_range
        thrust = np.array([float(thrust)])
        first = np.zeros(1, dtype=int)
        penalty = np.zeros(1)
        reach_time = np.full(1, np.inf)
        score = np.zeros(1)
        per_centre = np.ndim(collision) > 0
        for k in range(s.horizon):
            n = len(thrust)
            state = tuple(np.repeat(a, 4) for a in state)
            actions = np.tile(np.arange(4), n)
            first = actions if k == 0 else np.repeat(first, 4)
            thrust = np.clip(np.repeat(thrust, 4) + self.thrust_steps[actions], lo, hi)
            penalty, reach_time = np.repeat(penalty, 4), np.repeat(reach_time, 4)
            x0, y0 = state[0], state[1]
            state = self.model.step(
                state, thrust, self.rudder[actions], self.dt, disturbance, t + k * self.dt
            )
            x, y, psi, u = state[:4]
            penalty = penalty + SPEED_PENALTY * np.maximum(0.0, u - s.max_speed)
            for qx, qy, tq in ((0.5 * (x0 + x), 0.5 * (y0 + y), k + 0.5), (x, y, k + 1.0)):
                if centres.shape[1]:
                    gaps = np.hypot(qx[:, None] - centres[0], qy[:, None] - centres[1])
                    clearance = (gaps - collision).min(1) if per_centre else gaps.min(1) - collision
                    penalty = penalty + s.w_clear * np.maximum(0.0, s.margin - clearance)
                    penalty = penalty + COLLISION_PENALTY * (clearance < 0.0)
                inside = np.hypot(gx - qx, gy - qy) < goal_radius
                reach_time = np.where(inside & np.isinf(reach_time), tq, reach_time)
            last = k == s.horizon - 1
            if len(thrust) <= s.width and not last:
                continue  # nothing to prune yet, so nothing to score
            to_go, leg = route.cost_to_go(x, y)
            score = penalty + to_go + s.w_heading * np.abs(wrap_angle(leg - psi))
            reached = np.isfinite(reach_time)
            # a plan that reaches the goal is scored by when, and by staying near it after
            near = np.hypot(gx - x, gy - y)
            score = np.where(reached, penalty - REACH_BONUS + reach_time + near, score)
            if not last and len(score) > s.width:
                keep = self._keep(score, first)
                state = tuple(a[keep] for a in state)
                thrust, first, penalty = thrust[keep], first[keep], penalty[keep]
                reach_time, score = reach_time[keep], score[keep]
        return first, score

    def _keep(self, score: np.ndarray, first: np.ndarray) -> np.ndarray:
        width = self.settings.width
        if not self.per_action:
            return np.argpartition(score, width)[:width]
        per, keep = width // len(ACTIONS), []
        for a in range(len(ACTIONS)):
            idx = np.flatnonzero(first == a)
            if len(idx) > per:
                idx = idx[np.argpartition(score[idx], per)[:per]]
            keep.append(idx)
        return np.concatenate(keep)


def best_action(first: np.ndarray, score: np.ndarray) -> int:
    """The first action of the best-scoring sequence."""
    return int(first[np.argmin(score)])


def action_scores(first: np.ndarray, score: np.ndarray) -> np.ndarray:
    """Per first action, the score of its best sequence (+inf when none was kept)."""
    out = np.full(len(ACTIONS), np.inf)
    np.minimum.at(out, first, score)
    return out


def one_state(x: float, y: float, psi: float, u: float, v: float, r: float) -> tuple:
    """A state as the search takes it: six one-element arrays."""
    return tuple(np.array([float(a)]) for a in (x, y, psi, u, v, r))
