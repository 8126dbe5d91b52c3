import numpy as np

from swarm_common.dynamics import (
    braking_acceleration, clip_norm, constant_velocity, double_integrator, rollout, step,
)


def test_double_integrator_matches_closed_form():
    dt = 0.1
    a, b = double_integrator(dt)
    x = np.array([1.0, -2.0, 0.5, 0.3, 0.0, -0.4])
    u = np.array([0.2, -1.0, 0.7])
    x_next = a @ x + b @ u
    pos, vel = step(x[:3], x[3:], u, dt)
    np.testing.assert_allclose(x_next[:3], x[:3] + dt * x[3:] + 0.5 * dt**2 * u)
    np.testing.assert_allclose(x_next[3:], x[3:] + dt * u)
    np.testing.assert_allclose(np.concatenate([pos, vel]), x_next)


def test_rollout_equals_repeated_matrix_product_and_exact_integral():
    dt, steps = 0.1, 25
    a, b = double_integrator(dt)
    u = np.array([0.3, 0.0, -0.2])
    states = rollout(np.zeros(3), np.array([0.5, 0, 0]), np.tile(u, (steps, 1)), dt)
    x = np.array([0, 0, 0, 0.5, 0, 0.0])
    for _ in range(steps):
        x = a @ x + b @ u
    np.testing.assert_allclose(states[-1], x)
    t = steps * dt  # constant acceleration: the exact continuous solution
    np.testing.assert_allclose(states[-1, :3], np.array([0.5, 0, 0]) * t + 0.5 * u * t**2)


def test_constant_velocity_and_braking():
    cv = constant_velocity(np.array([1.0, 2, 3]), np.array([0.5, 0, -0.1]), 4, 0.1)
    np.testing.assert_allclose(cv[-1, :3], [1.2, 2.0, 2.96])
    vel = np.array([[3.0, 0, 0], [0.05, 0, 0]])
    acc = braking_acceleration(vel, a_max=2.0, dt=0.1)
    np.testing.assert_allclose(acc[0], [-2.0, 0, 0])
    np.testing.assert_allclose(acc[1], [-0.5, 0, 0])
    assert np.all(np.linalg.norm(clip_norm(np.array([[3.0, 4, 0]]), 1.0), axis=1) <= 1 + 1e-12)


def test_a_period_in_slots_moves_the_plant_as_the_whole_period_does():
    """mission.phases: the simulator moves the plant slot by slot; with the command held, the slots
    add up to the period's step (the same double integrator), and limits still hold."""
    from simulator.physics import SwarmPhysics
    from swarm_common.scenario import load_scenario

    scenario = load_scenario("swarm-50").with_overrides(mission={"phases": 5})
    rng = np.random.default_rng(1)
    start = rng.uniform(0, 3, (4, 3))
    whole, slotted = SwarmPhysics(scenario, start), SwarmPhysics(scenario, start)
    for _ in range(20):
        acc = rng.uniform(-0.5, 0.5, (4, 3))
        whole.step(acc)
        for _ in range(5):
            slotted.substep(acc, scenario.mission.dt / 5)
    assert np.allclose(slotted.pos, whole.pos, atol=1e-12) and np.allclose(slotted.vel, whole.vel, atol=1e-12)
    slotted.substep(np.full((4, 3), [50.0, 0.0, np.nan]), 0.02)  # beyond a_max, and a NaN: limited, braked
    assert np.isfinite(slotted.pos).all() and (np.linalg.norm(slotted.acc, axis=1) <= scenario.limits.a_max + 1e-9).all()
