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
