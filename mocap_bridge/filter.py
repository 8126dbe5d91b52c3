"""One rigid body's state estimate from its motion-capture positions (pure logic, no I/O).

Velocity: the finite difference of consecutive accepted positions, through a first-order
low-pass filter with cutoff ``f_c`` (time constant ``tau = 1 / (2 pi f_c)``) discretised
exactly for the frame interval at hand::

    v_raw = (p_k - p_{k-1}) / dt_k            dt_k = t_k - t_{k-1} (source time stamps)
    alpha = 1 - exp(-dt_k / tau)
    v_k   = v_{k-1} + alpha (v_raw - v_{k-1})

Because ``alpha`` follows ``dt_k``, irregular or dropped frames give the same estimate as
regular ones: from a track started at t_0 (velocity 0 on the first frame), a body moving
at constant velocity ``u`` reads ``u (1 - exp(-(t - t_0) / tau))`` however it was sampled.

Outliers: a frame whose jump from the last accepted position implies a speed above
``max_speed`` is rejected and the estimate kept. Once ``reinit_after`` such frames in a row
agree with each other (each within ``max_speed`` of the previous outlier), the body really
moved (a lost and regained track, a swapped marker set): the next agreeing frame
re-initialises the track there (velocity 0). Non-finite positions and time stamps that do
not increase are rejected too.

Timeout: a track with no accepted frame for ``timeout`` seconds of the local clock is lost;
the next finite frame re-initialises it (``Outcome.RECOVERED``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from swarm_common.schema import spec


@dataclass(frozen=True)
class FilterConfig:
    """Velocity filter, outlier rejection and timeout of every body."""

    cutoff_hz: float = spec(5.0, lo=0.05, hi=200.0, doc="velocity low-pass cutoff, Hz")
    max_speed: float = spec(5.0, lo=0.1, hi=100.0, doc="frames implying a faster jump are rejected, m/s")
    reinit_after: int = spec(5, lo=1, hi=10000, doc="consecutive agreeing outliers that re-initialise the track")
    timeout: float = spec(0.3, lo=0.01, hi=60.0, doc="no accepted frame this long: the body is lost, s")

    @property
    def tau(self) -> float:
        """Time constant of the velocity low-pass, s."""
        return 1.0 / (2.0 * math.pi * self.cutoff_hz)


class Outcome(str, Enum):
    """What one frame did to a track."""

    INITIALISED = "initialised"  # first frame of the body
    ACCEPTED = "accepted"
    REINITIALISED = "reinitialised"  # after reinit_after agreeing outliers
    RECOVERED = "recovered"  # first frame after the track was lost
    REJECTED_SPEED = "rejected-speed"
    REJECTED_NONFINITE = "rejected-nonfinite"
    REJECTED_ORDER = "rejected-order"  # time stamp not after the last accepted frame

    @property
    def rejected(self) -> bool:
        return self.value.startswith("rejected")


@dataclass(frozen=True)
class Estimate:
    """A body's latest estimate: position and filtered velocity at source time ``t``."""

    pos: np.ndarray
    vel: np.ndarray
    t: float  # source time stamp of the last accepted frame, s
    seen: float  # local clock when it arrived, s


class BodyTrack:
    """The estimate of one body, updated frame by frame; see the module docstring."""

    def __init__(self, config: FilterConfig) -> None:
        self.config = config
        self.estimate: Estimate | None = None
        self.lost = False
        self.outlier_streak = 0
        self._last_outlier: tuple[float, np.ndarray] | None = None

    @property
    def tracked(self) -> bool:
        """Seen, and not lost since."""
        return self.estimate is not None and not self.lost

    def update(self, t: float, pos, now: float) -> Outcome:
        """Feed one frame (source time ``t``, position, local clock ``now``); return what it did."""
        pos = np.array(pos, dtype=float)  # a copy: the caller may reuse its buffer
        if pos.shape != (3,) or not np.isfinite(pos).all() or not math.isfinite(t):
            return Outcome.REJECTED_NONFINITE
        if self.estimate is None:
            self._reset(t, pos, now)
            return Outcome.INITIALISED
        if self.lost:
            self._reset(t, pos, now)
            return Outcome.RECOVERED
        last = self.estimate
        dt = t - last.t
        if dt <= 0.0:
            return Outcome.REJECTED_ORDER
        step = pos - last.pos
        if np.linalg.norm(step) > self.config.max_speed * dt:
            return self._outlier(t, pos, now)
        alpha = 1.0 - math.exp(-dt / self.config.tau)
        vel = last.vel + alpha * (step / dt - last.vel)
        self.estimate = Estimate(pos=pos, vel=vel, t=t, seen=now)
        self.outlier_streak, self._last_outlier = 0, None
        return Outcome.ACCEPTED

    def expire(self, now: float) -> bool:
        """Mark the track lost if it timed out at local time ``now``; True on that transition."""
        if not self.tracked or now - self.estimate.seen <= self.config.timeout:
            return False
        self.lost = True
        return True

    def _outlier(self, t: float, pos: np.ndarray, now: float) -> Outcome:
        previous = self._last_outlier
        agrees = previous is not None and t > previous[0] and \
            np.linalg.norm(pos - previous[1]) <= self.config.max_speed * (t - previous[0])
        self.outlier_streak = self.outlier_streak + 1 if agrees else 1
        self._last_outlier = (t, pos)
        if self.outlier_streak > self.config.reinit_after:
            self._reset(t, pos, now)
            return Outcome.REINITIALISED
        return Outcome.REJECTED_SPEED

    def _reset(self, t: float, pos: np.ndarray, now: float) -> None:
        self.estimate = Estimate(pos=pos, vel=np.zeros(3), t=t, seen=now)
        self.lost = False
        self.outlier_streak, self._last_outlier = 0, None
