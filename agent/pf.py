"""The reactive potential-field (PF) swarm: the modified Vásárhelyi model the paper compares against.

Terms (docs/scenarios.md, "PF baseline"): repulsion and cohesion around d_ref, friction (velocity alignment), shill
agents on the cylinder surfaces, migration; the summed desired velocity is cut at v_max and
tracked with an acceleration cut at a_max (paper eqs. 1-6).
"""

from __future__ import annotations

import time

import numpy as np

from agent.controller import ControlOutput, Observation, Plan, SolveStats
from swarm_common.dynamics import clip_norm, rollout
from swarm_common.geometry import nearest_obstacles
from swarm_common.scenario import PfParams, Scenario


def braking_curve(r: np.ndarray | float, a: float, p: float) -> np.ndarray:
    """Vásárhelyi's D(r, a, p): the highest relative speed that can still be braked over r."""
    r = np.asarray(r, dtype=float)
    out = np.zeros_like(r)
    if p <= 0:
        return out
    linear = (r > 0) & (r * p < a / p)
    sqrt_part = (r > 0) & ~linear
    out[linear] = r[linear] * p
    out[sqrt_part] = np.sqrt(np.maximum(2 * a * r[sqrt_part] - a * a / (p * p), 0.0))
    return out


class PotentialFieldController:
    """Per-agent PF controller: sees its own state, its neighbours and nearby cylinders."""

    def __init__(self, scenario: Scenario, params: PfParams | None = None) -> None:
        self.params = params or scenario.pf
        self.d_ref = scenario.mission.d_ref
        self.v_mig = scenario.mission.v_ref * np.asarray(scenario.mission.direction)
        self.v_max = scenario.limits.v_max
        self.a_max = scenario.limits.a_max
        self.dt = scenario.mission.dt

    def desired_velocity(self, obs: Observation) -> np.ndarray:
        """The summed PF velocity command of paper eq. 4, before the cut-offs."""
        prm = self.params
        v_des = self.v_mig.copy()
        for nbr in obs.neighbours:
            rel = obs.pos - nbr.pos
            r = float(np.linalg.norm(rel))
            if r < 1e-9:
                continue
            if r < self.d_ref:
                v_des += prm.p_rep * (self.d_ref - r) * rel / r
            elif nbr.cooperative:
                v_des -= prm.p_rep * (r - self.d_ref) * rel / r
            v_rel = nbr.vel - obs.vel
            speed_rel = float(np.linalg.norm(v_rel))
            v_allowed = max(prm.v_fric, float(braking_curve(r - prm.r0_fric, prm.a_fric, prm.p_fric)))
            if speed_rel > v_allowed:
                v_des += prm.c_fric * (speed_rel - v_allowed) * v_rel / speed_rel
        for cx, cy, radius in nearest_obstacles(obs.pos, obs.obstacles, prm.sensing_radius, 64):
            out = obs.pos[:2] - np.array([cx, cy])
            r_axis = float(np.linalg.norm(out))
            if r_axis < 1e-9:
                continue
            v_shill = np.zeros(3)
            v_shill[:2] = prm.v_shill * out / r_axis
            v_rel = v_shill - obs.vel
            speed_rel = float(np.linalg.norm(v_rel))
            v_allowed = float(braking_curve(r_axis - radius - prm.r0_shill, prm.a_shill, prm.p_shill))
            if speed_rel > v_allowed:
                v_des += (speed_rel - v_allowed) * v_rel / speed_rel
        return v_des

    def compute(self, obs: Observation) -> ControlOutput:
        start = time.perf_counter()
        v_cmd = clip_norm(self.desired_velocity(obs), self.v_max)
        acc = clip_norm((v_cmd - obs.vel) / self.dt, self.a_max)
        plan = Plan(obs.t, self.dt, rollout(obs.pos, obs.vel, acc[None], self.dt))  # one-step prediction
        return ControlOutput(acc=acc, plan=plan, stats=SolveStats(solve_time=time.perf_counter() - start))
