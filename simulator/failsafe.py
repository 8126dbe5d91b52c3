"""A simulated drone's failsafe, as the radio bridge runs it for a real one (``radio_bridge/phases.py``).

Without a controller (its liveliness token gone, or its setpoints stale) a drone brakes and
hovers; if none is back within ``hover_timeout`` it lands where it is, descending over
``land_duration``, and stays down whatever comes back. The timings are the crazyflies file's
defaults (``swarm_common.fleet.Flight``), so a simulated loss costs what a real one would.
"""

from __future__ import annotations

import numpy as np

from swarm_common.dynamics import clip_norm
from swarm_common.fleet import Flight

FLYING, HOVERING, LANDING, LANDED = "flying", "hovering", "landing", "landed"
GROUND = 0.01  # m: below this a landing drone is down


class Failsafe:
    """Per drone: flying, hovering (since when), landing, landed; decided on the simulated clock."""

    def __init__(self, drones: list[str], a_max: float, dt: float, settings: Flight | None = None) -> None:
        settings = settings or Flight()
        self.hover_timeout, self.land_duration = settings.hover_timeout, settings.land_duration
        self.a_max, self.dt = a_max, dt
        self.phase = {d: FLYING for d in drones}
        self.since: dict[str, float] = {}
        self.descent: dict[str, float] = {}

    def update(self, t: float, controlled: dict[str, bool], pos: np.ndarray, index: dict[str, int]) -> list[str]:
        """Advance every drone's phase at ``t``; returns the events (``hovering``,
        ``controller-recovered``, ``landing``, ``landed``) as ``what:drone`` strings."""
        events = []
        for d, phase in self.phase.items():
            z = float(pos[index[d], 2])
            if phase == FLYING and not controlled[d]:
                self.phase[d], self.since[d] = HOVERING, t
                events.append(f"{HOVERING}:{d}")
            elif phase == HOVERING and controlled[d]:
                self.phase[d] = FLYING
                events.append(f"controller-recovered:{d}")
            elif phase == HOVERING and t - self.since[d] >= self.hover_timeout:
                self.phase[d] = LANDING
                self.descent[d] = max(z / self.land_duration, 0.1)
                events.append(f"{LANDING}:{d}")
            elif phase == LANDING and z <= GROUND:
                self.phase[d] = LANDED
                events.append(f"{LANDED}:{d}")
        return events

    def overrides(self, d: str) -> bool:
        """True while the failsafe, not the controller, flies ``d`` (landing or landed)."""
        return self.phase[d] in (LANDING, LANDED)

    def acceleration(self, d: str, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
        """Landing: down at the descent speed, slowing near the ground; landed: at rest."""
        if self.phase[d] == LANDED:
            target = np.zeros(3)
        else:
            target = np.array([0.0, 0.0, -min(self.descent[d], max(float(pos[2]), 0.0) / (2 * self.dt))])
        return clip_norm((target - vel) / self.dt, self.a_max)

    def ever_lost(self) -> list[str]:
        """Drones that landed or are landing: lost for good."""
        return [d for d, phase in self.phase.items() if phase in (LANDING, LANDED)]
