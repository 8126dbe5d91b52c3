"""A controller of your own, flown by `swarm sim` through the controller interface (agent/controller.py).

    swarm sim --controller examples/custom_controller.py:make --scenario forest-a --seed 1
    swarm sim --controller examples/custom_controller.py:make --scenario forest-a --overlay my.toml

`make(scenario)` returns an object with `compute(Observation) -> ControlOutput`. This one is a
cautious migrator: it flies along the scenario's direction at v_ref, steps away from neighbours
closer than d_ref (using where their plans say they will be) and from cylinder surfaces nearer
than one metre, and brakes within the acceleration limit. Its run record, metrics and Rerun view
are those of any other controller; compare it with `--controller pf` on the same seed.
"""

from __future__ import annotations

import numpy as np

from agent.controller import ControlOutput, Observation, Plan
from swarm_common.dynamics import clip_norm, rollout
from swarm_common.scenario import Scenario


class CautiousMigrator:
    def __init__(self, scenario: Scenario) -> None:
        mission, limits = scenario.mission, scenario.limits
        self.v_mig = mission.v_ref * np.asarray(mission.direction, dtype=float)
        self.d_ref, self.dt = mission.d_ref, mission.dt
        self.v_max, self.a_max = limits.v_max, limits.a_max

    def compute(self, obs: Observation) -> ControlOutput:
        v_des = self.v_mig.copy()
        for nb in obs.neighbours:
            ahead = nb.predicted_positions(obs.t, 1, self.dt)[-1]  # where it will be next step
            away = obs.pos - ahead
            dist = float(np.linalg.norm(away))
            if 1e-6 < dist < self.d_ref:
                v_des += 1.5 * (self.d_ref - dist) * away / dist
        for cx, cy, radius in obs.obstacles:
            away = obs.pos[:2] - (cx, cy)
            dist = float(np.linalg.norm(away))
            gap = dist - radius
            if 1e-6 < dist and gap < 1.0:
                v_des[:2] += 1.2 * (1.0 - gap) * away / dist
        acc = clip_norm((clip_norm(v_des, self.v_max) - obs.vel) / self.dt, self.a_max)
        plan = Plan(obs.t, self.dt, rollout(obs.pos, obs.vel, acc[None], self.dt))
        return ControlOutput(acc=acc, plan=plan)


def make(scenario: Scenario) -> CautiousMigrator:
    """The factory `swarm sim --controller examples/custom_controller.py:make` calls, once per drone."""
    return CautiousMigrator(scenario)


if __name__ == "__main__":
    import sys

    from orchestrator.cli import main

    sys.exit(main(["sim", "--controller", f"{__file__}:make", "--scenario", "forest-a", "--seed", "1",
                   *sys.argv[1:]]))
