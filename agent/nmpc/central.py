"""The paper's centralized NMPC: one problem over all N drones, solved by one process."""

from __future__ import annotations

import numpy as np

from agent.controller import ControlOutput
from agent.nmpc.core import NmpcCore, ObstacleSlots, SidewaysGuess
from agent.nmpc.problem import OBSTACLE_SLOT, ProblemShape
from swarm_common.geometry import nearest_neighbours, pairwise_distances
from swarm_common.scenario import Scenario


def central_shape(scenario: Scenario, n_agents: int | None = None) -> ProblemShape:
    prm = scenario.nmpc
    return ProblemShape(agents=n_agents or scenario.swarm.n_agents, external=0, horizon=prm.horizon,
                        control_horizon=prm.control_steps, obstacle_slots=prm.obstacle_slots,
                        dt=scenario.mission.dt)


class CentralizedSolver:
    """Separation over each drone's K nearest (re-chosen every step), collisions over all pairs."""

    def __init__(self, scenario: Scenario, obstacles: np.ndarray, kind: str | None = None,
                 compile: bool | None = None, n_agents: int | None = None, enforce_deadline: bool = False) -> None:
        self.shape = central_shape(scenario, n_agents)
        self.core = NmpcCore(scenario, self.shape, kind, compile, enforce_deadline)
        self.obstacles = obstacles
        self.k = scenario.swarm.neighbours
        self.w_sep = scenario.nmpc.w_sep
        self.sensing_radius = scenario.nmpc.sensing_radius
        self.clearance = scenario.obstacle_clearance
        self.d_agent = scenario.d_agent
        self.u_ref = scenario.mission.direction
        n = self.shape.agents
        self.sideways = SidewaysGuess(self.shape.horizon, self.shape.obstacle_slots, n - 1)
        self.slots = ObstacleSlots(obstacles, self.sensing_radius, self.shape.obstacle_slots, self.clearance)

    def parameters(self, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
        n = self.shape.agents
        sep_w = np.zeros((n, n))  # row i: weights of drone i over the others
        if n > 1:
            nbr = nearest_neighbours(pairwise_distances(pos), self.k)
            for i in range(n):
                sep_w[i, nbr[i]] = self.w_sep / nbr.shape[1]
        slots = np.stack([self.slots(p) for p in pos])
        return self.core.problem.layout.pack(
            x0=np.hstack([pos, vel]), sep_w=sep_w, obs=slots, scalars=self.core.scalars,
        )

    def break_symmetry(self, w0: np.ndarray, params: np.ndarray, vel: np.ndarray) -> np.ndarray:
        """``core.SidewaysGuess`` for every drone, against the others' guesses and its cylinders."""
        layout, n = self.core.problem.layout, self.shape.agents
        slots = params[layout.slices["obs"]].reshape(n, -1, OBSTACLE_SLOT)
        index = self.core.pos_index[1:]  # (P, n, 3)
        guess = w0[index]
        out = w0.copy()
        for i in range(n):
            others = np.delete(guess, i, axis=1)
            out[index[:, i]] = self.sideways(guess[:, i], vel[i], self.u_ref, slots[i], others, self.d_agent)
        return out

    def solve(self, t: float, pos: np.ndarray, vel: np.ndarray) -> list[ControlOutput]:
        x0 = np.hstack([pos, vel])
        if not np.isfinite(x0).all():
            return self.core.solve(x0, np.zeros(self.core.problem.layout.size), t)
        params = self.parameters(pos, vel)
        return self.core.solve(x0, params, t, lambda w0: self.break_symmetry(w0, params, vel))


class CentralizedPolicy:
    """In-process policy wrapper: the whole swarm from one solve per step."""

    def __init__(self, world, kind: str | None = None, compile: bool | None = None) -> None:
        self.solver = CentralizedSolver(world.scenario, world.obstacles, kind, compile)

    def act(self, t: float, pos: np.ndarray, vel: np.ndarray) -> list[ControlOutput]:
        return self.solver.solve(t, pos, vel)
