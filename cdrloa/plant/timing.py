"""The control loop's timing: actuation delay and sensor latency, one implementation for the
environment, the validator and the privileged controllers.

A command issued at control instant t_k = k T acts from t_k + d (d: the *actuation delay*) until
the next command acts; before the first one acts, the initial command (0 N, 0 N·m) holds. The
pose sensors at t_k (position and heading, hence the goal geometry and the sonar) see the vessel
where it was at t_k - l (l: the *sensor latency*; before t = 0, at its start), while the
velocity sensors (u, v, r) are current. That is what a Jacobi co-simulation at communication
step H gives the controller: one step of delay in the pose -> Sensors hop (l = H) and one in the
Controller -> Vessel hop (d = H), the velocities read straight from the vessel.

d and l may be any length up to ``MAX_DELAY``: a fraction of the interval or several intervals.
The plant's step over each interval is split where a command takes effect and where a pose
sample falls, so the vessel FMU integrates exactly the piecewise-constant input; with d = l = 0
nothing is split and the plant takes one step per interval, as if there were no delay line.
Outcomes (collision, goal) are judged on the true state at the control instants; only what the
controller senses is late.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Protocol

import numpy as np

from ..util import checks

MAX_DELAY = 30.0  # s: longer than an episode (50 x 0.5 s), where a delay means nothing more
_SNAP = 1e-9  # relative: a delay this close to a whole number of intervals is that number


class SteppablePlant(Protocol):
    def step(self, tau_u: float, tau_r: float, dt: float | None = None) -> np.ndarray: ...


def check_delay(name: str, value: object) -> float:
    """``value`` as a delay in seconds, a number in [0, ``MAX_DELAY``]; else ValueError."""
    seconds = checks.non_negative(name, value)
    if seconds > MAX_DELAY:
        raise ValueError(f"{name} = {value!r} must be at most {MAX_DELAY:g} s")
    return seconds


def _split(value: float, interval: float) -> tuple[int, float]:
    """(whole intervals, remainder in [0, interval)); a near-whole number snaps to whole."""
    whole = math.floor(value / interval + _SNAP)
    rest = value - whole * interval
    return whole, (0.0 if rest < _SNAP * interval else rest)


class LoopTiming:
    """The delay line of one control loop. Call ``reset`` at the start of an episode, then
    ``step`` once per control interval with the command just issued."""

    def __init__(
        self, control_interval: float, actuation_delay: float = 0.0, sensor_latency: float = 0.0
    ):
        self.interval = checks.positive("control_interval", control_interval)
        self.actuation_delay = check_delay("actuation_delay", actuation_delay)
        self.sensor_latency = check_delay("sensor_latency", sensor_latency)
        self._delay_whole, self._delay_rest = _split(self.actuation_delay, self.interval)
        self._latency_whole, self._latency_rest = _split(self.sensor_latency, self.interval)
        self.reset(np.zeros(6))

    def reset(self, state) -> None:
        """Starts an episode at instant 0 in ``state`` (x, y, psi, u, v, r), nothing issued."""
        self._issued: deque = deque(maxlen=self._delay_whole + 2)  # (k, tau_u, tau_r)
        self._in_force = (0.0, 0.0)
        start = np.array(state, dtype=float)[:3]
        self._poses: deque = deque([start] * (self._latency_whole + 1))
        self._k = 0

    @property
    def in_force(self) -> tuple[float, float]:
        """(tau_u, tau_r) acting on the plant just before this instant."""
        return self._in_force

    @property
    def last_issued(self) -> tuple[float, float]:
        """(tau_u, tau_r) of the latest command issued, acting yet or not; before any, the
        initial command."""
        return tuple(self._issued[-1][1:]) if self._issued else (0.0, 0.0)

    def pending(self) -> list[tuple[float, float, float]]:
        """(seconds from this instant until it acts, tau_u, tau_r) of every issued command that
        has not acted yet, oldest first (0 s: it acts at this very instant)."""
        out = []
        for k, tau_u, tau_r in self._issued:
            wait = (k - self._k) * self.interval + self.actuation_delay
            if wait > -_SNAP * self.interval:
                out.append((max(wait, 0.0), tau_u, tau_r))
        return out

    def step(self, plant: SteppablePlant, tau_u: float, tau_r: float):
        """Issues (tau_u, tau_r) at this instant and advances ``plant`` to the next one; returns
        (true state, sensed state) there, as new arrays: the sensed state is the pose
        ``sensor_latency`` s earlier with the current velocities (without latency, the true
        state itself)."""
        h = self.interval
        self._issued.append((self._k, tau_u, tau_r))
        # the command issued delay_whole instants ago acts from delay_rest into this interval
        acting = None
        if len(self._issued) > self._delay_whole:
            acting = self._issued[-1 - self._delay_whole][1:]
        cuts: list[tuple[float, bool]] = []  # (offset into the interval, is the pose sample)
        if acting is not None:
            if self._delay_rest == 0.0:
                self._in_force = acting
            else:
                cuts.append((self._delay_rest, False))
        if self._latency_rest:
            cuts.append((h - self._latency_rest, True))
        elapsed, pose = 0.0, None
        for offset, is_pose in sorted(cuts):
            if offset > elapsed:
                state = np.array(plant.step(*self._in_force, offset - elapsed))
                elapsed = offset
            if is_pose:
                pose = state[:3]
            else:
                self._in_force = acting
        state = np.array(plant.step(*self._in_force, h - elapsed))
        self._k += 1
        if not self.sensor_latency:
            return state, state
        self._poses.append(state[:3] if pose is None else pose)
        self._poses.popleft()
        return state, np.concatenate([self._poses[0], state[3:]])
