"""Numeric plumbing shared by the local and the centralized NMPC (no symbolic work here).

Per step: pack parameters, relax velocity bounds that the current state makes unreachable,
warm-start from the shifted previous solution, solve, unpack plans, and fall back safely:
shifted previous plan first, then braking within the acceleration limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import casadi as ca
import numpy as np

from agent.controller import (
    STATUS_FALLBACK_BRAKE, STATUS_FALLBACK_PLAN, STATUS_OK, STATUS_SUBOPTIMAL, ControlOutput, Plan, SolveStats,
)
from agent.nmpc.problem import OBSTACLE_SLOT, SCALARS, ProblemShape
from agent.nmpc.settings import SolveResult, SolverSettings
from agent.nmpc.rti import RtiSolver
from agent.nmpc.solver import NlpSolver, make_solver
from swarm_common.dynamics import braking_acceleration, rollout
from swarm_common.geometry import nearest_obstacles
from swarm_common.scenario import Scenario

# An iterate that is not optimal is still used if it satisfies the dynamics to this tolerance (m).
DYNAMICS_TOLERANCE = 1e-3


def scalar_params(scenario: Scenario) -> np.ndarray:
    prm, mission = scenario.nmpc, scenario.mission
    values = {
        "d_ref": mission.d_ref, "v_ref": mission.v_ref,
        "u_ref_x": mission.direction[0], "u_ref_y": mission.direction[1], "u_ref_z": mission.direction[2],
        "w_nav": prm.w_nav, "w_dir": prm.w_dir, "w_u": prm.w_u, "speed_eps": prm.speed_eps,
        "d_agent": scenario.d_agent,
        "slack_l1": prm.slack_l1, "slack_l2": prm.slack_l2,
    }
    return np.array([values[name] for name in SCALARS])


def solver_settings(scenario: Scenario, kind: str | None = None) -> SolverSettings:
    """The scenario's solver settings (``kind`` overrides its choice of solver)."""
    prm = scenario.nmpc
    return SolverSettings(kind or prm.solver, prm.max_iter, prm.tolerance, prm.sqp_steps)


def obstacle_slots(pos: np.ndarray, obstacles: np.ndarray, radius: float, slots: int,
                   clearance: float) -> np.ndarray:
    """(slots, 4) rows (cx, cy, keep_out, active) of the nearest cylinders whose surface lies
    within ``radius``; keep_out = the cylinder's own radius + ``clearance``; the rest inactive."""
    out = np.zeros((slots, OBSTACLE_SLOT))
    near = nearest_obstacles(pos, obstacles, radius, slots)
    out[: len(near), :2] = near[:, :2]
    out[: len(near), 2] = near[:, 2] + clearance
    out[: len(near), 3] = 1.0
    return out


class ObstacleSlots:
    """``obstacle_slots`` for one fixed map, per step in plain Python over a few cylinders: the
    cylinders that can be within range anywhere in a drone's grid cell are listed the first time a
    drone is there (a step's numpy calls over the whole map cost 20 us, this 4; same slots, bit
    for bit: the same distances, ties to the first listed)."""

    CELL = 0.5  # m, side of a grid cell
    MAX_CELLS = 4096  # cells listed at most (then the list starts again: a drone far off its map)
    # m: a position, a cylinder or a range beyond this takes the whole map's numpy. Within it every
    # distance is below 10^7 m, so its rounding (~10^-9 m) stays far below the cells' margin.
    MAX_COORDINATE = 1e6
    MARGIN = 1e-6  # m added to a cell's reach (a cylinder listed needlessly costs only its distance)

    def __init__(self, obstacles: np.ndarray, radius: float, slots: int, clearance: float) -> None:
        """``obstacles`` (M, 3+): x, y, radius per cylinder, float64 as a scenario's map is; ``radius``,
        ``clearance``: floats (other types: as ``obstacle_slots`` computes, to within their rounding)."""
        self.obstacles, self.radius, self.slots, self.clearance = obstacles, radius, slots, clearance
        table = np.asarray(obstacles, dtype=float)
        self._rows = [(x, y, r) for x, y, r in table[:, :3].tolist()] if table.size else []  # (not (M, 3+): raises)
        self._reach = radius + self.CELL * math.sqrt(0.5) + self.MARGIN  # from a cell's centre: its half diagonal more
        self._gridded = abs(radius) <= self.MAX_COORDINATE and all(
            abs(v) <= self.MAX_COORDINATE for row in self._rows for v in row)
        self._cells: dict[tuple[int, int], list[int]] = {}

    def _candidates(self, x: float, y: float) -> list[int]:
        key = (math.floor(x / self.CELL), math.floor(y / self.CELL))
        listed = self._cells.get(key)
        if listed is None:
            if len(self._cells) >= self.MAX_CELLS:
                self._cells.clear()
            cx, cy = (key[0] + 0.5) * self.CELL, (key[1] + 0.5) * self.CELL
            listed = self._cells[key] = [j for j, (ox, oy, r) in enumerate(self._rows)
                                         if math.hypot(cx - ox, cy - oy) - r <= self._reach]
        return listed

    def __call__(self, pos: np.ndarray) -> np.ndarray:
        """(slots, 4) rows as ``obstacle_slots(pos, obstacles, radius, slots, clearance)``."""
        x, y = float(pos[0]), float(pos[1])
        if self.slots == 0 or not (self._gridded and abs(x) <= self.MAX_COORDINATE and abs(y) <= self.MAX_COORDINATE):
            return obstacle_slots(pos, self.obstacles, self.radius, self.slots, self.clearance)  # (NaN: here too)
        near = []
        for j in self._candidates(x, y):
            ox, oy, r = self._rows[j]
            surface = math.sqrt((x - ox) * (x - ox) + (y - oy) * (y - oy)) - r
            if surface <= self.radius:
                near.append((surface, j))
        near.sort()
        out = np.zeros((self.slots, OBSTACLE_SLOT))
        for slot, (_, j) in enumerate(near[: self.slots]):
            ox, oy, r = self._rows[j]
            out[slot] = (ox, oy, r + self.clearance, 1.0)
        return out


class SidewaysGuess:
    """Warm-start convention for symmetric conflicts (exact head-on, aimed at a cylinder axis), for
    guesses of ``stages`` positions, ``slots`` obstacle slots and ``others`` other drones.

    Called with ``guess`` (P, 3): one drone's guessed positions, stages 1..P; ``slots`` (M, 4): its
    obstacle slots; ``others`` (P, K, 3): the other drones' predicted positions (``active`` (K,):
    those that count; default all). A guessed position that comes within the safety distance
    (plus a margin) of another drone or of a cylinder axis is moved sideways, perpendicular to the
    heading, on the side it already lies on; dead-centre conflicts go to the right, so two drones
    meeting head-on pass on consistent sides. The problem and its optima are unchanged: only the
    solver's starting point, which symmetry would otherwise trap (an interior-point method on a
    saddle; the rti solver's linearisation, a wall straight ahead).

    One CasADi function, built with the controller (milliseconds; never at a control step: built
    lazily it stalled the first one), so a step pays one call rather than two dozen array operations.
    """

    def __init__(self, stages: int, slots: int, others: int) -> None:
        self.stages = stages
        guess = ca.SX.sym("guess", 3, stages)  # column k: stage k+1 (a (P, 3) array's memory, column-major)
        scalars = ca.SX.sym("scalars", 6)  # vel (3), u_ref x y, d_agent
        slot = ca.SX.sym("slots", OBSTACLE_SLOT, slots)
        ext = ca.SX.sym("others", 3 * others, stages)
        active = ca.SX.sym("active", others)
        vx, vy, d_agent = scalars[0], scalars[1], scalars[5]
        moving = ca.sqrt(vx * vx + vy * vy) > 0.05
        hx, hy = ca.if_else(moving, vx, scalars[3]), ca.if_else(moving, vy, scalars[4])
        length = ca.sqrt(hx * hx + hy * hy)
        still = length < 1e-9
        rx, ry = hy / ca.if_else(still, 1.0, length), -hx / ca.if_else(still, 1.0, length)
        gx, gy, gz = guess[0, :], guess[1, :], guess[2, :]  # (1, P)
        cylinders = slot.T  # (M, 4): x, y, keep-out, live
        keep_out = ca.if_else(cylinders[:, 3] > 0, cylinders[:, 2] + 0.1, ca.SX.zeros(slots))
        near = ca.logic_and(ca.repmat(active > 0, 1, stages), ca.fabs(ca.repmat(gz, others, 1) - ext[2::3, :]) < d_agent)
        # Every conflict (cylinders first, then the drones) against every stage: (M + K, P).
        dx = ca.vertcat(ca.repmat(gx, slots, 1) - ca.repmat(cylinders[:, 0], 1, stages), ca.repmat(gx, others, 1) - ext[0::3, :])
        dy = ca.vertcat(ca.repmat(gy, slots, 1) - ca.repmat(cylinders[:, 1], 1, stages), ca.repmat(gy, others, 1) - ext[1::3, :])
        clearance = ca.vertcat(ca.repmat(keep_out, 1, stages),
                               ca.if_else(near, d_agent + 0.15, ca.SX.zeros(others, stages)))
        side = dx * rx + dy * ry
        sign = ca.if_else(ca.fabs(side) < 1e-3, ca.SX.ones(side.shape), ca.sign(side))
        depth = ca.fmax(clearance - ca.sqrt(dx * dx + dy * dy), 0.0)
        # (a conflict that does not count adds an exact 0, whatever its slot holds: a NaN there stays out)
        push = ca.sum1(ca.if_else(clearance > 0, sign * depth, ca.SX.zeros(depth.shape)))  # (1, P)
        moved = ca.vertcat(gx + ca.if_else(still, 0.0, push * rx), gy + ca.if_else(still, 0.0, push * ry), gz)
        function = ca.Function("sideways_guess", [guess, scalars, slot, ext, active], [moved])
        self._args = [np.zeros(3 * stages), np.zeros(6), np.zeros(OBSTACLE_SLOT * slots), np.zeros(3 * others * stages),
                      np.zeros(others)]
        self._out = np.zeros(3 * stages)
        self._buffer, self._call = function.buffer()
        for index, arg in enumerate(self._args):
            self._buffer.set_arg(index, memoryview(arg))
        self._buffer.set_res(0, memoryview(self._out))

    def __call__(self, guess: np.ndarray, vel: np.ndarray, u_ref, slots: np.ndarray, others: np.ndarray,
                 d_agent: float, active: np.ndarray | None = None) -> np.ndarray:
        guess_in, scalars, slots_in, others_in, active_in = self._args
        guess_in[:] = guess.ravel()
        scalars[:3], scalars[3:5], scalars[5] = vel, np.asarray(u_ref, dtype=float)[:2], d_agent
        slots_in[:] = slots.ravel()
        others_in[:] = others.ravel()
        active_in[:] = 1.0 if active is None else active
        self._call()
        return self._out.reshape(self.stages, 3).copy()


@dataclass
class AgentPlanState:
    """What one drone keeps between steps for its fallback: last good inputs and their age."""

    inputs: np.ndarray | None = None
    age: int = 0


class NmpcCore:
    """Solver + the numeric work around each call, for n optimised drones."""

    def __init__(self, scenario: Scenario, shape: ProblemShape, kind: str | None = None,
                 compile: bool | None = None, enforce_deadline: bool = False) -> None:
        self.shape = shape
        self.solver: NlpSolver | RtiSolver = make_solver(shape, solver_settings(scenario, kind), compile)
        self.problem = self.solver.problem
        self.scalars = scalar_params(scenario)
        self.dt = shape.dt
        self.a_max = scenario.limits.a_max
        self.a_box = scenario.limits.a_max / math.sqrt(3)
        self.v_box = scenario.limits.v_max / math.sqrt(3)
        self.budget = scenario.time_budget
        # Only a wall-clock run rejects late solves; on a simulated clock (lockstep, in-process)
        # a late solve is applied and shows in the solve-time telemetry, so runs stay reproducible.
        self.enforce_deadline = enforce_deadline
        self.w_prev: np.ndarray | None = None
        self.shadow: NlpSolver | RtiSolver | None = None  # benchmarks: a second solver fed the same inputs
        self.shadow_results: list[SolveResult] = []
        self.fallback = [AgentPlanState() for _ in range(shape.agents)]
        self.pos_index, self.vel_index = self.problem.pos_index, self.problem.vel_index
        self._base_lbx, self._base_ubx = self._base_bounds()
        self._vel_rows = self.vel_index[1:].reshape(shape.horizon, -1)  # (P, 3n), stages 1..P
        self._u_all = np.concatenate(self.problem.u_index)  # every input, stage by stage
        self._s_all = np.concatenate(self.problem.s_index[1:])  # every slack, stages 1..P
        self._stage_steps = self.dt * self.a_box * np.arange(1, shape.horizon + 1)[:, None]
        xs, us, ss = self.problem.x_index, self.problem.u_index, self.problem.s_index  # (shifted: stage k+1 -> k)
        self._shift_to = np.concatenate([*xs[:-1], *us[:-1], *ss[1:-1]]).astype(int)
        self._shift_from = np.concatenate([*xs[1:], *us[1:], *ss[2:]]).astype(int)

    def reset(self) -> None:
        """Forget what is carried between steps (warm start, fallback plans): the next solve starts cold."""
        self.w_prev = None
        self.fallback = [AgentPlanState() for _ in range(self.shape.agents)]
        self.solver.reset()

    # --- bounds and warm start -------------------------------------------------------------
    def _base_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lbx = np.full(self.problem.n_w, -np.inf)
        ubx = np.full(self.problem.n_w, np.inf)
        for idx in self.problem.u_index:
            lbx[idx], ubx[idx] = -self.a_box, self.a_box
        for idx in self.problem.s_index[1:]:
            lbx[idx] = 0.0
        return lbx, ubx

    def bounds(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Velocity box per stage, relaxed to what is reachable from the current velocity."""
        lbx, ubx = self._base_lbx.copy(), self._base_ubx.copy()
        limit = np.maximum(self.v_box, np.abs(x0[:, 3:6]).ravel() - self._stage_steps + 1e-6)
        lbx[self._vel_rows], ubx[self._vel_rows] = -limit, limit
        return lbx, ubx

    def initial_guess(self, x0: np.ndarray) -> np.ndarray:
        """Cold start: every drone coasting at its current velocity."""
        w = np.zeros(self.problem.n_w)
        times = self.dt * np.arange(self.shape.horizon + 1)[:, None, None]
        w[self.pos_index] = x0[None, :, :3] + times * x0[None, :, 3:6]
        w[self.vel_index] = x0[None, :, 3:6]
        return w

    def shifted(self, w: np.ndarray) -> np.ndarray:
        """The previous solution moved one stage forward (last stage coasts), as a warm start."""
        out = w.copy()
        out[self._shift_to] = w[self._shift_from]
        out[self.pos_index[-1]] += self.dt * w[self.vel_index[-1]]
        return out

    # --- solve and unpack --------------------------------------------------------------------
    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """States (n, P+1, 6), inputs (n, P, 3) and slacks (n, P) of a solution vector."""
        states = np.concatenate([w[self.pos_index], w[self.vel_index]], axis=-1)
        us = w[self._u_all].reshape(-1, self.shape.agents, 3)
        ss = w[self._s_all].reshape(self.shape.horizon, self.shape.agents)
        return states.transpose(1, 0, 2), us.transpose(1, 0, 2), ss.T

    def dynamics_residual(self, w: np.ndarray) -> float:
        """Largest violation of the dynamics by a solution vector (m or m/s)."""
        states, inputs, _ = self.unpack(w)
        nxt = states[:, :-1, :3] + self.dt * states[:, :-1, 3:] + 0.5 * self.dt**2 * inputs
        return float(max(np.abs(states[:, 1:, :3] - nxt).max(),
                         np.abs(states[:, 1:, 3:] - states[:, :-1, 3:] - self.dt * inputs).max()))

    def solve(self, x0: np.ndarray, params: np.ndarray, t: float,
              adjust_guess: Callable[[np.ndarray], np.ndarray] | None = None) -> list[ControlOutput]:
        """Solve for all optimised drones; every drone gets a command, whatever the solver did."""
        if not np.isfinite(x0).all():
            return [self._brake(i, x0[i], t, "state not finite") for i in range(self.shape.agents)]
        w0 = self.shifted(self.w_prev) if self.w_prev is not None else self.initial_guess(x0)
        w0[self.pos_index[0]], w0[self.vel_index[0]] = x0[:, :3], x0[:, 3:6]
        if adjust_guess is not None:
            w0 = adjust_guess(w0)
        lbx, ubx = self.bounds(x0)
        result = self.solver.solve(w0, params, lbx, ubx)
        if self.shadow is not None:
            self.shadow_results.append(self.shadow.solve(w0, params, lbx, ubx))
        finite = bool(np.isfinite(result.w).all())
        usable = result.success or (
            result.iterations > 0 and finite and self.dynamics_residual(result.w) < DYNAMICS_TOLERANCE
        )
        in_time = not self.enforce_deadline or result.solve_time <= self.budget
        if not (usable and in_time):
            # A late but usable solution is not applied, yet it is the best warm start we have.
            self.w_prev = result.w if usable else (w0 if self.w_prev is not None else None)
            reason = result.status if not usable else f"over budget ({result.solve_time * 1e3:.1f} ms)"
            return [self._fallback(i, x0[i], t, result, reason) for i in range(self.shape.agents)]
        self.w_prev = result.w
        states, inputs, slacks = self.unpack(result.w)
        status = STATUS_OK if result.success else STATUS_SUBOPTIMAL
        commands = []
        for i in range(self.shape.agents):
            self.fallback[i] = AgentPlanState(inputs[i].copy(), 0)
            stats = SolveStats(result.solve_time, result.iterations, status, float(slacks[i].max()),
                               result.status)
            commands.append(ControlOutput(inputs[i, 0].copy(), Plan(t, self.dt, states[i]), stats))
        return commands

    def _fallback(self, i: int, x0: np.ndarray, t: float, result: SolveResult, reason: str) -> ControlOutput:
        """Shifted previous plan while it lasts, then braking."""
        keep = self.fallback[i]
        if keep.inputs is None or keep.age + 1 >= len(keep.inputs):
            return self._brake(i, x0, t, reason, result)
        keep.age += 1
        remaining = keep.inputs[keep.age :]
        held = np.vstack([remaining, np.repeat(remaining[-1:], keep.age, axis=0)])
        plan = Plan(t, self.dt, rollout(x0[:3], x0[3:6], held, self.dt))
        stats = SolveStats(result.solve_time, result.iterations, STATUS_FALLBACK_PLAN, 0.0, reason)
        return ControlOutput(remaining[0].copy(), plan, stats)

    def _brake(self, i: int, x0: np.ndarray, t: float, reason: str, result: SolveResult | None = None) -> ControlOutput:
        self.fallback[i] = AgentPlanState()
        vel = x0[3:6] if np.isfinite(x0[3:6]).all() else np.zeros(3)
        acc = braking_acceleration(vel, self.a_max, self.dt)
        plan = None
        if np.isfinite(x0).all():
            accs = np.zeros((self.shape.horizon, 3))
            v = vel.copy()
            for k in range(self.shape.horizon):
                accs[k] = braking_acceleration(v, self.a_max, self.dt)
                v = v + self.dt * accs[k]
            plan = Plan(t, self.dt, rollout(x0[:3], vel, accs, self.dt))
        stats = SolveStats(result.solve_time if result else 0.0, result.iterations if result else 0,
                           STATUS_FALLBACK_BRAKE, 0.0, reason)
        return ControlOutput(acc, plan, stats)
