"""crazyflies.toml validation and the acceleration-to-setpoint integration of the radio bridge."""

import numpy as np
import pytest

from swarm_common.fleet import Flight, emulator_crazyflies, load_crazyflies
from swarm_common.setpoints import SetpointIntegrator
from swarm_common.schema import ConfigError

GOOD = """
[flight]
takeoff_height = 1.0
[[drone]]
id = "cf1"
uri = "radio://0/80/2M/E7E7E7E701"
[[drone]]
id = "cf2"
uri = "udp://127.0.0.1:19851"
body = "body2"
"""


def write(tmp_path, text):
    path = tmp_path / "crazyflies.toml"
    path.write_text(text)
    return path


def test_shipped_files_and_a_good_file_load(tmp_path):
    for name in ("config/crazyflies.toml", "config/crazyflies-emulator.toml"):
        assert load_crazyflies(name).ids
    cfg = load_crazyflies(write(tmp_path, GOOD))
    assert cfg.ids == ["cf1", "cf2"]
    assert cfg.by_id("cf1").rigid_body == "cf1" and cfg.by_id("cf2").rigid_body == "body2"
    assert cfg.by_id("cf2").udp_port == 19851 and cfg.by_id("cf1").udp_port is None
    assert [d.udp_port for d in emulator_crazyflies(3).drone] == [19850, 19851, 19852]
    fenced = Flight(geofence=(0.0, 5.0, 0.0, 4.0))
    assert not fenced.outside_geofence((2.0, 2.0, 1.0)) and fenced.outside_geofence((5.1, 2.0, 1.0))
    for outside in ((-0.1, 2.0, 1.0), (5.1, 2.0, 1.0), (2.0, -0.1, 1.0), (2.0, 4.1, 1.0), (2.0, 2.0, 3.01)):
        assert fenced.outside_geofence(outside), outside  # every side, and above z_max (2.5) + 0.5 m
    for inside in ((0.0, 0.0, 1.0), (5.0, 4.0, 1.0), (2.0, 2.0, 2.99), (2.0, 2.0, 0.0)):
        assert not fenced.outside_geofence(inside), inside
    assert not Flight().outside_geofence((1e3, -1e3, 1.0))


@pytest.mark.parametrize("change, message", [
    (('uri = "udp://127.0.0.1:19851"', 'uri = "radio://0/80/3M"'), "not a cflib URI"),
    (('uri = "radio://0/80/2M/E7E7E7E701"', 'uri = "radio://0/300/2M/E7E7E7E701"'),
     "radio channel 300 out of range, allowed 0 to 125"),
    (('uri = "udp://127.0.0.1:19851"', 'uri = "udp://127.0.0.1:99999"'), "port 99999 out of range"),
    (('id = "cf2"', 'id = "cf1"'), "duplicate"),
    (("takeoff_height = 1.0", "takeoff_height = 9.0"), "out of range"),
    (("takeoff_height = 1.0", "takeoff_height = 1.0\nz_max = 0.5"), "takeoff_height"),
    (("takeoff_height = 1.0", "take_off_height = 1.0"), "unknown key"),
    (('body = "body2"', 'body = "cf1"'), "duplicate"),
    (("takeoff_height = 1.0", "takeoff_height = 1.0\ngeofence = [0.0, 5.0, 4.0, 1.0]"), "geofence"),
    (("takeoff_height = 1.0", "takeoff_height = 1.0\ngeofence = [0.0, 5.0]"), "geofence"),
])
def test_bad_files_are_refused_with_the_field_named(tmp_path, change, message):
    with pytest.raises(ConfigError, match=message):
        load_crazyflies(write(tmp_path, GOOD.replace(*change)))


def test_missing_or_empty_files_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="no such"):
        load_crazyflies(tmp_path / "none.toml")
    with pytest.raises(ConfigError, match="no \\[\\[drone\\]\\]"):
        load_crazyflies(write(tmp_path, "[flight]\n"))
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_crazyflies(write(tmp_path, "[[drone]\n"))


def test_integration_matches_the_double_integrator_and_respects_the_limits():
    flight = Flight(v_max=1.0, a_max=2.0, z_min=0.2, z_max=2.0)
    integ = SetpointIntegrator(flight)
    integ.anchor(np.array([0.0, 0.0, 1.0]), np.array([0.2, 0.0, 0.0]))
    integ.command(np.array([1.0, 0.0, 0.0]))
    ref = None
    for _ in range(5):
        ref = integ.step(0.02)
    t = 0.1
    np.testing.assert_allclose(ref.pos, [0.2 * t + 0.5 * t * t, 0, 1.0], atol=1e-12)
    np.testing.assert_allclose(ref.vel, [0.2 + t, 0, 0], atol=1e-12)
    integ.command(np.array([50.0, 0.0, 0.0]))  # far over a_max: cut to a_max
    for _ in range(200):
        ref = integ.step(0.02)
        assert np.linalg.norm(ref.acc) <= flight.a_max + 1e-9
        assert np.linalg.norm(ref.vel) <= flight.v_max + 1e-9
    np.testing.assert_allclose(np.linalg.norm(ref.vel), flight.v_max)
    integ.command(np.array([0.0, 0.0, -2.0]))  # dive: the reference stops at z_min
    for _ in range(300):
        ref = integ.step(0.02)
    assert ref.pos[2] == flight.z_min and ref.vel[2] == 0.0


def test_braking_brings_the_reference_to_rest_within_a_max():
    flight = Flight(v_max=1.0, a_max=2.0)
    integ = SetpointIntegrator(flight)
    integ.anchor(np.array([0.0, 0.0, 1.0]), np.array([0.8, 0.6, 0.0]))
    for k in range(100):
        if integ.brake(0.02):
            break
        ref = integ.step(0.02)
        assert np.linalg.norm(ref.acc) <= flight.a_max + 1e-9
    assert k < 60  # 1 m/s at 2 m/s^2: 0.5 s = 25 steps, plus the last approach
    integ.hold()
    before = integ.step(0.02).pos
    np.testing.assert_allclose(integ.step(0.02).pos, before)


def flight(**fields):
    from swarm_common.schema import build
    return build(Flight, fields, "flight")


def drone(uri="udp://127.0.0.1:19850", **fields):
    from swarm_common.fleet import Drone
    from swarm_common.schema import build
    return build(Drone, {"id": "cf1", "uri": uri, **fields}, "drone[0]")


def test_every_flight_bound_is_where_it_says():
    """Each limit as written: the value at the bound passes, one step past it is refused with the text."""
    assert flight(geofence=[1.0, 2.0, 0.0, 1.0]).geofence == (1.0, 2.0, 0.0, 1.0)  # x and y ranges independent
    for fence in ([1.0, 1.0, 0.0, 1.0], [0.0, 1.0, 2.0, 2.0]):
        with pytest.raises(ConfigError, match=r"geofence = .*: expected \[x_min, x_max, y_min, y_max\] with min < max"):
            flight(geofence=fence)
    assert flight(setpoint_rate=50.0, extpos_rate=50.0).setpoint_rate == 50.0
    with pytest.raises(ConfigError, match=r"flight.setpoint_rate = 51.0: at most extpos_rate = 50.0 \(the bridge's "
                                          r"loop runs at extpos_rate\)"):
        flight(setpoint_rate=51.0, extpos_rate=50.0)
    with pytest.raises(ConfigError, match=r"flight.z_max = 1.0: must be above z_min = 1.0"):
        flight(z_min=1.0, z_max=1.0, takeoff_height=1.0)
    assert flight(z_min=0.5, takeoff_height=0.5).takeoff_height == 0.5
    assert flight(z_max=1.5, takeoff_height=1.5).takeoff_height == 1.5
    fenced = Flight(geofence=(0.0, 5.0, 0.0, 4.0))
    from swarm_common.fleet import GEOFENCE_CEILING
    assert not fenced.outside_geofence((2.0, 2.0, fenced.z_max + GEOFENCE_CEILING))  # at the ceiling: inside
    assert fenced.outside_geofence((2.0, 2.0, fenced.z_max + GEOFENCE_CEILING + 1e-9))


@pytest.mark.parametrize("uri", ["radio://0/0/2M/E7E7E7E701", "radio://0/125/2M/E7E7E7E701", "udp://127.0.0.1:1",
                                 "udp://127.0.0.1:65535", "tcp://10.0.0.2:65535"])
def test_uris_at_their_bounds_are_accepted(uri):
    assert drone(uri).uri == uri


@pytest.mark.parametrize("uri, message", [
    ("radio://0/126/2M/E7E7E7E701", r"radio channel 126 out of range, allowed 0 to 125"),
    ("udp://127.0.0.1:0", r"port 0 out of range, allowed 1 to 65535"),
    ("udp://127.0.0.1:65536", r"port 65536 out of range, allowed 1 to 65535"),
    ("tcp://10.0.0.2:70000", r"port 70000 out of range, allowed 1 to 65535"),
    ("serial://x", r"drone\[0\].uri = 'serial://x': not a cflib URI \(radio://0/80/2M/E7E7E7E701, "
                   r"udp://127.0.0.1:19850, usb://0\)"),
])
def test_uris_past_their_bounds_are_refused_with_the_reason(uri, message):
    with pytest.raises(ConfigError, match=message):
        drone(uri)


def test_drone_ids_and_the_fleet_file_say_what_is_wrong():
    from swarm_common.fleet import Crazyflies
    from swarm_common.schema import build
    with pytest.raises(ConfigError, match=r"drone\[0\].id = 'all': ASCII letters, digits, - and _ only, starting "
                                          r"with a letter, and not \"all\" \(the command target of every drone\)"):
        drone(id="all")
    with pytest.raises(ConfigError, match=r"^\[top\]: no \[\[drone\]\] tables; list at least one Crazyflie$"):
        build(Crazyflies, {"flight": {}, "drone": []})
    twice = [{"id": i, "uri": f"udp://127.0.0.1:{19850 + k}"} for k, i in enumerate(["a1", "b1", "a1", "b1"])]
    with pytest.raises(ConfigError, match=r"^drone.id: duplicate value\(s\) a1, b1$"):
        build(Crazyflies, {"drone": twice})
    fleet = emulator_crazyflies(2)
    with pytest.raises(ConfigError, match=r"^no drone 'cf9' in this file; it lists cf1, cf2$"):
        fleet.by_id("cf9")


def test_the_emulator_fleet_is_cf1_to_cfn_on_consecutive_ports():
    fleet = emulator_crazyflies(3, host="127.0.0.2", base_port=20000)
    assert fleet.ids == ["cf1", "cf2", "cf3"]
    assert [d.rigid_body for d in fleet.drone] == ["cf1", "cf2", "cf3"] and [d.body for d in fleet.drone] == fleet.ids
    assert [d.uri for d in fleet.drone] == [f"udp://127.0.0.2:{20000 + i}" for i in range(3)]
    assert fleet.flight == Flight()
    assert emulator_crazyflies(1).drone[0].uri == "udp://127.0.0.1:19850"  # the emulator's defaults
    mine = Flight(v_max=0.5)
    assert emulator_crazyflies(1, mine).flight is mine
