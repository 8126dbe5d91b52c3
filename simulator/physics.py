"""Physics of N simulated drones: the shared double integrator under limits and optional realism."""

from __future__ import annotations

from collections import deque

import numpy as np

from swarm_common.dynamics import clip_norm, step
from swarm_common.scenario import Scenario


class SwarmPhysics:
    """Steps all drones from acceleration commands; the true state lives here and only here.

    Limits are enforced as norms (``a_max`` on the command, ``v_max`` on the velocity). Optional
    realism from the scenario: command latency, first-order acceleration lag, estimate noise.
    A command that is not finite is replaced by braking, so a bad controller cannot corrupt state.
    """

    def __init__(self, scenario: Scenario, start: np.ndarray, seed: int = 0) -> None:
        self.dt = scenario.mission.dt
        self.v_max = scenario.limits.v_max
        self.a_max = scenario.limits.a_max
        self.realism = scenario.realism
        self.pos = np.array(start, dtype=float)
        self.vel = np.zeros_like(self.pos)
        self.acc = np.zeros_like(self.pos)
        self.rng = np.random.default_rng([seed, 0x5E15])
        self.pending: deque[np.ndarray] = deque()
        self.rejected_commands = 0

    @property
    def n(self) -> int:
        return len(self.pos)

    def measured(self) -> tuple[np.ndarray, np.ndarray]:
        """State estimate handed to controllers (true state plus the configured noise)."""
        pos, vel = self.pos.copy(), self.vel.copy()
        if self.realism.pos_noise > 0:
            pos += self.rng.normal(0.0, self.realism.pos_noise, pos.shape)
        if self.realism.vel_noise > 0:
            vel += self.rng.normal(0.0, self.realism.vel_noise, vel.shape)
        return pos, vel

    def sanitize(self, acc_cmd: np.ndarray) -> np.ndarray:
        """Commands within the acceleration limit; non-finite rows become braking."""
        acc_cmd = np.array(acc_cmd, dtype=float).reshape(self.n, 3)
        bad = ~np.isfinite(acc_cmd).all(axis=1)
        if bad.any():
            self.rejected_commands += int(bad.sum())
            acc_cmd[bad] = -self.vel[bad] / self.dt
        return clip_norm(acc_cmd, self.a_max)

    def step(self, acc_cmd: np.ndarray) -> np.ndarray:
        """Apply one control period of commands; returns the commands as applied (after limits)."""
        cmd = self.sanitize(acc_cmd)
        self.pending.append(cmd)
        applied = self.pending.popleft() if len(self.pending) > self.realism.latency_steps else np.zeros_like(cmd)
        if self.realism.acc_lag_tau > 0:
            self.acc += (1.0 - np.exp(-self.dt / self.realism.acc_lag_tau)) * (applied - self.acc)
        else:
            self.acc = applied
        self.pos, self.vel = step(self.pos, self.vel, self.acc, self.dt)
        self.vel = clip_norm(self.vel, self.v_max)
        return cmd
