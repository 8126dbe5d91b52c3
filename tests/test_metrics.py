"""Hand-computed cases for the paper's metrics."""

import math

import numpy as np
import pytest

from swarm_common.metrics import MetricParams, mission_time, series, summarize

PARAMS = MetricParams(d_ref=1.0, v_ref=0.5, u_ref=(1.0, 0.0, 0.0), arrival=10.0, neighbours=3,
                      drone_radius=0.1, transient=0.0)


def line_formation(spacing: float, steps: int = 5, speed: float = 0.5, n: int = 4):
    t = 0.1 * np.arange(steps)
    pos = np.zeros((steps, n, 3))
    vel = np.zeros((steps, n, 3))
    for k in range(steps):
        pos[k, :, 1] = spacing * np.arange(n)
        pos[k, :, 0] = speed * t[k]
        vel[k, :, 0] = speed
    return t, pos, vel


def test_perfect_order_and_speed():
    t, pos, vel = line_formation(1.0)
    s = summarize(t, pos, vel, np.zeros((0, 3)), PARAMS)
    assert s.mean["order"] == pytest.approx(1.0)
    assert s.mean["E_v"] == pytest.approx(0.0)
    assert s.mean["R_v"] == pytest.approx(0.0)
    assert s.mean["agent_safety"] == 1.0 and s.mean["obs_safety"] == 1.0
    assert s.agent_collisions == 0 and s.obstacle_collisions == 0


def test_exact_inter_agent_distance_error():
    # 4 drones on a line 1.2 m apart, K = 3: every drone's neighbours are the other three.
    # Distances per drone: ends {1.2, 2.4, 3.6}, inner {1.2, 1.2, 2.4}; |d - 1| / 1 averaged:
    t, pos, vel = line_formation(1.2)
    expected = (2 * np.mean([0.2, 1.4, 2.6]) + 2 * np.mean([0.2, 0.2, 1.4])) / 4
    s = series(t, pos, vel, np.zeros((0, 3)), PARAMS)
    np.testing.assert_allclose(s.E_d, expected)
    np.testing.assert_allclose(s.R_d, (3.6 - 1.2) / 1.0)


def test_opposite_velocities_give_negative_order_and_speed_error():
    t, pos, vel = line_formation(1.0, n=2)
    vel[:, 1, 0] = -0.25
    s = series(t, pos, vel, np.zeros((0, 3)), PARAMS)
    np.testing.assert_allclose(s.order, -1.0)
    np.testing.assert_allclose(s.E_v, (0 + 0.25 / 0.5) / 2)
    np.testing.assert_allclose(s.R_v, 0.25 / 0.5)


def test_known_collision_counts():
    t, pos, vel = line_formation(1.0, steps=10, n=3)
    pos[2:4, 1] = pos[2:4, 0] + [0.05, 0, 0]  # drone 1 touches drone 0 for two steps ...
    pos[6, 1] = pos[6, 0] + [0.1, 0, 0]        # ... and once more later: two episodes
    cylinder = np.array([[pos[5, 2, 0], pos[5, 2, 1] + 0.2, 0.35]])  # drone 2 inside it near k=5
    s = summarize(t, pos, vel, cylinder, PARAMS)
    assert s.agent_collisions == 2
    assert s.obstacle_collisions == 1
    per_step = series(t, pos, vel, cylinder, PARAMS)
    assert per_step.agent_safety[2] == pytest.approx(1 - 1 / 3)
    inside = np.hypot(pos[:, 2, 0] - cylinder[0, 0], pos[:, 2, 1] - cylinder[0, 1]) < 0.35 + 0.1
    np.testing.assert_allclose(per_step.obs_safety, 1 - inside / 3)
    assert s.min_agent_distance == pytest.approx(0.05)


@pytest.mark.parametrize("gap, contact", [(0.07, True), (0.099, True), (0.101, False), (0.2, False)])
def test_an_obstacle_collision_is_the_body_touching_the_surface(gap, contact):
    """The drone is a sphere of drone_radius (0.1): closer than that to a cylinder's surface, it touches."""
    t, pos, vel = line_formation(1.0, steps=3, n=2)
    cylinder = np.array([[pos[1, 0, 0], pos[1, 0, 1] - 0.5 - gap, 0.5]])  # drone 0 passes gap from its surface
    s = summarize(t, pos, vel, cylinder, PARAMS)
    assert s.obstacle_collisions == int(contact)
    assert s.min_obstacle_clearance == pytest.approx(gap)


def test_mission_time_is_when_the_last_drone_crosses():
    t = 0.5 * np.arange(5)
    pos = np.zeros((5, 2, 3))
    pos[:, 0, 0] = [8, 9, 10, 11, 12]
    pos[:, 1, 0] = [7, 8, 9, 10.5, 11]
    assert mission_time(t, pos, PARAMS) == pytest.approx(1.5)
    pos[:, 1, 0] = 0
    assert np.isnan(mission_time(t, pos, PARAMS))


def test_lost_drones_leave_t_and_the_flock_metrics_but_not_the_safety_record():
    t, pos, vel = line_formation(1.0, steps=30, n=3)
    pos[:, 2] = pos[0, 2]  # drone 2 stays behind (its controller was lost)...
    vel[:, 2] = 0.0
    pos[10:12, 2, :] = pos[10:12, 1, :] + [0.05, 0.0, 0.0]  # ...and a flying drone grazes it once
    params = MetricParams(d_ref=1.0, v_ref=0.5, u_ref=(1.0, 0.0, 0.0), arrival=1.0, neighbours=3,
                          drone_radius=0.1, transient=0.0)
    drones = ["cf1", "cf2", "cf3"]
    all_in = summarize(t, pos, vel, np.zeros((0, 3)), params, drones=drones)
    assert not all_in.completed and all_in.lost == []  # the drone left behind never arrives
    scored = summarize(t, pos, vel, np.zeros((0, 3)), params, lost=["cf3", "cf9"], drones=drones)
    assert scored.completed and scored.T == pytest.approx(2.0) and scored.lost == ["cf3"]
    assert scored.mean["E_v"] == pytest.approx(0.0) and scored.mean["order"] == pytest.approx(1.0)
    assert scored.agent_collisions == 1 and scored.mean["agent_safety"] < 1.0  # it still counts as in the way
    nobody = summarize(t, pos, vel, np.zeros((0, 3)), params, lost=drones, drones=drones)
    assert not nobody.completed and math.isnan(nobody.T) and math.isnan(nobody.mean["order"])
    assert nobody.agent_collisions == 1


def test_tracking_error_is_plan_vs_flown_over_commanded_steps_one_period_apart():
    from swarm_common.metrics import tracking_errors

    dt = 0.1
    t = np.arange(6) * dt
    acc = np.tile([[[0.5, 0.0, 0.0]]], (6, 1, 1))
    pos, vel = np.zeros((6, 1, 3)), np.zeros((6, 1, 3))
    for k in range(1, 6):  # the double integrator itself
        pos[k] = pos[k - 1] + vel[k - 1] * dt + 0.5 * acc[k - 1] * dt * dt
        vel[k] = vel[k - 1] + acc[k - 1] * dt
    np.testing.assert_allclose(tracking_errors(t, pos, vel, acc, dt), 0.0, atol=1e-12)
    lagging = pos.copy()
    lagging[3:, 0, 0] -= 0.01  # 1 cm short after the step from row 2
    errors = tracking_errors(t, lagging, vel, acc, dt)
    assert errors.max() == pytest.approx(0.01) and (errors > 1e-9).sum() == 1
    gap = np.delete(np.arange(6), 3)  # a tick the recorder did not keep: that pair is not one period
    assert len(tracking_errors(t[gap], pos[gap], vel[gap], acc[gap], dt)) == 3
    hovering = acc.copy()
    hovering[:2] = 0.0  # take-off / hover rows: no command, not the plan's
    assert len(tracking_errors(t, pos, vel, hovering, dt)) == 3
    assert len(tracking_errors(t[:1], pos[:1], vel[:1], acc[:1], dt)) == 0


def test_the_printed_summary_says_what_each_figure_means():
    from swarm_common.metrics import SERIES, SERIES_MEANING, format_summary

    t = np.arange(0, 5, 0.1)
    pos = np.zeros((len(t), 2, 3))
    pos[:, 1, 0] = 0.8
    pos[:, :, 0] += 0.5 * t[:, None]
    vel = np.tile([0.5, 0.0, 0.0], (len(t), 2, 1))
    params = MetricParams(d_ref=0.8, v_ref=0.5, drone_radius=0.1, arrival=100.0, transient=0.0, neighbours=1,
                          u_ref=(1.0, 0.0, 0.0))
    lines = format_summary(summarize(t, pos, vel, np.zeros((0, 3)), params)).splitlines()
    for name in SERIES:
        (line,) = [line for line in lines if line.split()[0] == name]
        assert line.endswith(SERIES_MEANING[name])
    assert "E_d                 0.000 +- 0.000" in "\n".join(lines)  # exactly d_ref apart, at v_ref
