"""Acceleration setpoints -> full-state setpoints, as the paper flew them: by integration.

The agents command an acceleration once per control step (dt = 0.1 s). The Crazyflie's own
position controller wants a reference (position, velocity, acceleration feed-forward) at a
higher rate. Each new acceleration is integrated with the double integrator until the next one,
from the reference where it is (``follow``): a drone's position controller holds a small steady
offset from its reference (its mass parameter leaves out a deck, a battery), and a reference
re-anchored at the measured state every step would never let it build up, so the drone would
sink (found with the crazyflow plant). A drone that strayed from its reference by more than
``REANCHOR_DISTANCE`` or ``REANCHOR_SPEED`` gets its reference anchored at the measured state
again (so the acceleration acts on the drone as it is, which is what the NMPC assumed). Every
reference respects the flight limits: |a| <= a_max, |v| <= v_max, z in [z_min, z_max].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from swarm_common.fleet import Flight
from swarm_common.dynamics import braking_acceleration, clip_norm


REANCHOR_DISTANCE = 0.2  # m between the drone and its reference: beyond, the reference starts again at the drone
REANCHOR_SPEED = 0.5  # m/s between their velocities: the same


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

    def follow(self, pos: np.ndarray, vel: np.ndarray) -> bool:
        """Before a new acceleration: go on from the reference, unless the drone at (pos, vel)
        is more than ``REANCHOR_DISTANCE`` from it or ``REANCHOR_SPEED`` off its velocity; then
        anchor there. True if it anchored."""
        pos, vel = np.asarray(pos, float), np.asarray(vel, float)
        if (np.linalg.norm(pos - self.ref.pos) > REANCHOR_DISTANCE
                or np.linalg.norm(vel - self.ref.vel) > REANCHOR_SPEED):
            self.anchor(pos, vel)
            return True
        return False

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
