"""What a controller sees (agent/observation.py), the rule the bus agent and the in-process flight share."""

from __future__ import annotations

import numpy as np

from agent.controller import Plan
from agent.observation import Heard, build_observation, choose_neighbours, distances

OBSTACLES = np.zeros((0, 3))


def plan_at(t0: float) -> Plan:
    return Plan(t0, 0.1, np.zeros((21, 6)))


def test_the_k_nearest_are_chosen_nearest_first_when_more_drones_are_heard():
    own = np.array([0.0, 0.0, 1.0])
    others = np.array([[3.0, 0, 1], [0.5, 0, 1], [0, -2.0, 1], [0, 1.0, 1], [6.0, 0, 1], [0, 0, 2.5]])
    assert choose_neighbours(own, others, 3) == [1, 3, 5]
    assert choose_neighbours(own, others, 1) == [1]
    assert choose_neighbours(own, others, 10) == [1, 3, 5, 2, 0, 4]
    assert choose_neighbours(own, np.zeros((0, 3)), 3) == []


def observe(heard, t=1.0, timeout=0.5, first=False):
    return build_observation(t, np.zeros(3), np.zeros(3), heard, OBSTACLES, timeout, first)


def test_fresh_plans_are_used_and_stale_ones_are_not():
    fresh, edge, stale = plan_at(0.7), plan_at(0.5), plan_at(0.4)
    obs, stale_count = observe([Heard("cf2", 1.0, np.ones(3), np.zeros(3), fresh),
                                Heard("cf3", 1.0, np.ones(3), np.zeros(3), edge),
                                Heard("cf4", 1.0, np.ones(3), np.zeros(3), stale),
                                Heard("cf5", 1.0, np.ones(3), np.zeros(3), None)])
    assert [n.plan for n in obs.neighbours] == [fresh, edge, None, None]
    assert [n.cooperative for n in obs.neighbours] == [True, True, False, False]
    assert stale_count == 2


def test_a_plan_exactly_one_step_old_is_fresh_with_plan_timeout_dt():
    t, dt = 2.3, 0.1
    obs, stale = observe([Heard("cf2", t, np.ones(3), np.zeros(3), plan_at(t - dt))], t=t, timeout=dt)
    assert obs.neighbours[0].plan is not None and stale == 0


def test_a_gone_controller_is_an_obstacle_without_a_plan_even_at_the_first_step():
    for first in (False, True):
        obs, _ = observe([Heard("cf2", 1.0, np.ones(3), np.zeros(3), plan_at(0.9), alive=False)], first=first)
        assert obs.neighbours[0].plan is None and not obs.neighbours[0].cooperative


def test_at_the_first_step_nobody_is_stale_and_everyone_alive_cooperates():
    obs, stale = observe([Heard("cf2", 0.0, np.ones(3), np.zeros(3), None)], t=0.0, first=True)
    assert stale == 0 and obs.neighbours[0].cooperative


def test_the_observation_carries_the_neighbours_state_and_predicts_it_at_constant_velocity_without_a_plan():
    obs, _ = observe([Heard("cf2", 0.8, np.array([1.0, 0, 1]), np.array([0.5, 0, 0]), None)])
    n = obs.neighbours[0]
    assert n.drone == "cf2" and n.t == 0.8
    np.testing.assert_allclose(n.predicted_positions(1.0, 2, 0.1)[:, 0], [1.1, 1.15, 1.2])


def test_one_heard_drone_is_chosen_and_none_gives_indices_that_select_nothing():
    own = np.array([0.0, 0.0, 1.0])
    assert choose_neighbours(own, np.array([[4.0, 0.0, 1.0]]), 3) == [0]
    none = np.zeros((0, 3))
    assert none[choose_neighbours(own, none, 3)].shape == (0, 3)  # integer indices, usable as such


def test_ties_go_to_the_first_listed_drone_however_many_are_heard():
    """Drones at two distances, 1 m and 2 m exactly, mixed in the list: the K chosen are the first
    three at 1 m in drone-id order, not an arbitrary three (numpy's default sort is not stable)."""
    axes = np.vstack([np.eye(3), -np.eye(3)])
    others = np.vstack([axes, axes, 2 * axes, 2 * axes])[np.random.default_rng(3).permutation(24)]
    near = np.flatnonzero(np.linalg.norm(others, axis=1) == 1.0)
    assert choose_neighbours(np.zeros(3), others, 3) == near[:3].tolist()


def test_with_a_range_only_the_drones_within_it_are_chosen_its_edge_included():
    own = np.array([0.0, 0.0, 1.0])
    others = np.array([[1.5, 0.0, 1.0], [0.5, 0.0, 1.0], [1.5000001, 0.0, 1.0], [0.0, 1.0, 1.0]])
    assert choose_neighbours(own, others, 3, comm_radius=1.5) == [1, 3, 0]
    assert choose_neighbours(own, others, 3, comm_radius=0.1) == []


def test_the_observation_carries_the_drones_own_time_state_and_the_obstacles():
    trees = np.array([[1.0, 2.0, 0.3]])
    obs, _ = build_observation(1.2, np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.0, 0.0]), [], trees, 0.5, False)
    assert obs.t == 1.2 and obs.pos.tolist() == [1.0, 2.0, 3.0] and obs.vel.tolist() == [0.1, 0.0, 0.0]
    assert obs.obstacles is trees and obs.neighbours == []


def positions_one_by_one(plan: Plan, t: float, steps: int) -> np.ndarray:
    """The reference: a plan's positions worked out stage by stage, as its docstring says."""
    out = []
    for k in range(steps + 1):
        s = (t - plan.t0) / plan.dt + k
        last = len(plan.states) - 1
        if s > last:
            out.append(plan.states[last, :3] + (s - last) * plan.dt * plan.states[last, 3:])
        else:
            i = min(max(int(np.floor(s)), 0), last)
            f = max(s - i, 0.0)
            out.append(plan.states[i, :3] + f * (plan.states[min(i + 1, last), :3] - plan.states[i, :3]))
    return np.array(out)


def test_neighbours_predicted_in_plain_python_match_each_plan_worked_out_in_numpy():
    """``predicted_rows`` (the local NMPC's parameters, in plain Python) gives each neighbour what
    its own plan gives (``Plan.positions_at``, numpy), bit for bit: between stages, past the end,
    before the start, another step and length, and at constant velocity without a plan."""
    from agent.controller import Neighbour, predicted_rows
    rng = np.random.default_rng(7)
    plans = [Plan(t0, dt, rng.normal(size=(length, 6))) for t0, dt, length in
             [(0.95, 0.1, 21), (1.0, 0.1, 21), (0.12, 0.1, 21), (1.3, 0.1, 21), (0.9, 0.2, 21), (0.97, 0.1, 8)]]
    neighbours = [Neighbour(f"cf{j}", 1.0, rng.normal(size=3), rng.normal(size=3), plan) for j, plan in enumerate(plans)]
    for nbr, plan in zip(neighbours, plans):
        got = np.array(predicted_rows(nbr, 1.0, 20, 0.1))
        assert got.shape == (21, 3)
        np.testing.assert_allclose(got, positions_one_by_one(plan, 1.0, 20), rtol=0, atol=1e-12)
        np.testing.assert_array_equal(got, plan.positions_at(1.0, 20))
    coasting = Neighbour("cfx", 0.9, np.array([1.0, 2.0, 1.0]), np.array([0.5, 0.0, 0.1]))
    np.testing.assert_allclose(predicted_rows(coasting, 1.0, 20, 0.1),
                               np.array([1.05, 2.0, 1.01]) + 0.1 * np.arange(21)[:, None] * [0.5, 0.0, 0.1])
    for t0, step in ((np.nan, 1e-300), (np.inf, 1e-300), (1e300, 1e-300), (0.5, 0.0), (0.5, -0.0)):  # a shift in
        odd = Neighbour("cfy", 1.0, np.zeros(3), np.zeros(3), Plan(t0, step, rng.normal(size=(21, 6))))  # time not finite
        with np.errstate(all="ignore"):  # (numpy's own path, which says so)
            np.testing.assert_array_equal(np.array(predicted_rows(odd, 1.0, 20, 0.1)), odd.plan.positions_at(1.0, 20))


def test_the_plain_python_distances_are_numpys_bit_for_bit_and_a_nan_goes_last():
    """The agent's neighbour choice and range check work out distances in plain Python; the relay
    (``swarm_common/nearby.py``) in numpy. They must agree to the bit, or a drone exactly at the
    range's edge is in range for one and not the other."""
    rng = np.random.default_rng(11)
    for scale in (1e-3, 1.0, 1.5, 1e3, 1e6):
        own, others = rng.normal(size=3) * scale, rng.normal(size=(2000, 3)) * scale
        assert distances(own.tolist(), others.tolist()) == np.linalg.norm(others - own, axis=1).tolist()
    others = np.array([[np.nan, 0.0, 1.0], [1.0, 0.0, 1.0], [0.5, 0.0, 1.0]])
    assert choose_neighbours(np.array([0.0, 0.0, 1.0]), others, 3) == [2, 1, 0]  # (as numpy's argsort orders it)
    assert choose_neighbours(np.array([0.0, 0.0, 1.0]), list(others), 2, comm_radius=0.7) == [2]
    assert choose_neighbours([0.0, 0.0, 1.0], [[1.0, 0.0, 1.0], [0.5, 0.0, 1.0]], 1) == [1]  # (lists too)
