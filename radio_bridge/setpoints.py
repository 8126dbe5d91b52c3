"""Acceleration setpoints -> full-state setpoints, as the paper flew them: by integration.

The agents command an acceleration once per control step (dt = 0.1 s). The Crazyflie's own
position controller wants a reference (position, velocity, acceleration feed-forward) at a
higher rate. Each new acceleration is anchored at the measured state (so it acts on the drone
as it is, which is what the NMPC assumed) and integrated with the double integrator until the
next one. Every reference respects the flight limits: |a| <= a_max, |v| <= v_max, z in
[z_min, z_max].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from swarm_common.fleet import Flight
from swarm_common.dynamics import braking_acceleration, clip_norm


@dataclass
class FullStateReference:
    """The position, velocity and acceleration streamed to a Crazyflie as one full-state setpoint."""

    pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    vel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    acc: np.ndarray = field(default_factory=lambda: np.zeros(3))


class SetpointIntegrator:
    """One drone's reference, integrated from accelerations at the streaming rate."""

    def __init__(self, flight: Flight) -> None:
        self.flight = flight
        self.ref = FullStateReference()

    def anchor(self, pos: np.ndarray, vel: np.ndarray) -> None:
        """Restart the reference at a measured state."""
        self.ref = FullStateReference(self._clip_pos(np.asarray(pos, float)), clip_norm(np.asarray(vel, float),
                                                                              self.flight.v_max), np.zeros(3))

    def command(self, acc: np.ndarray) -> None:
        """A new acceleration (m/s^2), limited to a_max, held until the next command."""
        self.ref.acc = clip_norm(np.asarray(acc, float), self.flight.a_max)

    def brake(self, dt: float) -> bool:
        """Command the deceleration that stops the reference; True once it is at rest."""
        self.ref.acc = braking_acceleration(self.ref.vel, self.flight.a_max, dt)
        return bool(np.linalg.norm(self.ref.vel) < 1e-3)

    def hold(self) -> None:
        """Stay where the reference is (hover)."""
        self.ref.vel, self.ref.acc = np.zeros(3), np.zeros(3)

    def step(self, dt: float) -> FullStateReference:
        """Advance the reference by dt and return it (within the limits)."""
        ref = self.ref
        vel = clip_norm(ref.vel + dt * ref.acc, self.flight.v_max)
        acc = (vel - ref.vel) / dt if dt > 0 else ref.acc  # what the speed limit leaves of acc
        unclipped = ref.pos + dt * ref.vel + 0.5 * dt * dt * acc
        pos = self._clip_pos(unclipped)
        if pos[2] != unclipped[2]:
            vel[2], acc[2] = 0.0, 0.0  # at an altitude bound: no vertical motion into it
        self.ref = FullStateReference(pos, vel, ref.acc)
        return FullStateReference(pos.copy(), vel.copy(), acc.copy())

    def _clip_pos(self, pos: np.ndarray) -> np.ndarray:
        out = pos.copy()
        out[2] = min(max(out[2], self.flight.z_min), self.flight.z_max)
        return out
