"""Physics of N simulated drones: the shared double integrator under limits and optional realism,
or (``realism.plant = "crazyflow"``) crazyflow Crazyflies behind the radio bridge's setpoint path."""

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

    def substep(self, acc_cmd: np.ndarray, h: float) -> np.ndarray:
        """Apply commands for ``h`` s, a slot of a control period (``mission.phases``: each drone's
        command changes at its own slot). The plain double integrator only: the scenario refuses
        phases with latency or lag, and with neither ``step`` is ``substep`` over the whole period."""
        cmd = self.sanitize(acc_cmd)
        self.acc = cmd
        self.pos, self.vel = step(self.pos, self.vel, cmd, h)
        self.vel = clip_norm(self.vel, self.v_max)
        return cmd


class CrazyflowPhysics(SwarmPhysics):
    """The same interface, with crazyflow Crazyflies (``simulator/crazyflow.py``) as the drones.

    Each control period, as the radio bridge does for a real Crazyflie, a drone's acceleration is
    integrated into full-state setpoints from the reference (``swarm_common/setpoints.py``; re-anchored
    at the drone only if it strayed), streamed at the fleet's default setpoint rate; the Mellinger controller tracks them. The
    drones start hovering at their start positions (after ``SETTLE`` s of hover before tick 0).
    Latency and noise from the scenario's realism still apply; its acceleration lag does not (the
    drone has its own). ``reference``: each drone's latest setpoint position, what it was asked
    to be at."""

    SETTLE = 2.0  # s of hovering at the start before the flight

    def __init__(self, scenario: Scenario, start: np.ndarray, seed: int = 0) -> None:
        from swarm_common.setpoints import SetpointIntegrator
        from simulator.crazyflow import BLOCK, CrazyflowFleet, full_state
        from swarm_common.fleet import Flight

        super().__init__(scenario, start, seed)
        self.full_state, self.block = full_state, BLOCK
        flight = Flight(v_max=self.v_max, a_max=self.a_max, z_min=0.0, z_max=scenario.region.z_max + 1.0)
        self.integrators = [SetpointIntegrator(flight) for _ in range(self.n)]
        blocks = int(round(self.dt / BLOCK))
        if blocks < 1 or abs(blocks * BLOCK - self.dt) > 1e-9:
            from swarm_common.schema import ConfigError

            raise ConfigError(f"mission.dt = {self.dt}: the crazyflow plant steps in {BLOCK * 1000:.0f} ms blocks; "
                              "give dt as a multiple of that")
        per_setpoint = max(1, int(round(1.0 / flight.setpoint_rate / BLOCK)))  # blocks between setpoints
        # The blocks of one control period, a setpoint before each chunk (the last one shorter if need be).
        self.chunks = [min(per_setpoint, blocks - k) for k in range(0, blocks, per_setpoint)]
        self.fleet = CrazyflowFleet(self.pos, scenario.realism.crazyflow_drone)
        hover = self.pos.copy()
        for i in range(self.n):
            self.fleet.command(i, full_state(hover[i], np.zeros(3), np.zeros(3)))
        self.pos, self.vel, _ = self.fleet.fly(int(round(self.SETTLE / BLOCK)))
        for i, integrator in enumerate(self.integrators):  # the reference the drone hovers under
            integrator.anchor(hover[i], np.zeros(3))
        self.reference = hover

    def substep(self, acc_cmd: np.ndarray, h: float) -> np.ndarray:
        from swarm_common.schema import ConfigError

        raise ConfigError("the crazyflow plant steps whole control periods (mission.phases needs the double integrator)")

    def step(self, acc_cmd: np.ndarray) -> np.ndarray:
        cmd = self.sanitize(acc_cmd)
        self.pending.append(cmd)
        applied = self.pending.popleft() if len(self.pending) > self.realism.latency_steps else np.zeros_like(cmd)
        for i, integrator in enumerate(self.integrators):
            integrator.follow(self.pos[i], self.vel[i])  # as the radio bridge does
            integrator.command(applied[i])
        for chunk in self.chunks:
            for i, integrator in enumerate(self.integrators):
                ref = integrator.step(chunk * self.block)
                self.reference[i] = ref.pos
                self.fleet.command(i, self.full_state(ref.pos, ref.vel, ref.acc))
            self.pos, self.vel, _ = self.fleet.fly(chunk)
        self.acc = applied
        return cmd


def make_physics(scenario: Scenario, start: np.ndarray, seed: int = 0) -> SwarmPhysics:
    """The scenario's plant (``realism.plant``)."""
    if scenario.realism.plant == "crazyflow":
        return CrazyflowPhysics(scenario, start, seed)
    return SwarmPhysics(scenario, start, seed)
