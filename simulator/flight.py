"""The quick single-process flight: physics plus a swarm policy, stepped in one loop.

A *policy* maps the measured swarm state to one ``ControlOutput`` per drone. ``DecentralizedPolicy``
runs one controller per drone on exactly the information it would get over the bus (neighbour
plans published at the previous step); the centralized NMPC is another policy.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

import numpy as np

from agent.controller import ControlOutput, Controller, Observation, Plan
from agent.observation import Heard, build_observation, choose_neighbours
from simulator.physics import make_physics
from swarm_common.cli import ProgressLine
from swarm_common.runrecord import Trajectory
from swarm_common.wire import drone_ids
from swarm_common.world import World


class SwarmPolicy(Protocol):
    def act(self, t: float, pos: np.ndarray, vel: np.ndarray) -> Sequence[ControlOutput]: ...


class DecentralizedPolicy:
    """One controller per drone; each sees the plans its neighbours published one step earlier.

    Observations follow the bus agent's rule (``agent/observation.py``): the same neighbour
    choice, plan staleness and cooperative flag, with every message delivered on time.
    """

    def __init__(self, controllers: Sequence[Controller], world: World) -> None:
        self.controllers = list(controllers)
        self.ids = drone_ids(len(self.controllers))
        self.obstacles = world.obstacles
        self.k = world.scenario.swarm.neighbours
        self.comm_radius = world.scenario.swarm.comm_radius
        self.plan_timeout = world.scenario.nmpc.plan_timeout
        self.plans: list[Plan | None] = [None] * len(self.controllers)
        self.first_step = True

    def observations(self, t: float, pos: np.ndarray, vel: np.ndarray) -> list[Observation]:
        """Each drone's observation of the swarm at ``t``, from the plans published at the last step."""
        out = []
        for i in range(len(pos)):
            others = [j for j in range(len(pos)) if j != i]
            chosen = [others[j] for j in choose_neighbours(pos[i], pos[others], self.k, self.comm_radius)]
            heard = [Heard(self.ids[j], t, pos[j], vel[j], self.plans[j]) for j in chosen]
            obs, _ = build_observation(t, pos[i], vel[i], heard, self.obstacles, self.plan_timeout, self.first_step)
            out.append(obs)
        return out

    def act(self, t: float, pos: np.ndarray, vel: np.ndarray) -> list[ControlOutput]:
        observations = self.observations(t, pos, vel)
        commands = [c.compute(o) for c, o in zip(self.controllers, observations)]
        self.plans = [c.plan for c in commands]
        self.first_step = False
        return commands


@dataclass
class FlightResult:
    trajectory: Trajectory
    completed: bool
    wall_time: float
    steps: int


def fly(
    world: World,
    policy: SwarmPolicy,
    progress: Callable[..., None] | None = None,
) -> FlightResult:
    """Fly until every drone crossed the arrival plane or the duration cap; record everything."""
    scenario = world.scenario
    physics = make_physics(scenario, world.start, seed=world.seed)
    dt, n = scenario.mission.dt, physics.n
    max_steps = int(round(scenario.mission.duration / dt))
    u_ref = np.asarray(scenario.mission.direction)
    t_log, pos_log, vel_log, acc_log = [], [], [], []
    solve_time, status, violation, iterations = [], [], [], []
    crossed = np.zeros(n, dtype=bool)
    wall_start = time.perf_counter()
    k = 0
    for k in range(max_steps + 1):
        t = k * dt
        t_log.append(t)
        pos_log.append(physics.pos.copy())
        vel_log.append(physics.vel.copy())
        crossed |= physics.pos @ u_ref >= scenario.arrival
        if crossed.all() or k == max_steps:
            if progress is not None:
                progress(k, max_steps, float(np.min(physics.pos @ u_ref)), True)
            acc_log.append(np.zeros((n, 3)))
            solve_time.append(np.zeros(n))
            status.append(np.zeros(n, dtype=np.int8))
            violation.append(np.zeros(n))
            iterations.append(np.zeros(n, dtype=np.int32))
            break
        commands = policy.act(t, *physics.measured())
        acc_log.append(physics.step(np.array([c.acc for c in commands])))
        solve_time.append([c.stats.solve_time for c in commands])
        status.append([c.stats.status for c in commands])
        violation.append([c.stats.violation for c in commands])
        iterations.append([c.stats.iterations for c in commands])
        if progress is not None:
            progress(k, max_steps, float(np.min(physics.pos @ u_ref)))
    trajectory = Trajectory(
        t=np.array(t_log),
        pos=np.array(pos_log),
        vel=np.array(vel_log),
        acc_cmd=np.array(acc_log),
        extra={
            "solve_time": np.array(solve_time, dtype=float),
            "status": np.array(status, dtype=np.int8),
            "violation": np.array(violation, dtype=float),
            "iterations": np.array(iterations, dtype=np.int32),
        },
    )
    return FlightResult(trajectory, bool(crossed.all()), time.perf_counter() - wall_start, k)


def print_progress(stream: ProgressLine | None = None) -> Callable[..., None]:
    """A one-line progress display: step, simulated time, progress of the last drone; redrawn at
    most twice a second, and once more at the end (``done``) with how the flight ended, then left."""
    line = stream or ProgressLine()
    last = [0.0]

    def show(step: int, max_steps: int, rear: float, done: bool = False) -> None:
        now = time.perf_counter()
        if now - last[0] > 0.5 or done:
            last[0] = now
            if not done:
                why = f"ends when every drone has crossed; at most {max_steps}"
            else:
                why = "every drone has crossed" if step < max_steps else "the step cap"
            line.show(f"  step {step:5d} ({why})  rear drone at x = {rear:6.2f} m" + " " * 20, final=done)
            if done:
                line.end()

    return show
