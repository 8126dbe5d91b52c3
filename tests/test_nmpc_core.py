"""The numeric plumbing around every NMPC solve (agent/nmpc/core.py): bounds, warm start, the gates
a solver's answer must pass before a drone flies it, and the fallbacks when it does not.

Small problems (P = 4, one drone, no cylinders), so each test builds and solves in milliseconds.
Where a gate is tested on an answer the real solver would not give on demand (an early-stopped
iterate off the dynamics, a non-finite one), a scripted solver hands the core that answer.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.controller import (
    STATUS_FALLBACK_BRAKE, STATUS_FALLBACK_PLAN, STATUS_OK, STATUS_SUBOPTIMAL, Observation,
)
from agent.nmpc.core import DYNAMICS_TOLERANCE, ObstacleSlots, obstacle_slots, scalar_params, solver_settings
from agent.nmpc.local import LocalNmpcController
from agent.nmpc.problem import SCALARS
from agent.nmpc.settings import SolveResult
from swarm_common.dynamics import braking_acceleration, rollout
from swarm_common.scenario import scenario_from_toml

SMALL = scenario_from_toml('[obstacles]\nkind = "none"\n[nmpc]\nhorizon = 4\n')
P, DT = SMALL.nmpc.horizon, SMALL.mission.dt
START = np.array([[0.0, 5.0, 1.5, 0.5, 0.0, 0.0]])


def observe(t: float, x: np.ndarray) -> Observation:
    return Observation(t, x[:3].copy(), x[3:6].copy(), [], np.zeros((0, 3)))


def plan_vector(core, x0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """A solution vector that satisfies the dynamics exactly: ``inputs`` (P, 3) rolled out from x0."""
    w = np.zeros(core.problem.n_w)
    states = rollout(x0[:3], x0[3:6], inputs, DT)
    w[core.pos_index[:, 0]], w[core.vel_index[:, 0]] = states[:, :3], states[:, 3:]
    w[core._u_all] = inputs.ravel()
    return w


class ScriptedSolver:
    """Stands in for the NLP solver: returns the given answers in turn, remembering each call's inputs."""

    def __init__(self, problem, answers: list[SolveResult]) -> None:
        self.problem, self.answers, self.calls = problem, list(answers), []

    def solve(self, w0, params, lbx, ubx) -> SolveResult:
        self.calls.append((w0.copy(), params.copy(), lbx.copy(), ubx.copy()))
        return self.answers.pop(0)


def test_velocity_bounds_are_the_box_unless_the_drone_is_already_faster():
    core = LocalNmpcController(SMALL).core
    assert core.v_box == SMALL.limits.v_max / math.sqrt(3) and core.a_box == SMALL.limits.a_max / math.sqrt(3)
    lbx, ubx = core.bounds(START)
    vel = core.vel_index[1:, 0]  # stages 1..P
    np.testing.assert_array_equal(ubx[vel], core.v_box)
    np.testing.assert_array_equal(lbx[vel], -core.v_box)
    np.testing.assert_array_equal(ubx[core._u_all], core.a_box)
    np.testing.assert_array_equal(lbx[core._u_all], -core.a_box)
    np.testing.assert_array_equal(lbx[core._s_all], 0.0)
    assert np.isinf(ubx[core._s_all]).all() and np.isinf(lbx[core.pos_index]).all()
    fast = START.copy()
    fast[0, 4] = -(core.v_box + 1.0)  # 1 m/s over the box along -y: the box opens as far as braking needs
    lbx, ubx = core.bounds(fast)
    reach = core.v_box + 1.0 - DT * core.a_box * np.arange(1, P + 1) + 1e-6
    np.testing.assert_allclose(ubx[vel][:, 1], np.maximum(core.v_box, reach), rtol=0, atol=1e-12)
    np.testing.assert_allclose(lbx[vel][:, 1], -np.maximum(core.v_box, reach), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(ubx[vel][:, [0, 2]], core.v_box)  # the other axes keep the box


def test_a_cold_start_coasts_and_a_warm_start_is_the_last_plan_moved_one_stage_on():
    core = LocalNmpcController(SMALL).core
    cold = core.initial_guess(START)
    states, inputs, slacks = core.unpack(cold)
    times = DT * np.arange(P + 1)[:, None]
    np.testing.assert_allclose(states[0, :, :3], START[0, :3] + times * START[0, 3:6])
    np.testing.assert_array_equal(states[0, :, 3:], np.broadcast_to(START[0, 3:6], (P + 1, 3)))
    assert not inputs.any() and not slacks.any()
    w = np.arange(core.problem.n_w, dtype=float)
    moved = core.shifted(w)
    xs, us, ss = core.problem.x_index, core.problem.u_index, core.problem.s_index
    for k in range(P):
        np.testing.assert_array_equal(moved[xs[k]], w[xs[k + 1]])
    np.testing.assert_array_equal(moved[core.vel_index[-1]], w[core.vel_index[-1]])  # the last stage coasts
    np.testing.assert_allclose(moved[core.pos_index[-1]], w[core.pos_index[-1]] + DT * w[core.vel_index[-1]])
    for k in range(P - 1):
        np.testing.assert_array_equal(moved[us[k]], w[us[k + 1]])
    np.testing.assert_array_equal(moved[us[-1]], w[us[-1]])
    for k in range(1, P):
        np.testing.assert_array_equal(moved[ss[k]], w[ss[k + 1]])
    np.testing.assert_array_equal(moved[ss[-1]], w[ss[-1]])


def test_unpack_and_the_dynamics_residual_of_a_solution():
    core = LocalNmpcController(SMALL).core
    inputs = np.array([[0.5, 0.0, 0.0], [0.0, -0.3, 0.1], [0.2, 0.2, 0.2], [-1.0, 0.0, 0.0]])
    w = plan_vector(core, START[0], inputs)
    w[core._s_all] = [0.0, 0.1, 0.0, 0.2]
    states, got_inputs, slacks = core.unpack(w)
    assert states.shape == (1, P + 1, 6) and got_inputs.shape == (1, P, 3) and slacks.shape == (1, P)
    np.testing.assert_allclose(states[0], rollout(START[0, :3], START[0, 3:], inputs, DT))
    np.testing.assert_array_equal(got_inputs[0], inputs)
    np.testing.assert_array_equal(slacks[0], [0.0, 0.1, 0.0, 0.2])
    assert core.dynamics_residual(w) < 1e-12
    off = w.copy()
    off[core.pos_index[2, 0, 1]] += 0.01  # a position 1 cm off the dynamics
    assert core.dynamics_residual(off) == pytest.approx(0.01, abs=1e-12)
    off = w.copy()
    off[core.vel_index[3, 0, 2]] -= 0.02  # a velocity off: both its own step and the next one's
    assert core.dynamics_residual(off) == pytest.approx(0.02, abs=1e-12)


def scripted(answers: list[SolveResult], enforce_deadline: bool = False):
    ctrl = LocalNmpcController(SMALL, enforce_deadline=enforce_deadline)
    solver = ScriptedSolver(ctrl.core.problem, answers)
    ctrl.core.solver = solver
    return ctrl, solver


def test_a_suboptimal_iterate_is_flown_only_if_it_keeps_to_the_dynamics():
    probe = LocalNmpcController(SMALL).core
    good = plan_vector(probe, START[0], np.tile([0.3, 0.0, 0.0], (P, 1)))
    near, off = good.copy(), good.copy()
    near[probe.pos_index[2, 0, 0]] += 0.5 * DYNAMICS_TOLERANCE
    off[probe.pos_index[2, 0, 0]] += 2 * DYNAMICS_TOLERANCE
    ctrl, _ = scripted([SolveResult(near, False, 50, 0.01, "Maximum_Iterations_Exceeded"),
                        SolveResult(off, False, 50, 0.01, "Maximum_Iterations_Exceeded"),
                        SolveResult(good, False, 0, 0.0, "error: crashed"),
                        SolveResult(np.full_like(good, np.nan), False, 7, 0.01, "diverged")])
    out = ctrl.compute(observe(0.0, START[0]))
    assert out.stats.status == STATUS_SUBOPTIMAL and np.allclose(out.acc, [0.3, 0.0, 0.0])
    assert out.stats.iterations == 50 and out.stats.detail == "Maximum_Iterations_Exceeded"
    for t, detail in ((0.1, "Maximum_Iterations_Exceeded"), (0.2, "error: crashed"), (0.3, "diverged")):
        out = ctrl.compute(observe(t, START[0]))
        assert out.stats.status == STATUS_FALLBACK_PLAN and out.stats.detail == detail, t
        assert np.allclose(out.acc, [0.3, 0.0, 0.0])  # the suboptimal plan's next inputs
    assert np.isfinite(ctrl.core.w_prev).all()  # a non-finite answer never becomes the warm start


def test_a_late_answer_is_not_flown_on_a_wall_clock_but_warm_starts_the_next_step():
    probe = LocalNmpcController(SMALL).core
    first = plan_vector(probe, START[0], np.tile([0.3, 0.0, 0.0], (P, 1)))
    late = plan_vector(probe, START[0], np.tile([-0.4, 0.0, 0.0], (P, 1)))
    for enforce in (True, False):
        budget = SMALL.time_budget
        ctrl, solver = scripted([SolveResult(first, True, 5, 0.01, "ok"),
                                 SolveResult(late, True, 5, budget + 0.01, "ok"),
                                 SolveResult(late, True, 5, 0.01, "ok")], enforce_deadline=enforce)
        ctrl.compute(observe(0.0, START[0]))
        out = ctrl.compute(observe(0.1, START[0]))
        if enforce:
            assert out.stats.status == STATUS_FALLBACK_PLAN and out.stats.detail.startswith("over budget (")
            assert np.allclose(out.acc, [0.3, 0.0, 0.0])
        else:  # a simulated clock: a late solve is applied (a run is the same on any machine)
            assert out.stats.status == STATUS_OK and np.allclose(out.acc, [-0.4, 0.0, 0.0])
        ctrl.compute(observe(0.2, START[0]))
        warm = solver.calls[2][0]
        np.testing.assert_allclose(warm[probe._u_all][:3 * (P - 1)], np.tile([-0.4, 0.0, 0.0], P - 1))


def test_after_the_last_good_plan_runs_out_the_drone_brakes():
    good = SolveResult(None, True, 5, 0.01, "ok")
    probe = LocalNmpcController(SMALL).core
    inputs = np.array([[0.4, 0.0, 0.0], [0.3, 0.0, 0.0], [0.2, 0.0, 0.0], [0.1, 0.0, 0.0]])
    good.w = plan_vector(probe, START[0], inputs)
    failed = [SolveResult(good.w, False, 0, 0.0, "error: x") for _ in range(P)]
    ctrl, _ = scripted([good, *failed])
    assert ctrl.compute(observe(0.0, START[0])).stats.status == STATUS_OK
    x = START[0].copy()
    for k in range(1, P):
        out = ctrl.compute(observe(0.1 * k, x))
        assert out.stats.status == STATUS_FALLBACK_PLAN and np.allclose(out.acc, inputs[k]), k
        held = np.vstack([inputs[k:], np.repeat(inputs[-1:], k, axis=0)])  # the rest, then the last held
        np.testing.assert_allclose(out.plan.states, rollout(x[:3], x[3:], held, DT))
        assert out.plan.t0 == pytest.approx(0.1 * k)
    out = ctrl.compute(observe(0.4, x))
    assert out.stats.status == STATUS_FALLBACK_BRAKE and out.stats.detail == "error: x"
    np.testing.assert_allclose(out.acc, braking_acceleration(x[3:], SMALL.limits.a_max, DT))


def test_braking_plans_stop_the_drone_within_the_acceleration_limit():
    ctrl = LocalNmpcController(SMALL)
    x = np.array([[1.0, 2.0, 1.0, 1.5, -1.0, 0.2]])
    out = ctrl.core.solve(np.full((1, 6), np.nan), np.zeros(ctrl.core.problem.layout.size), 0.0)[0]
    assert out.stats.status == STATUS_FALLBACK_BRAKE and out.stats.detail == "state not finite"
    assert not out.acc.any() and out.plan is None
    brake = ctrl.core._brake(0, x[0], 2.0, "why")
    a_max = SMALL.limits.a_max
    np.testing.assert_allclose(brake.acc, braking_acceleration(x[0, 3:], a_max, DT))
    assert np.linalg.norm(brake.acc) == pytest.approx(a_max)
    vel, accs = x[0, 3:].copy(), []
    for _ in range(P):
        accs.append(braking_acceleration(vel, a_max, DT))
        vel = vel + DT * accs[-1]
    np.testing.assert_allclose(brake.plan.states, rollout(x[0, :3], x[0, 3:], np.array(accs), DT))
    assert brake.plan.t0 == 2.0 and brake.stats.detail == "why"
    speeds = np.linalg.norm(brake.plan.states[:, 3:], axis=1)
    assert (np.diff(speeds) < 0).all()  # slower at every stage
    half = x.copy()
    half[0, :3] = np.nan  # no position to plan from, a velocity to brake from
    out = ctrl.core._brake(0, half[0], 0.0, "why")
    assert out.plan is None and np.allclose(out.acc, braking_acceleration(x[0, 3:], a_max, DT))


def test_a_taken_back_controller_forgets_its_plans():
    ctrl = LocalNmpcController(SMALL)
    ctrl.compute(observe(0.0, START[0]))
    assert ctrl.core.w_prev is not None and ctrl.core.fallback[0].inputs is not None
    ctrl.reset()
    assert ctrl.core.w_prev is None and ctrl.core.fallback[0].inputs is None
    params = ctrl.parameters(observe(0.1, START[0]))
    params[0] = np.nan
    assert ctrl.core.solve(START, params, 0.1)[0].stats.status == STATUS_FALLBACK_BRAKE  # nothing to fall back on


def test_the_solver_gets_the_state_in_its_guess_and_the_relaxed_bounds():
    ctrl, solver = scripted([SolveResult(np.zeros(46), False, 0, 0.0, "error")])
    seen = []

    def adjust(w0):
        seen.append(w0.copy())
        return w0 + 0.0

    x = START.copy()
    x[0, 3] = 3.0  # faster than the box
    ctrl.core.solve(x, ctrl.parameters(observe(0.0, x[0])), 0.0, adjust)
    w0, _, lbx, ubx = solver.calls[0]
    np.testing.assert_array_equal(w0[ctrl.core.pos_index[0, 0]], x[0, :3])
    np.testing.assert_array_equal(w0[ctrl.core.vel_index[0, 0]], x[0, 3:])
    np.testing.assert_array_equal(seen[0], w0)
    expected = ctrl.core.bounds(x)
    np.testing.assert_array_equal(lbx, expected[0])
    np.testing.assert_array_equal(ubx, expected[1])


def test_a_shadow_solver_solves_the_very_same_problems():
    from agent.nmpc.solver import make_solver

    ctrl = LocalNmpcController(SMALL)
    ctrl.core.shadow = make_solver(ctrl.shape, solver_settings(SMALL, "ipopt"))
    out = ctrl.compute(observe(0.0, START[0]))
    (ref,) = ctrl.core.shadow_results
    assert ref.success and out.stats.status == STATUS_OK
    np.testing.assert_allclose(ref.w[ctrl.core._u_all][:3], out.acc, atol=1e-3)


def test_scalar_parameters_and_obstacle_slots_come_from_the_scenario():
    values = dict(zip(SCALARS, scalar_params(SMALL)))
    assert values["d_ref"] == SMALL.mission.d_ref and values["v_ref"] == SMALL.mission.v_ref
    assert [values[f"u_ref_{a}"] for a in "xyz"] == list(SMALL.mission.direction)
    assert values["w_nav"] == SMALL.nmpc.w_nav and values["w_dir"] == SMALL.nmpc.w_dir
    assert values["w_u"] == SMALL.nmpc.w_u and values["speed_eps"] == SMALL.nmpc.speed_eps
    assert values["d_agent"] == SMALL.d_agent
    assert values["slack_l1"] == SMALL.nmpc.slack_l1 and values["slack_l2"] == SMALL.nmpc.slack_l2
    trees = np.array([[3.0, 0.0, 0.3], [1.0, 0.0, 0.5], [9.0, 0.0, 0.2]])
    slots = obstacle_slots(np.array([0.0, 0.0, 1.0]), trees, 4.0, 3, 0.25)
    np.testing.assert_allclose(slots, [[1.0, 0.0, 0.75, 1.0], [3.0, 0.0, 0.55, 1.0], [0.0, 0.0, 0.0, 0.0]])
    assert solver_settings(SMALL).kind == SMALL.nmpc.solver and solver_settings(SMALL, "ipopt").kind == "ipopt"
    assert solver_settings(SMALL).max_iter == SMALL.nmpc.max_iter and solver_settings(SMALL).tol == SMALL.nmpc.tolerance


def test_the_per_map_slot_finder_gives_the_slots_of_the_whole_map_bit_for_bit():
    """``ObstacleSlots`` (cylinders listed per grid cell, plain Python) against ``obstacle_slots``
    (numpy over the whole map): random forests and positions, on cell borders, at a cylinder's
    range exactly, in ties, far off the map, not finite, and past its cell cap."""
    rng = np.random.default_rng(7)
    for trial in range(40):
        m = int(rng.integers(0, 40))
        trees = np.column_stack([rng.uniform(-5, 15, m), rng.uniform(-5, 15, m), rng.uniform(0.1, 0.6, m)])
        if m >= 2 and trial % 4 == 0:  # a tie: two cylinders mirrored about the drone's x
            trees[1] = [2 * 4.0 - trees[0, 0], trees[0, 1], trees[0, 2]]
        radius, slots = float(rng.uniform(0.5, 6.0)), int(rng.integers(0, 9))
        finder = ObstacleSlots(trees, radius, slots, 0.25)
        points = [rng.uniform(-8, 18, 3) for _ in range(60)]
        points += [np.array([0.5 * int(rng.integers(-10, 30)), 0.5 * int(rng.integers(-10, 30)), 1.0])  # cell corners
                   for _ in range(20)]
        if m:
            points.append(np.array([trees[0, 0] + trees[0, 2] + radius, trees[0, 1], 1.0]))  # at its range exactly
            points.append(np.array([4.0, trees[0, 1], 1.0]))  # midway between the tie (trial % 4 == 0)
        points += [np.array([1e5, -3e4, 1.0]), np.array([np.nan, 1.0, 1.0]), np.array([np.inf, 0.0, 1.0]),
                   np.array([1e308, 0.0, 1.0]), np.array([0.0, -1e12, 1.0])]
        for pos in points:
            np.testing.assert_array_equal(finder(pos), obstacle_slots(pos, trees, radius, slots, 0.25))
    far_map = np.array([[-5931868.001340155, -5931920.001340155, 8388933.541663261]])  # (an adversarial review's)
    for pos in (np.array([4.5, -47.5, 1.0]), np.array([9e5, 9e5, 1.0])):
        np.testing.assert_array_equal(ObstacleSlots(far_map, 1.0, 1, 0.25)(pos), obstacle_slots(pos, far_map, 1.0, 1, 0.25))
    for flat in (np.array([1.0, 2.0, 0.5]), None):  # not a map: refused as obstacle_slots refuses it, not taken as empty
        with pytest.raises((IndexError, TypeError)):
            ObstacleSlots(flat, 4.0, 2, 0.25)(np.zeros(3))
    wide = np.array([[1.0, 2.0, 0.1, 7.0], [3.0, 2.0, 0.2, 7.0]])  # a map with a fourth column: its first three count
    np.testing.assert_array_equal(ObstacleSlots(wide, 4.0, 2, 0.25)(np.array([0.0, 2.0, 1.0])),
                                  obstacle_slots(np.array([0.0, 2.0, 1.0]), wide, 4.0, 2, 0.25))
    rng = np.random.default_rng(11)
    for scale in (1e5, 9e5):  # cylinders far from the origin and large, within the grid's bound: still exact
        trees = np.column_stack([rng.uniform(-scale, scale, 30), rng.uniform(-scale, scale, 30), rng.uniform(0, scale / 10, 30)])
        finder = ObstacleSlots(trees, 1000.0, 4, 0.25)
        for pos in trees[:, :2] + rng.normal(0, scale / 5, (30, 2)):
            p3 = np.array([*pos, 1.0])
            np.testing.assert_array_equal(finder(p3), obstacle_slots(p3, trees, 1000.0, 4, 0.25))
    finder = ObstacleSlots(np.array([[0.0, 0.0, 0.3]]), 4.0, 2, 0.25)
    for i in range(ObstacleSlots.MAX_CELLS + 10):  # a drone wandering over more cells than are kept
        pos = np.array([0.5 * (i % 100) - 25.0, 0.5 * (i // 100) - 25.0, 1.0])
        np.testing.assert_array_equal(finder(pos), obstacle_slots(pos, finder.obstacles, 4.0, 2, 0.25))
    assert len(finder._cells) <= ObstacleSlots.MAX_CELLS


VARIED = np.array([[0.4, 0.1, 0.0], [0.3, -0.2, 0.1], [0.2, 0.0, 0.0], [0.1, 0.0, -0.1]])


def test_a_good_answer_is_flown_with_its_telemetry_and_kept_for_the_fallback():
    probe = LocalNmpcController(SMALL).core
    w = plan_vector(probe, START[0], VARIED)
    w[probe._s_all] = [0.0, 0.02, 0.01, 0.0]
    ctrl, _ = scripted([SolveResult(w, True, 7, 0.012, "Solve_Succeeded")])
    out = ctrl.compute(observe(1.5, START[0]))
    np.testing.assert_array_equal(out.acc, VARIED[0])
    assert (out.plan.t0, out.plan.dt) == (1.5, DT)
    np.testing.assert_allclose(out.plan.states, rollout(START[0, :3], START[0, 3:], VARIED, DT))
    assert (out.stats.solve_time, out.stats.iterations, out.stats.status, out.stats.violation, out.stats.detail) \
        == (0.012, 7, STATUS_OK, 0.02, "Solve_Succeeded")
    np.testing.assert_array_equal(ctrl.core.fallback[0].inputs, VARIED)
    assert ctrl.core.fallback[0].age == 0


def test_fallback_and_brake_telemetry_say_what_the_solver_did():
    probe = LocalNmpcController(SMALL).core
    good = SolveResult(plan_vector(probe, START[0], VARIED), True, 5, 0.01, "ok")
    off = good.w.copy()
    off[probe.pos_index[2, 0, 0]] += 0.01  # stopped early, 1 cm off the dynamics: not flown
    failed = [SolveResult(off, False, 3, 0.004 + 0.001 * k, f"failed {k}") for k in range(P)]
    ctrl, _ = scripted([good, *failed])
    ctrl.compute(observe(0.0, START[0]))
    out = ctrl.compute(observe(0.1, START[0]))
    assert out.plan.dt == DT and out.plan.t0 == 0.1
    assert (out.stats.solve_time, out.stats.iterations, out.stats.status, out.stats.violation, out.stats.detail) \
        == (0.004, 3, STATUS_FALLBACK_PLAN, 0.0, "failed 0")
    for t in (0.2, 0.3):
        ctrl.compute(observe(t, START[0]))
    out = ctrl.compute(observe(0.4, START[0]))  # the plan is used up: braking, still saying why
    assert (out.stats.solve_time, out.stats.iterations, out.stats.status, out.stats.violation, out.stats.detail) \
        == (0.007, 3, STATUS_FALLBACK_BRAKE, 0.0, "failed 3")
    assert (out.plan.t0, out.plan.dt) == (0.4, DT)
    nan = ctrl.core.solve(np.full((1, 6), np.nan), np.zeros(probe.problem.layout.size), 0.5)[0]
    assert (nan.stats.solve_time, nan.stats.iterations, nan.stats.violation) == (0.0, 0, 0.0)


def test_a_brake_leaves_nothing_to_fall_back_on_and_the_next_failure_brakes_again():
    probe = LocalNmpcController(SMALL).core
    bad = [SolveResult(np.zeros(probe.problem.n_w), False, 0, 0.0, "error") for _ in range(2)]
    ctrl, solver = scripted(bad)
    for t in (0.0, 0.1):
        assert ctrl.compute(observe(t, START[0])).stats.status == STATUS_FALLBACK_BRAKE
    assert ctrl.core.w_prev is None  # a cold start that failed leaves no warm start behind
    np.testing.assert_array_equal(solver.calls[1][0], ctrl.core.initial_guess(START))  # so it starts cold again


def test_a_brake_on_a_non_finite_velocity_forgets_the_plan_it_had():
    """Warm, with a good plan to fall back on: a state whose velocity alone is NaN brakes at once
    (the solver is not asked), and the next failed solve brakes too, not back onto the old plan."""
    probe = LocalNmpcController(SMALL).core
    good = SolveResult(plan_vector(probe, START[0], VARIED), True, 7, 0.012, "Solve_Succeeded")
    ctrl, solver = scripted([good, SolveResult(np.zeros(probe.problem.n_w), False, 0, 0.0, "error")])
    assert ctrl.compute(observe(0.0, START[0])).stats.status == STATUS_OK
    odd = START[0].copy()
    odd[4] = np.nan
    braked = ctrl.compute(observe(0.1, odd))
    assert braked.stats.status == STATUS_FALLBACK_BRAKE and braked.stats.detail == "state not finite"
    assert len(solver.calls) == 1 and np.isfinite(braked.acc).all()
    assert ctrl.compute(observe(0.2, START[0])).stats.status == STATUS_FALLBACK_BRAKE


def test_one_iteration_that_keeps_to_the_dynamics_is_flown_and_an_answer_on_its_budget_is_in_time():
    probe = LocalNmpcController(SMALL).core
    w = plan_vector(probe, START[0], VARIED)
    ctrl, _ = scripted([SolveResult(w, False, 1, 0.01, "Maximum_Iterations_Exceeded"),
                        SolveResult(w, True, 5, SMALL.time_budget, "ok"),
                        SolveResult(w, True, 5, 0.09, "ok")], enforce_deadline=True)
    ctrl.core.budget = 0.08
    assert ctrl.compute(observe(0.0, START[0])).stats.status == STATUS_SUBOPTIMAL
    ctrl.core.budget = SMALL.time_budget
    assert ctrl.compute(observe(0.1, START[0])).stats.status == STATUS_OK  # exactly the budget: in time
    ctrl.core.budget = 0.08
    assert ctrl.compute(observe(0.2, START[0])).stats.detail == "over budget (90.0 ms)"


def test_a_warm_start_begins_at_the_drones_measured_state():
    probe = LocalNmpcController(SMALL).core
    w = plan_vector(probe, START[0], VARIED)
    ctrl, solver = scripted([SolveResult(w, True, 5, 0.01, "ok"), SolveResult(w, True, 5, 0.01, "ok")])
    ctrl.compute(observe(0.0, START[0]))
    measured = np.array([0.06, 5.01, 1.49, 0.52, 0.01, -0.01])  # not quite where the plan put it
    ctrl.compute(observe(0.1, measured))
    warm = solver.calls[1][0]
    np.testing.assert_array_equal(warm[probe.pos_index[0, 0]], measured[:3])
    np.testing.assert_array_equal(warm[probe.vel_index[0, 0]], measured[3:])
    np.testing.assert_array_equal(warm[probe.pos_index[1, 0]], probe.shifted(w)[probe.pos_index[1, 0]])


def test_a_slow_drone_brakes_to_rest_within_the_horizon_and_a_nan_velocity_is_not_braked_on():
    core = LocalNmpcController(SMALL).core
    slow = core._brake(0, np.array([0.0, 0.0, 1.0, 0.3, 0.0, 0.0]), 0.0, "why")
    np.testing.assert_allclose(slow.plan.states[:, 3], [0.3, 0.1, 0.0, 0.0, 0.0], atol=1e-12)
    assert slow.plan.dt == DT
    for bad in range(3, 6):
        x = np.array([0.0, 0.0, 1.0, 0.3, 0.2, 0.1])
        x[bad] = np.nan
        out = core._brake(0, x, 0.0, "why")
        np.testing.assert_array_equal(out.acc, np.zeros(3))
        assert out.plan is None


def test_a_two_stage_horizon_shifts_its_one_remaining_slack():
    two = LocalNmpcController(scenario_from_toml('[obstacles]\nkind = "none"\n[nmpc]\nhorizon = 2\n')).core
    w = np.arange(two.problem.n_w, dtype=float)
    moved = two.shifted(w)
    ss = two.problem.s_index
    np.testing.assert_array_equal(moved[ss[1]], w[ss[2]])


def test_the_solver_kind_and_its_settings_come_from_the_scenario_unless_overridden():
    ctrl = LocalNmpcController(SMALL, kind="ipopt")
    assert ctrl.core.solver.kind == "ipopt" and LocalNmpcController(SMALL).core.solver.kind == "rti"
    tight = SMALL.with_overrides(nmpc={"tolerance": 1e-6, "max_iter": 20, "sqp_steps": 3})
    assert (solver_settings(tight).tol, solver_settings(tight).max_iter, solver_settings(tight).sqp_steps) == (1e-6, 20, 3)
    assert LocalNmpcController(tight).core.solver.sqp_steps == 3
    turned = SMALL.with_overrides(mission={"u_ref": [0.0, 0.6, 0.8]})
    values = dict(zip(SCALARS, scalar_params(turned)))
    assert [values[f"u_ref_{a}"] for a in "xyz"] == pytest.approx(list(turned.mission.direction))
    assert values["u_ref_y"] != values["u_ref_z"]


def test_no_more_cylinders_than_slots_are_given_nearest_first():
    trees = np.array([[3.0, 0.0, 0.3], [1.0, 0.0, 0.5], [2.0, 0.0, 0.2], [0.0, 1.5, 0.1]])
    slots = obstacle_slots(np.array([0.0, 0.0, 1.0]), trees, 4.0, 2, 0.25)
    np.testing.assert_allclose(slots, [[1.0, 0.0, 0.75, 1.0], [0.0, 1.5, 0.35, 1.0]])


def sideways_one_by_one(guess, vel, u_ref, slots, others, d_agent, active):
    """The warm-start rule of ``core.SidewaysGuess`` worked out position by position: the oracle
    for its compiled form."""
    heading = np.array(vel[:2] if math.hypot(*vel[:2]) > 0.05 else u_ref[:2], dtype=float)
    if math.hypot(*heading) < 1e-9:
        return guess.copy()
    heading /= math.hypot(*heading)
    right = np.array([heading[1], -heading[0]])
    out = guess.copy()
    for k, g in enumerate(guess):
        conflicts = [(c[:2], c[2] + 0.1) for c in slots if c[3] > 0]
        conflicts += [(o[:2], d_agent + 0.15) for o, on in zip(others[k], active) if on and abs(g[2] - o[2]) < d_agent]
        for centre, clearance in conflicts:
            gap = g[:2] - centre
            side = float(gap @ right)
            depth = max(clearance - math.hypot(*gap), 0.0)
            out[k, :2] += (1.0 if abs(side) < 1e-3 else math.copysign(1.0, side)) * depth * right
    return out


def test_the_sideways_guess_moves_each_guessed_position_out_of_its_conflicts_to_its_side():
    """Cylinders within their keep-out plus 0.1 m and active drones within d_agent in height (within
    d_agent + 0.15 m across) push a guessed position sideways, perpendicular to the heading, to
    the side it lies on (dead centre: to the right); inactive slots and drones do not."""
    from agent.nmpc.core import SidewaysGuess
    sideways_guess = SidewaysGuess(20, 8, 3)
    rng = np.random.default_rng(3)
    moved = 0
    for trial in range(300):
        guess = np.column_stack([rng.uniform(-2, 2, (20, 2)), 1 + rng.normal(0, 0.2, 20)])
        vel = rng.normal(0, 1, 3) * (trial % 5 != 0)  # a fifth at rest: heading along u_ref
        slots = np.zeros((8, 4))
        live = rng.integers(0, 9)
        slots[:live] = np.column_stack([rng.uniform(-2, 2, (live, 2)), rng.uniform(0.2, 0.6, live), np.ones(live)])
        others = np.concatenate([rng.uniform(-2, 2, (20, 3, 2)), 1 + rng.normal(0, 0.3, (20, 3, 1))], axis=2)
        active = (rng.random(3) > 0.3).astype(float)
        if trial % 7 == 0 and live:
            guess[:, :2] = slots[0, :2]  # dead centre on a cylinder's axis
        got = sideways_guess(guess, vel, (1.0, 0.0, 0.0), slots, others, 0.4, active)
        np.testing.assert_allclose(got, sideways_one_by_one(guess, vel, (1.0, 0.0, 0.0), slots, others, 0.4, active),
                                   rtol=0, atol=1e-12)
        moved += not np.array_equal(got, guess)
    assert moved > 200
    head_on = np.array([[0.5, 0.0, 1.0]])  # a drone straight ahead, heading +x: go right (-y)
    got = SidewaysGuess(1, 8, 1)(head_on, np.array([1.0, 0, 0]), (1.0, 0.0, 0.0), np.zeros((8, 4)),
                         np.array([[[0.5, 0.0, 1.0]]]), 0.4, np.ones(1))
    np.testing.assert_allclose(got, [[0.5, -0.55, 1.0]])


def test_a_sideways_guess_ignores_what_an_inactive_slot_or_drone_holds_even_a_nan():
    from agent.nmpc.core import SidewaysGuess
    guess = np.column_stack([np.linspace(0.0, 2.0, 20), np.zeros(20), np.ones(20)])
    slots = np.zeros((8, 4))
    slots[0] = [1.0, 0.05, 0.3, 1.0]
    slots[1] = [np.nan, np.nan, np.nan, 0.0]  # dead
    others = np.full((20, 2, 3), np.nan)
    others[:, 0] = [1.5, 0.0, 1.0]
    sideways = SidewaysGuess(20, 8, 2)
    got = sideways(guess, np.array([1.0, 0, 0]), (1.0, 0.0, 0.0), slots, others, 0.4, np.array([1.0, 0.0]))
    clean = slots.copy()
    clean[1] = 0.0
    expected = sideways(guess, np.array([1.0, 0, 0]), (1.0, 0.0, 0.0), clean, np.nan_to_num(others), 0.4,
                        np.array([1.0, 0.0]))
    assert np.isfinite(got).all() and not np.array_equal(got, guess)
    np.testing.assert_array_equal(got, expected)
