"""The crazyflow plant under the emulated firmware (simulator/emulator/plants.py): a Crazyflie
2.x model under the Mellinger controller, fed what the commander selected."""

from __future__ import annotations

import math

import numpy as np
import pytest

from simulator.emulator.config import DroneSpec
from simulator.emulator.crtp import Decoded
from simulator.emulator.firmware import ControlTarget, DroneModel
from simulator.crazyflow import yaw_of
from simulator.emulator.plants import PointMassPlant, full_state_command, make_plant
from swarm_common.schema import ConfigError


def test_the_full_state_command_holds_only_the_axes_the_firmware_holds():
    pos, vel = np.array([1.0, 2.0, 0.5]), np.array([0.1, -0.2, 0.05])
    held = full_state_command(ControlTarget(pos=np.array([1.5, 2.5, 0.8]), vel=np.array([0.3, 0.0, 0.0]),
                                            acc=np.array([0.1, 0.0, 0.0]), yaw=math.pi / 2), pos, vel, 0.0)
    np.testing.assert_allclose(held[0:9], [1.5, 2.5, 0.8, 0.3, 0, 0, 0.1, 0, 0])
    assert yaw_of(held[9:13]) == pytest.approx(math.pi / 2) and held[15] == 0.0
    by_velocity = full_state_command(ControlTarget(xy="vel", z="pos", vel=np.array([0.4, 0.0, 0.0]),
                                                   pos=np.array([0.0, 0.0, 1.0]), yawrate=0.3), pos, vel, 0.7)
    np.testing.assert_allclose(by_velocity[0:6], [1.0, 2.0, 1.0, 0.4, 0.0, 0.0])  # xy: no position error
    assert yaw_of(by_velocity[9:13]) == pytest.approx(0.7) and by_velocity[15] == pytest.approx(0.3)
    levelled = full_state_command(ControlTarget(xy="level", z="pos", pos=np.array([0.0, 0.0, 1.0])), pos, vel, 0.0)
    np.testing.assert_allclose(levelled[0:9], [1.0, 2.0, 1.0, 0.1, -0.2, 0.0, 0.0, 0.0, 0.0])
    assert np.linalg.norm(levelled[9:13]) == pytest.approx(1.0)  # an all-zero quaternion is NaN in crazyflow


def test_an_unknown_plant_or_drone_model_is_refused():
    with pytest.raises(ConfigError, match="--physics 'rocket': one of point-mass, crazyflow"):
        make_plant("rocket", [(0.0, 0.0)])
    with pytest.raises(ConfigError, match="crazyflow drone 'cf9'"):
        make_plant("crazyflow", [(0.0, 0.0)], "cf9")


def fly_one(plant_name: str) -> tuple[list[float], DroneModel, list[tuple[float, str]]]:
    """Take off to 0.5 m, stream full-state setpoints along x at 0.3 m/s for 5 s, hand back and
    land. Returns the tracking errors during the stream (after 0.5 s), the model and its phases."""
    events: list[tuple[float, str]] = []
    clock = {"t": 0.0}
    spec = DroneSpec("cf1", "cf1", "127.0.0.1", 19850, (0.5, 0.0))
    model = DroneModel(spec, lambda what, **details: events.append((round(clock["t"], 2), what)))
    plant = make_plant(plant_name, [spec.start])
    model.command(Decoded("hl_takeoff", {"group_mask": 0, "height": 0.5, "duration": 2.0, "use_current_yaw": True,
                                         "yaw": 0.0}), 0.0)
    errors = []
    for k in range(1, 1201):
        t = clock["t"] = k * 0.01
        if 3.0 <= t < 8.0:
            ref = np.array([0.5 + 0.3 * (t - 3.0), 0.0, 0.5])
            model.command(Decoded("full_state", {"pos": ref.tolist(), "vel": [0.3, 0.0, 0.0], "acc": [0.0, 0.0, 0.0],
                                                 "orientation": [0.0, 0.0, 0.0, 1.0]}), t)
            if t >= 3.5:
                errors.append(float(np.linalg.norm(model.pos - ref)))
        if k == 800:
            model.command(Decoded("notify_setpoint_stop", {"remain_valid_milliseconds": 100}), t)
            model.command(Decoded("hl_land", {"group_mask": 0, "height": 0.0, "duration": 2.0,
                                              "use_current_yaw": True, "yaw": 0.0}), t)
        plant.advance([model], t, 0.01)
    return errors, model, events


@pytest.mark.slow  # builds and compiles a JAX simulation (about 15 s here)
def test_a_crazyflow_drone_takes_off_tracks_a_full_state_stream_and_lands_with_motors_off():
    errors, model, events = fly_one("crazyflow")
    whats = [what for _, what in events]
    assert whats == ["takeoff", "high-level", "motors-on", "takeoff-done", "low-level", "released", "landing",
                     "high-level", "landing-done", "motors-off"]
    # A real Crazyflie lags its setpoint: a few centimetres here, never the point mass's ~0.
    assert 0.01 < float(np.median(errors)) < 0.05 and max(errors) < 0.10
    assert model.pos[2] == 0.0 and not model.motors and abs(model.pos[0] - 2.0) < 0.1  # down where it was
    point_errors, _, _ = fly_one("point-mass")
    assert float(np.median(point_errors)) < 0.005  # the light default tracks almost exactly


def test_point_mass_plant_is_the_firmware_model_stepped():
    spec = DroneSpec("cf1", "cf1", "127.0.0.1", 19850, (0.0, 0.0))
    a, b = DroneModel(spec, lambda *_, **__: None), DroneModel(spec, lambda *_, **__: None)
    for model in (a, b):
        model.command(Decoded("hl_takeoff", {"group_mask": 0, "height": 0.5, "duration": 1.0, "use_current_yaw": True,
                                             "yaw": 0.0}), 0.0)
    for k in range(1, 101):
        a.step(k * 0.01, 0.01)
        PointMassPlant().advance([b], k * 0.01, 0.01)
    np.testing.assert_array_equal(a.pos, b.pos)
    assert a.pos[2] == pytest.approx(0.5, abs=0.02)


@pytest.mark.slow  # a closed-loop flight on the crazyflow plant
def test_the_swarm_flies_a_forest_on_crazyflies_fed_the_radio_bridges_setpoints(tmp_path):
    """The simulator's crazyflow plant (``realism.plant``): the agents' accelerations reach each
    Crazyflie as the radio bridge's full-state setpoints. It crosses, with no collision, at the
    altitude it started (a reference re-anchored at the drone every step let it sink to the ground)."""
    from orchestrator.inprocess import run_inprocess
    from swarm_common.runrecord import load_run
    from test_distributed import SHORT
    from swarm_common.scenario import scenario_from_toml

    scenario = scenario_from_toml(SHORT).with_overrides(realism={"plant": "crazyflow"})
    out = run_inprocess(scenario, "nmpc", seed=1, runs_root=tmp_path)
    rec = load_run(out.run_dir)
    assert rec.scenario.realism.plant == "crazyflow"
    assert out.summary.completed and out.summary.agent_collisions == 0 and out.summary.obstacle_collisions == 0
    z = rec.trajectory.pos[:, :, 2]
    assert np.abs(z - z[0]).max() < 0.3  # no sinking
    assert 0.0 < out.summary.tracking_median < 0.02  # a real drone's, not the model's exact 0
