"""The real-time-iteration solver (agent/nmpc/rti.py): the same NLP as fatrop, solved by SQP steps
on a condensed QP. Its answers are checked against fatrop's on problems recorded from a forest
flight, against the real (nonlinear) constraints, and in closed loop."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from agent.controller import STATUS_FALLBACK_BRAKE, STATUS_FALLBACK_PLAN, STATUS_OK, Neighbour, Observation
from agent.factory import make_controller
from agent.nmpc import rti as rti_module
from agent.nmpc.central import CentralizedSolver
from agent.nmpc.local import LocalNmpcController, local_shape
from agent.nmpc.problem import build_problem
from agent.nmpc.rti import RtiSolver
from agent.nmpc.settings import SolverSettings
from agent.nmpc.solver import make_solver
from orchestrator.inprocess import make_policy
from simulator.flight import DecentralizedPolicy, fly
from swarm_common.schema import ConfigError
from swarm_common.metrics import MetricParams, summarize
from swarm_common.scenario import load_scenario, scenario_from_toml
from swarm_common.world import make_world

# A drone, a cylinder ahead of it and a neighbour coming the other way: every kind of row.
SMALL = scenario_from_toml('[nmpc]\nhorizon = 8\nobstacle_slots = 2\n[obstacles]\nkind = "explicit"\n'
                           'list = [[0.8, 5.02, 0.3]]\n')
START = Observation(0.0, np.array([0.0, 5.0, 1.5]), np.array([0.5, 0.0, 0.0]),
                    [Neighbour("b", 0.0, np.array([1.2, 5.3, 1.5]), np.array([-0.5, 0.0, 0.0]))],
                    np.array([[0.8, 5.02, 0.3]]))


def problem_of(ctrl: LocalNmpcController, obs: Observation):
    """(w0, params, lbx, ubx) as the core hands them to its solver at this observation, cold."""
    core = ctrl.core
    x0 = np.concatenate([obs.pos, obs.vel])[None]
    params = ctrl.parameters(obs)
    w0 = ctrl.break_symmetry(core.initial_guess(x0), params, obs.vel)
    return (w0, params, *core.bounds(x0))


def inequality_rows(problem, w: np.ndarray, params: np.ndarray) -> np.ndarray:
    g = np.asarray(ca.Function("g", [problem.nlp["x"], problem.nlp["p"]], [problem.nlp["g"]])(w, params)).ravel()
    return g[~np.array(problem.equality)]


def test_converged_steps_reach_fatrop_s_optimum_and_every_plan_meets_the_real_constraints():
    ctrl = LocalNmpcController(SMALL, kind="fatrop")
    args = problem_of(ctrl, START)
    ref = ctrl.core.solver.solve(*args)
    problem = ctrl.core.problem
    converged = RtiSolver(problem, SolverSettings("rti", sqp_steps=40)).solve(*args)
    assert ref.success and converged.success and converged.iterations < 40  # stopped on a small step
    u0 = problem.u_index[0]
    np.testing.assert_allclose(converged.w[u0], ref.w[u0], atol=1e-2)
    np.testing.assert_allclose(converged.w[problem.pos_index.ravel()], ref.w[problem.pos_index.ravel()], atol=5e-3)
    one = RtiSolver(problem).solve(*args)
    assert one.iterations == 1
    for result in (one, converged):
        # Linearised convex residuals lie below the real ones: every real safety row holds.
        assert inequality_rows(problem, result.w, args[1]).min() >= -1e-6
        assert ctrl.core.dynamics_residual(result.w) < 1e-9
        assert (result.w >= args[2] - 1e-7).all() and (result.w <= args[3] + 1e-7).all()


def test_after_the_first_step_only_steps_that_lower_the_cost_are_taken():
    ctrl = LocalNmpcController(SMALL, kind="rti")
    w0, params, lbx, ubx = problem_of(ctrl, START)
    problem = ctrl.core.problem
    cost = ca.Function("f", [problem.nlp["x"], problem.nlp["p"]], [problem.nlp["f"]])
    costs = []
    for steps in range(1, 9):
        out = RtiSolver(problem, SolverSettings("rti", sqp_steps=steps)).solve(w0, params, lbx, ubx)
        assert out.success and 1 <= out.iterations <= steps
        assert inequality_rows(problem, out.w, params).min() >= -1e-6
        costs.append(float(cost(out.w, params)))
    assert all(b <= a + 1e-12 for a, b in zip(costs, costs[1:])) and costs[-1] < costs[0]


def test_a_row_left_out_of_the_first_working_set_is_added_when_the_solution_breaks_it(monkeypatch):
    ctrl = LocalNmpcController(SMALL, kind="rti")
    args = problem_of(ctrl, START)
    full = RtiSolver(ctrl.core.problem).solve(*args)
    monkeypatch.setattr(rti_module, "NEAR_BOUND", -1.0)  # no row starts in the working set
    lazy = RtiSolver(ctrl.core.problem)
    out = lazy.solve(*args)
    assert lazy.stats()["qp_rounds"] > 1
    np.testing.assert_allclose(out.w, full.w, atol=1e-6)
    assert inequality_rows(ctrl.core.problem, out.w, args[1]).min() >= -1e-6


def test_refusals_and_failures_reach_the_core_s_fallbacks():
    ctrl = LocalNmpcController(SMALL, kind="rti")
    w0, params, lbx, ubx = problem_of(ctrl, START)
    solver = ctrl.core.solver
    bad = params.copy()
    bad[0] = np.nan
    assert not solver.solve(w0, bad, lbx, ubx).success
    crossed = lbx.copy()
    crossed[ctrl.core.problem.u_index[2]] = 5.0  # above the upper bound: no QP solution
    failed = solver.solve(w0, params, crossed, ubx)
    assert not failed.success and "qp failed" in failed.status
    assert ctrl.compute(START).stats.status == STATUS_OK
    ctrl.core.solver.solve = lambda *a: failed
    later = Observation(0.1, START.pos + [0.05, 0, 0], START.vel, START.neighbours, START.obstacles)
    assert ctrl.compute(later).stats.status == STATUS_FALLBACK_PLAN
    ctrl.core.reset()
    assert ctrl.compute(later).stats.status == STATUS_FALLBACK_BRAKE


def every_row_qp(solver: RtiSolver, w0, params, lbx, ubx) -> np.ndarray:
    """The first SQP step's QP with every safety row, every velocity box and every slack, solved
    by DAQP in one go: what the working set must reproduce."""
    import daqp

    q, t, (lb_q, ub_q, boxed, box_lb, box_ub, _) = solver.start(w0, params, lbx, ubx)
    H, f = solver._cost(q)
    rows = solver._jac_q.T
    A = np.vstack([rows, solver.T[boxed]])
    offset = solver._g - rows @ q
    inf = rti_module.INF
    lower = np.concatenate([lb_q, solver._lbg - offset, box_lb - t[boxed]])
    upper = np.concatenate([ub_q, np.full(len(offset), inf), box_ub - t[boxed]])
    x, _, flag, _ = daqp.solve(H, f, A, upper, np.maximum(lower, -inf))
    assert flag == 1
    return solver.T @ np.asarray(x) + t


@pytest.mark.parametrize("factored", [False, True])  # (a local QP is solved unfactored; forced here)
@pytest.mark.parametrize("gap", [0.6, 0.05])  # a neighbour near (rows active), and inside the safety distance (slacks)
def test_the_working_set_answer_is_the_whole_qp_s(gap, factored):
    ctrl = LocalNmpcController(SMALL, kind="rti")
    near = Neighbour("b", 0.0, START.pos + [gap, 0.0, 0.0], np.zeros(3))
    obs = Observation(0.0, START.pos, START.vel, [near], START.obstacles)
    args = problem_of(ctrl, obs)
    solver = RtiSolver(ctrl.core.problem)
    solver.factored = factored
    out = solver.solve(*args)
    whole = every_row_qp(RtiSolver(ctrl.core.problem), *args)
    assert out.success
    np.testing.assert_allclose(out.w, whole, atol=1e-7)
    slacks = np.concatenate(ctrl.core.problem.s_index[1:])
    assert (out.w[slacks].max() > 1e-3) == (gap < 0.25)  # the slacks were needed exactly when inside


def test_a_rejected_step_leaves_nothing_of_itself_behind(monkeypatch):
    """A trial step whose cost is not a number is rejected, and the next attempt starts from the
    restored derivatives (none of the trial's values linger)."""
    ctrl = LocalNmpcController(SMALL, kind="rti")
    args = problem_of(ctrl, START)
    solver = RtiSolver(ctrl.core.problem, SolverSettings("rti", sqp_steps=4))
    buffer, call = solver._derivs
    calls = []

    def poisoned():
        call()
        calls.append(1)
        if len(calls) == 3:  # 1: the guess, 2: the first step (always taken), 3: the second step, on trial
            solver._cost_value[0] = np.nan
            solver._jac_q[:] = np.nan

    solver._derivs = (buffer, poisoned)
    out = solver.solve(*args)
    assert len(calls) >= 4 and out.success and out.iterations >= 1, (len(calls), out.status, out.iterations)
    assert inequality_rows(ctrl.core.problem, out.w, args[1]).min() >= -1e-6


def test_nan_bounds_are_refused_and_a_reset_solver_answers_as_a_fresh_one():
    ctrl = LocalNmpcController(SMALL, kind="rti")
    w0, params, lbx, ubx = problem_of(ctrl, START)
    solver = ctrl.core.solver
    bad = lbx.copy()
    bad[ctrl.core.problem.u_index[0][0]] = np.nan
    refused = solver.solve(w0, params, bad, ubx)
    assert not refused.success and refused.status == "refused: NaN bounds"
    fresh = RtiSolver(ctrl.core.problem).solve(w0, params, lbx, ubx)
    solver.solve(w0, params + 0.01, lbx, ubx)  # leaves its active rows behind
    ctrl.core.reset()
    np.testing.assert_array_equal(solver.solve(w0, params, lbx, ubx).w, fresh.w)


@pytest.mark.slow  # ten centralized drones, cold, about 20 s
def test_a_working_set_that_needs_many_rounds_settles_on_ten_drones_at_high_speed():
    """Ten drones bunched near two cylinders, cold starts at up to ~15 m/s: one of these QPs needs
    9 rounds to settle its working set (a fixed cap of 8 once made it fail). Their QPs are large,
    so DAQP gets them factored (``RtiSolver._solve_factored``, the inputs' bounds a working set of
    rows too): the same plans as DAQP's own dense solve, with bounds held."""
    rng = np.random.default_rng(8)
    sc = scenario_from_toml('[swarm]\nn_agents = 10\n[nmpc]\nhorizon = 20\nobstacle_slots = 2\n')
    obstacles = np.column_stack([rng.normal(1, 1, (6, 1)), rng.normal(5, 1, (6, 1)), rng.uniform(0.1, 0.4, (6, 1))])
    central = CentralizedSolver(sc, obstacles, "rti")
    solver, problem = central.core.solver, central.core.problem
    dense = RtiSolver(problem)
    dense.factored = False
    assert solver.factored
    rounds, at_bound = [], 0
    for _ in range(8):
        pos = np.array([0.0, 5.0, 1.5]) + rng.normal(0, 1.0, (10, 3))
        vel = rng.normal(0, 6.0, (10, 3))
        x0 = np.hstack([pos, vel])
        params = central.parameters(pos, vel)
        w0 = central.break_symmetry(central.core.initial_guess(x0), params, vel)
        lbx, ubx = central.core.bounds(x0)
        out = solver.solve(w0, params, lbx, ubx)
        assert out.success, out.status
        assert inequality_rows(problem, out.w, params).min() >= -1e-6
        assert (out.w >= lbx - 1e-7).all() and (out.w <= ubx + 1e-7).all()
        rounds.append(solver.stats()["qp_rounds"])
        np.testing.assert_allclose(out.w, dense.solve(w0, params, lbx, ubx).w, atol=1e-6)
        inputs = np.concatenate(problem.u_index)
        at_bound += int(np.isclose(out.w[inputs], ubx[inputs], atol=1e-7).sum()
                        + np.isclose(out.w[inputs], lbx[inputs], atol=1e-7).sum())
    assert max(rounds) >= 9
    assert at_bound > 0  # the inputs' bounds were held (they are rows of the factored QP)


def test_overflowing_numbers_and_a_qp_solver_that_raises_are_failures_never_exceptions(monkeypatch):
    ctrl = LocalNmpcController(SMALL, kind="rti")
    w0, params, lbx, ubx = problem_of(ctrl, START)
    solver, layout = ctrl.core.solver, ctrl.core.problem.layout
    huge = params.copy()
    huge[layout.slices["ext_pos"]] = 1e200  # finite, but its squares overflow
    out = solver.solve(w0, huge, lbx, ubx)
    assert not out.success and out.iterations == 0 and "non-finite" in out.status

    def broken(*args, **kwargs):
        raise ValueError("bad input")

    monkeypatch.setattr(rti_module.daqp, "solve", broken)
    out = solver.solve(w0, params, lbx, ubx)
    assert not out.success and out.iterations == 0 and out.status == "error: ValueError: bad input"
    assert ctrl.compute(START).stats.status == STATUS_FALLBACK_BRAKE  # first step: nothing to follow


def test_held_inputs_are_refused_with_a_clear_error():
    with pytest.raises(ConfigError, match='control_horizon = 4 needs solver = "fatrop" or "ipopt"'):
        scenario_from_toml('[nmpc]\nhorizon = 8\ncontrol_horizon = 4\n')  # rti, the default
    assert scenario_from_toml('[nmpc]\nhorizon = 8\ncontrol_horizon = 4\nsolver = "fatrop"\n').nmpc.control_steps == 4
    held = SMALL.with_overrides(nmpc={"control_horizon": 4, "solver": "fatrop"})
    with pytest.raises(ValueError, match="no held inputs"):
        RtiSolver(build_problem(local_shape(held)))


def test_the_centralized_problem_converges_to_fatrop_s_optimum_too():
    sc = scenario_from_toml('[swarm]\nn_agents = 3\n[nmpc]\nhorizon = 6\nobstacle_slots = 1\n'
                            '[obstacles]\nkind = "explicit"\nlist = [[1.0, 5.0, 0.3]]\n')
    obstacles = np.array([[1.0, 5.0, 0.3]])
    pos = np.array([[0.0, 4.8, 1.5], [0.0, 5.3, 1.5], [0.2, 5.0, 1.6]])
    vel = np.tile([0.5, 0.0, 0.0], (3, 1))
    fat = CentralizedSolver(sc, obstacles, "fatrop")
    x0 = np.hstack([pos, vel])
    args = (fat.core.initial_guess(x0), fat.parameters(pos, vel), *fat.core.bounds(x0))
    ref = fat.core.solver.solve(*args)
    out = make_solver(fat.shape, SolverSettings("rti", sqp_steps=40)).solve(*args)
    assert ref.success and out.success
    np.testing.assert_allclose(out.w, ref.w, atol=5e-3)
    assert inequality_rows(fat.core.problem, out.w, args[1]).min() >= -1e-6


@pytest.fixture(scope="module")
def forest_problems():
    """Every local problem of a 4 s fatrop flight of forest-c (the drones entering the forest)."""
    sc = load_scenario("forest-c").with_overrides(mission={"duration": 4.0})
    world = make_world(sc, 3)
    controllers = [make_controller("nmpc", sc, solver="fatrop") for _ in range(sc.swarm.n_agents)]
    problems = []

    class Recorder:
        def solve(self, *args):
            problems.append([np.array(a, copy=True) for a in args])

    for c in controllers:
        c.core.shadow = Recorder()
    fly(world, DecentralizedPolicy(controllers, world))
    return controllers[0].core, problems


@pytest.mark.slow  # a closed-loop flight records the problems
def test_on_recorded_forest_problems_rti_matches_fatrop_and_keeps_every_real_safety_row(forest_problems):
    core, problems = forest_problems
    problem = core.problem
    converged = RtiSolver(problem, SolverSettings("rti", sqp_steps=100))
    one_step = RtiSolver(problem)
    u0, plan = problem.u_index[0], problem.pos_index.ravel()
    assert len(problems) == 200
    for w0, params, lbx, ubx in problems[::4]:
        ref = core.solver.solve(w0, params, lbx, ubx)
        out = converged.solve(w0, params, lbx, ubx)
        assert ref.success and out.success
        # Stated tolerance: the first input within 0.01 m/s^2, the plan within 5 mm.
        assert np.abs(out.w[u0] - ref.w[u0]).max() < 1e-2
        assert np.abs(out.w[plan] - ref.w[plan]).max() < 5e-3
        step = one_step.solve(w0, params, lbx, ubx)
        assert step.success and inequality_rows(problem, step.w, params).min() >= -1e-6


@pytest.mark.slow  # closed-loop flights
@pytest.mark.parametrize("mode", ["decentralized", "centralized"])
def test_rti_flies_the_forest_without_contact_and_the_same_way_twice(mode):
    sc = load_scenario("forest-c").with_overrides(nmpc={"solver": "rti"}, mission={"duration": 12.0})
    if mode == "centralized":
        sc = sc.with_overrides(swarm={"n_agents": 3}, mission={"duration": 6.0})
    runs = []
    for _ in range(2):
        world = make_world(sc, 3)
        runs.append(fly(world, make_policy(world, "nmpc", mode)))
    a, b = (r.trajectory for r in runs)
    np.testing.assert_array_equal(a.pos, b.pos)  # deterministic: same seed, same trajectory
    summary = summarize(a.t, a.pos, a.vel, world.obstacles, MetricParams.from_scenario(sc))
    assert summary.agent_collisions == 0 and summary.obstacle_collisions == 0
    assert (a.extra["status"][:-1] == STATUS_OK).mean() > 0.99
    flown = a.pos[-1, :, 0] - a.pos[0, :, 0]
    assert flown.min() > 0.5 * sc.mission.v_ref * sc.mission.duration  # every drone went on, into the forest


def test_a_local_controller_solves_without_loading_scipy():
    """Only a large (centralized) QP is factored by LAPACK through scipy: an agent process, which
    solves local QPs alone, never loads it (about 20 MB and 0.1 s of start-up per process; at 50
    agents, a gigabyte)."""
    import subprocess
    import sys
    code = ("import sys\nfrom agent.nmpc.local import LocalNmpcController\n"
            "from swarm_common.scenario import load_scenario\n"
            "from agent.controller import Observation, Neighbour\nimport numpy as np\n"
            "ctrl = LocalNmpcController(load_scenario('forest-c'), kind='rti', compile=False)\n"
            "assert not ctrl.core.solver.factored\n"
            "obs = Observation(0.0, np.array([0.0, 5.0, 1.5]), np.array([0.5, 0.0, 0.0]), "
            "[Neighbour('b', 0.0, np.array([0.5, 5.1, 1.5]), np.zeros(3))], np.array([[0.8, 5.02, 0.3]]))\n"
            "assert ctrl.compute(obs).plan is not None\n"
            "print('scipy' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_a_centralized_flight_solves_factored_and_flies_dense_s_plans():
    """The centralized QP is large, so it reaches DAQP factored (``RtiSolver._solve_factored``): in a
    warm closed loop its final round is factored at every step, and its plans are DAQP's own dense
    form's on the same inputs (that solver flies alongside as the core's shadow)."""
    from agent.nmpc.central import CentralizedPolicy
    sc = load_scenario("forest-c").with_overrides(nmpc={"solver": "rti"}, mission={"duration": 3.0})
    world = make_world(sc, 3)
    policy = CentralizedPolicy(world, "rti", False)
    core = policy.solver.core
    dense = RtiSolver(core.problem)
    dense.factored = False
    core.shadow = dense
    solver, plans, forms = core.solver, [], []
    solve = solver.solve

    def recorded(*args):
        out = solve(*args)
        plans.append(out.w)
        forms.append(solver.stats().get("qp_factored"))
        return out

    solver.solve = recorded
    fly(world, policy)
    assert solver.factored and len(plans) >= 25 and all(forms)
    for flown, shadow in zip(plans, core.shadow_results):
        assert shadow.success
        np.testing.assert_allclose(flown, shadow.w, atol=1e-8)


def test_a_hessian_too_stiff_for_the_factored_form_is_solved_in_daqp_s_own():
    """Extreme but allowed weights (speed and direction 1e6, effort 0) leave the Hessian nearly
    singular: the factored form then finds the QP infeasible (an adversarial review's case), and
    the round is solved again in DAQP's own form, which does not."""
    rng = np.random.default_rng(7)
    sc = scenario_from_toml('[swarm]\nn_agents = 4\n[nmpc]\nhorizon = 20\nobstacle_slots = 2\nw_nav = 1e6\n'
                            'w_dir = 1e6\nw_u = 0.0\n')
    obstacles = np.column_stack([rng.normal(1, 1, (6, 1)), rng.normal(5, 1, (6, 1)), rng.uniform(0.1, 0.4, (6, 1))])
    central = CentralizedSolver(sc, obstacles, "rti")
    solver, problem = central.core.solver, central.core.problem
    assert solver.factored
    rng = np.random.default_rng(7)
    forms = []
    for _ in range(6):
        pos, vel = np.array([0.0, 5.0, 1.5]) + rng.normal(0, 0.5, (4, 3)), rng.normal(0, 3, (4, 3))
        x0 = np.hstack([pos, vel])
        params = central.parameters(pos, vel)
        w0 = central.break_symmetry(central.core.initial_guess(x0), params, vel)
        lbx, ubx = central.core.bounds(x0)
        solver.reset()
        out = solver.solve(w0, params, lbx, ubx)
        assert out.success, out.status
        assert inequality_rows(problem, out.w, params).min() >= -1e-6
        forms.append(solver.stats()["qp_factored"])
    assert not all(forms)  # (some were solved in DAQP's own form)
