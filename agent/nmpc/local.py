"""The local (decentralized) NMPC: one drone optimises its own plan against its neighbours' plans."""

from __future__ import annotations

import math
from itertools import chain

import numpy as np

from agent.controller import ControlOutput, Observation, predicted_rows
from agent.nmpc import compiled
from agent.nmpc.core import NmpcCore, ObstacleSlots, SidewaysGuess, solver_settings
from agent.nmpc.problem import OBSTACLE_SLOT, ProblemShape
from agent.nmpc.solver import compiled_entry
from swarm_common.scenario import Scenario


def local_shape(scenario: Scenario) -> ProblemShape:
    prm = scenario.nmpc
    return ProblemShape(agents=1, external=scenario.swarm.neighbours, horizon=prm.horizon,
                        control_horizon=prm.control_steps, obstacle_slots=prm.obstacle_slots,
                        dt=scenario.mission.dt)


def compile_notice(scenario: Scenario) -> str | None:
    """For a user about to wait on the agents of ``scenario``: that they compile their solver first,
    when it is not in the cache yet (None: they load it, or do not compile)."""
    return compiled.compile_notice(compiled_entry(local_shape(scenario), solver_settings(scenario)))


class LocalNmpcController:
    """Same interface as the PF controller: ``compute(observation) -> ControlOutput``.

    Neighbours enter as their latest plans shifted to now (constant velocity when they have
    none); the K nearest are used, missing slots are inactive.
    """

    def __init__(self, scenario: Scenario, kind: str | None = None, compile: bool | None = None,
                 enforce_deadline: bool = False) -> None:
        self.shape = local_shape(scenario)
        self.core = NmpcCore(scenario, self.shape, kind, compile, enforce_deadline)
        self.k = scenario.swarm.neighbours
        self.w_sep = scenario.nmpc.w_sep
        self.sensing_radius = scenario.nmpc.sensing_radius
        self.d_agent = scenario.d_agent
        self.clearance = scenario.obstacle_clearance
        self.u_ref = scenario.mission.direction
        self.sideways = SidewaysGuess(self.shape.horizon, self.shape.obstacle_slots, self.k)
        self._slots: ObstacleSlots | None = None  # for the map of the latest observation
        self._layout_order = list(self.core.problem.layout.slices)  # the parameter blocks, as the vector holds them

    def reset(self) -> None:
        """The next step starts cold (the agent was written off by the simulator and comes back)."""
        self.core.reset()

    def parameters(self, obs: Observation) -> np.ndarray:
        """The solve's parameter vector (``ParamLayout``), built in plain Python but for one array: an
        agent steps after 95 ms idle, when each numpy call costs it a few microseconds more (docs/nmpc.md,
        "One agent's control step"). Each neighbour's slot holds its predicted positions, stages 1..P
        (``predicted_rows``), while all of them are finite; otherwise it is inactive, far away."""
        P, k = self.shape.horizon, self.k
        neighbours = list(obs.neighbours)[:k]
        far = tuple(obs.pos + 1e3)  # far away: inactive slots stay harmless
        rows, active, flockmates = [], [], []
        for nbr in neighbours:
            predicted = predicted_rows(nbr, obs.t, P, self.shape.dt)
            live = all(map(math.isfinite, chain.from_iterable(predicted)))
            rows.append(predicted if live else None)
            active.append(1.0 if live else 0.0)
            flockmates.append(float(live) * float(nbr.cooperative))
        rows += [None] * (k - len(rows))
        active += [0.0] * (k - len(active))
        flockmates += [0.0] * (k - len(flockmates))
        total = sum(flockmates)
        sep_w = [0.0] + ([self.w_sep * f / total for f in flockmates] if any(flockmates) else [0.0] * k)
        stages = [slot[1:] if slot is not None else [far] * P for slot in rows]  # per slot, stages 1..P
        ext = list(chain.from_iterable(chain.from_iterable(zip(*stages))))  # stage by stage, slot by slot
        if self._slots is None or self._slots.obstacles is not obs.obstacles:
            self._slots = ObstacleSlots(obs.obstacles, self.sensing_radius, self.shape.obstacle_slots, self.clearance)
        blocks = {"x0": [*obs.pos, *obs.vel], "ext_pos": ext, "ext_active": active, "sep_w": sep_w,
                  "obs": self._slots(obs.pos).ravel().tolist(), "scalars": self.core.scalars.tolist()}
        out = np.array(list(chain.from_iterable(blocks[name] for name in self._layout_order)))
        if len(out) != self.core.problem.layout.size:
            raise AssertionError(f"parameters: {len(out)} numbers for a layout of {self.core.problem.layout.size}")
        return out

    def break_symmetry(self, w0: np.ndarray, params: np.ndarray, vel: np.ndarray) -> np.ndarray:
        """Warm-start convention for symmetric conflicts (``core.SidewaysGuess``), against the
        neighbours' predictions and the cylinders in this drone's slots."""
        layout, P, k = self.core.problem.layout, self.shape.horizon, self.k
        active = params[layout.slices["ext_active"]]
        slots = params[layout.slices["obs"]].reshape(-1, OBSTACLE_SLOT)
        ext = params[layout.slices["ext_pos"]].reshape(P, k, 3)
        guess_idx = self.core.pos_index[1:, 0]  # (P, 3): own predicted positions, stages 1..P
        out = w0.copy()
        out[guess_idx] = self.sideways(w0[guess_idx], vel, self.u_ref, slots, ext, self.d_agent, active)
        return out

    def compute(self, obs: Observation) -> ControlOutput:
        x0 = np.concatenate([obs.pos, obs.vel])[None]
        if not np.isfinite(x0).all():
            return self.core.solve(x0, np.zeros(self.core.problem.layout.size), obs.t)[0]
        params = self.parameters(obs)
        return self.core.solve(x0, params, obs.t, lambda w0: self.break_symmetry(w0, params, obs.vel))[0]
