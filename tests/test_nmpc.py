"""The NMPC swarm model: behaviour of the local and centralized solves in closed loop."""

import numpy as np
import pytest

from agent.controller import (
    STATUS_FALLBACK_BRAKE, STATUS_FALLBACK_PLAN, STATUS_OK, STATUS_SUBOPTIMAL, Neighbour, Observation,
)
from agent.nmpc.local import LocalNmpcController
from orchestrator.inprocess import make_policy, run_inprocess
from simulator.flight import DecentralizedPolicy, fly
from swarm_common.scenario import scenario_from_toml
from swarm_common.world import make_world

pytestmark = pytest.mark.slow  # processes or closed-loop flights: `make test-fast` skips them

OPEN_SPACE = """
[obstacles]
kind = "none"
[mission]
duration = {duration}
"""


def two_drone_world(start_b, duration=14.0):
    sc = scenario_from_toml(OPEN_SPACE.format(duration=duration) + """
[swarm]
n_agents = 2
[start]
kind = "explicit"
positions = [[0.0, 5.0, 1.5], %s]
""" % list(start_b))
    return make_world(sc)


@pytest.mark.parametrize("offset", [0.0, 0.05])  # exactly collinear is the degenerate case
def test_two_drones_head_on_never_violate_separation(offset):
    world = two_drone_world([4.0, 5.0 + offset, 1.5])
    forward = world.scenario
    backward = forward.with_overrides(mission={"u_ref": [-1.0, 0.0, 0.0]})
    policy = DecentralizedPolicy([LocalNmpcController(forward), LocalNmpcController(backward)], world)
    traj = fly(world, policy).trajectory
    dist = np.linalg.norm(traj.pos[:, 0] - traj.pos[:, 1], axis=1)
    assert dist.min() >= forward.d_agent - 1e-3
    assert traj.pos[-1, 0, 0] > traj.pos[-1, 1, 0] + 1.0  # they really passed each other
    assert (traj.extra["status"] == STATUS_OK).all()


def test_drone_dodges_a_non_cooperative_intruder():
    sc = scenario_from_toml(OPEN_SPACE.format(duration=10.0))
    ctrl = LocalNmpcController(sc)
    pos, vel = np.array([0.0, 5.0, 1.5]), np.array([0.5, 0.0, 0.0])
    intruder, intruder_vel = np.array([5.0, 5.0, 1.5]), np.array([-0.5, 0.0, 0.0])
    dmin = np.inf
    for k in range(100):
        obs = Observation(k * 0.1, pos, vel, [Neighbour("x", k * 0.1, intruder, intruder_vel)], np.zeros((0, 3)))
        cmd = ctrl.compute(obs)
        pos, vel = pos + 0.1 * vel + 0.005 * cmd.acc, vel + 0.1 * cmd.acc
        intruder = intruder + 0.1 * intruder_vel
        dmin = min(dmin, np.linalg.norm(pos - intruder))
    assert dmin >= sc.d_agent - 1e-3
    assert pos[0] > intruder[0]


def one_drone_towards(cylinders: list[list[float]], duration: float):
    """One drone from (0, 5, 1.5) along x, past explicit cylinders [x, y, r]."""
    return scenario_from_toml(OPEN_SPACE.format(duration=duration).replace('kind = "none"', f'''kind = "explicit"
list = {cylinders}''') + """
[swarm]
n_agents = 1
[start]
kind = "explicit"
positions = [[0.0, 5.0, 1.5]]
""")


def test_drone_aimed_at_a_cylinder_goes_around_it():
    sc = one_drone_towards([[3.0, 5.0, 0.35]], 30.0)
    world = make_world(sc)
    traj = fly(world, DecentralizedPolicy([LocalNmpcController(sc)], world)).trajectory
    axis = np.hypot(traj.pos[:, 0, 0] - 3.0, traj.pos[:, 0, 1] - 5.0)
    assert axis.min() >= 0.35 + sc.obstacle_clearance - 1e-3
    assert traj.pos[-1, 0, 0] >= sc.arrival


@pytest.mark.parametrize("mode", ["decentralized", "centralized"])
def test_each_cylinder_keeps_its_own_radius(mode):
    """A small and a large cylinder in line: the drone keeps each one's own radius + r + margin
    from its axis (a single obstacles.radius for all would run it into the large one)."""
    sc = one_drone_towards([[2.5, 5.0, 0.15], [6.0, 5.05, 1.0]], 40.0)
    world = make_world(sc)
    pos = fly(world, make_policy(world, "nmpc", mode)).trajectory.pos[:, 0]
    for x, y, r in ((2.5, 5.0, 0.15), (6.0, 5.05, 1.0)):
        axis = np.hypot(pos[:, 0] - x, pos[:, 1] - y)
        assert axis.min() >= r + sc.obstacle_clearance - 1e-3
        assert axis.min() <= r + sc.obstacle_clearance + 0.3  # it went close: the constraint bit
    assert pos[-1, 0] >= sc.arrival


def test_drone_at_rest_leaves_forwards():
    sc = scenario_from_toml(OPEN_SPACE.format(duration=5.0))
    ctrl = LocalNmpcController(sc)
    pos, vel = np.array([0.0, 5.0, 1.5]), np.zeros(3)
    for k in range(20):
        cmd = ctrl.compute(Observation(k * 0.1, pos, vel, [], np.zeros((0, 3))))
        pos, vel = pos + 0.1 * vel + 0.005 * cmd.acc, vel + 0.1 * cmd.acc
    assert vel[0] > 0.3 and abs(vel[1]) < 0.05


def test_start_inside_safety_distance_returns_least_violating_plan():
    sc = scenario_from_toml(OPEN_SPACE.format(duration=5.0))
    ctrl = LocalNmpcController(sc)
    pos = np.array([0.0, 5.0, 1.5])
    nbr = Neighbour("b", 0.0, pos + [0.05, 0, 0], np.zeros(3))
    cmd = ctrl.compute(Observation(0.0, pos, np.zeros(3), [nbr], np.zeros((0, 3))))
    assert cmd.stats.status in (STATUS_OK, STATUS_SUBOPTIMAL)
    assert cmd.stats.violation > 0.0
    assert np.linalg.norm(cmd.plan.states[-1, :3] - nbr.pos) > np.linalg.norm(pos - nbr.pos)


def test_inputs_after_the_control_horizon_are_held():
    sc = scenario_from_toml(OPEN_SPACE.format(duration=5.0) + "[nmpc]\nhorizon = 20\ncontrol_horizon = 5\nsolver = \"fatrop\"\n")
    ctrl = LocalNmpcController(sc)
    ctrl.compute(Observation(0.0, np.array([0.0, 5.0, 1.5]), np.zeros(3), [], np.zeros((0, 3))))
    _, inputs, _ = ctrl.core.unpack(ctrl.core.w_prev)
    np.testing.assert_allclose(inputs[0, 5:], np.repeat(inputs[0, 4:5], 15, axis=0), atol=1e-8)
    assert np.abs(inputs[0, :5] - inputs[0, 4]).max() > 1e-3  # and the first C are free


def test_failed_and_late_solves_fall_back_to_previous_plan_then_brake():
    sc = scenario_from_toml(OPEN_SPACE.format(duration=5.0))
    ctrl = LocalNmpcController(sc)
    pos, vel = np.array([0.0, 5.0, 1.5]), np.array([0.5, 0.0, 0.0])
    good = ctrl.compute(Observation(0.0, pos, vel, [], np.zeros((0, 3))))
    assert good.stats.status == STATUS_OK
    _, planned, _ = ctrl.core.unpack(ctrl.core.w_prev)
    ctrl.core.budget, ctrl.core.enforce_deadline = 1e-9, True  # every solve is late: a real overrun
    statuses = []
    for k in range(1, sc.nmpc.horizon + 2):
        cmd = ctrl.compute(Observation(0.1 * k, pos, vel, [], np.zeros((0, 3))))
        statuses.append(cmd.stats.status)
        if k == 1:
            np.testing.assert_allclose(cmd.acc, planned[0, 1])
        assert np.linalg.norm(cmd.acc) <= sc.limits.a_max + 1e-9
    assert statuses[: sc.nmpc.horizon - 1] == [STATUS_FALLBACK_PLAN] * (sc.nmpc.horizon - 1)
    assert statuses[-1] == STATUS_FALLBACK_BRAKE


def test_garbage_inputs_never_crash_the_controller():
    sc = scenario_from_toml(OPEN_SPACE.format(duration=5.0))
    ctrl = LocalNmpcController(sc)
    nan = np.full(3, np.nan)
    cmd = ctrl.compute(Observation(0.0, nan, np.zeros(3), [], np.zeros((0, 3))))
    assert cmd.stats.status == STATUS_FALLBACK_BRAKE and np.isfinite(cmd.acc).all()
    bad_nbr = Neighbour("b", 0.0, nan, nan)
    cmd = ctrl.compute(Observation(0.0, np.array([0.0, 5, 1.5]), np.zeros(3), [bad_nbr], np.zeros((0, 3))))
    assert np.isfinite(cmd.acc).all()
    params = ctrl.parameters(Observation(0.0, np.array([0.0, 5, 1.5]), np.zeros(3), [], np.zeros((0, 3))))
    params[:] = np.nan  # straight to the solver boundary: refused (fatrop would never return)
    out = ctrl.core.solve(np.array([[0.0, 5, 1.5, 0.3, 0, 0]]), params, 0.0)[0]
    assert out.stats.status == STATUS_FALLBACK_PLAN and "non-finite" in out.stats.detail
    fresh = LocalNmpcController(sc)  # no previous plan to fall back on: it brakes
    out = fresh.core.solve(np.array([[0.0, 5, 1.5, 0.3, 0, 0]]), params, 0.0)[0]
    assert out.stats.status == STATUS_FALLBACK_BRAKE
    np.testing.assert_allclose(out.acc, [-sc.limits.a_max, 0, 0])  # -v/dt, cut at a_max


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["decentralized", "centralized"])
def test_both_modes_finish_forest_a_without_collision(forest_a, mode):
    s = run_inprocess(forest_a, "nmpc", mode, seed=3, runs_root=None).summary
    assert s.completed
    assert s.agent_collisions == 0 and s.obstacle_collisions == 0
    assert s.mean["order"] > 0.97 and s.mean["E_v"] < 0.03


def test_a_flight_in_an_offset_region_keeps_to_its_frame():
    """A lab whose mocap origin is elsewhere: region, cylinders and starts at negative coordinates."""
    sc = scenario_from_toml("""
[region]
x_min = -12.0
y_min = -3.0
length = 4.0
width = 4.0
[swarm]
n_agents = 3
[obstacles]
kind = "explicit"
list = [[-10.0, -1.2, 0.3], [-9.2, -0.2, 0.5]]
[start]
center = [-12.5, -1.0, 1.5]
[mission]
duration = 30.0
""")
    world = make_world(sc, seed=1)
    out = fly(world, make_policy(world, "nmpc", "decentralized"))
    pos = out.trajectory.pos
    assert out.completed and (pos[-1, :, 0] >= -8.0).all()  # the arrival plane: the region's far edge
    axis = np.hypot(pos[:, :, None, 0] - world.obstacles[:, 0], pos[:, :, None, 1] - world.obstacles[:, 1])
    assert (axis >= world.obstacles[:, 2] + sc.obstacle_clearance - 1e-3).all()


@pytest.mark.parametrize("bad", ["pos", "vel"])
def test_a_warm_controller_brakes_on_a_non_finite_own_state(bad):
    """After steps that leave a warm start and a fallback plan, a NaN state is braked on, not
    answered with the old plan."""
    sc = scenario_from_toml(OPEN_SPACE.format(duration=5.0))
    ctrl = LocalNmpcController(sc)
    pos, vel = np.array([0.0, 5.0, 1.5]), np.array([0.5, 0.0, 0.0])
    for k in range(3):
        out = ctrl.compute(Observation(k * 0.1, pos, vel, [], np.zeros((0, 3))))
        assert out.stats.status in (STATUS_OK, STATUS_SUBOPTIMAL)
        pos, vel = pos + 0.1 * vel, vel + 0.1 * out.acc
    assert ctrl.core.w_prev is not None  # warm
    nan_pos = np.full(3, np.nan) if bad == "pos" else pos
    nan_vel = np.full(3, np.nan) if bad == "vel" else vel
    out = ctrl.compute(Observation(0.3, nan_pos, nan_vel, [], np.zeros((0, 3))))
    assert out.stats.status == STATUS_FALLBACK_BRAKE and np.isfinite(out.acc).all()
    if bad == "pos":
        assert out.acc[0] < -0.1  # against its forward velocity
    else:
        np.testing.assert_array_equal(out.acc, np.zeros(3))  # no velocity to trust: no push
