"""The Crazyflie emulator, driven by the real cflib over udp:// (one emulator process per module).

Each test flies its own drone so the tests stay independent: cf1 link/params/log/decoding,
cf2 take-off + low-level flight + commander watchdog, cf3 hidden mocap, cf4 emergency stop,
cf5 an old firmware (protocol 7: legacy packets, localization emergency stop and its watchdog),
cf6 the radio bridge's path (take-off, full-state stream, notify_setpoint_stop, land).
"""

from __future__ import annotations

import random
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest
import zenoh

import cflib.crtp
from cflib.crazyflie import Crazyflie
from cflib.crazyflie.log import LogConfig
from cflib.crazyflie.syncCrazyflie import SyncCrazyflie
from cflib.utils.encoding import compress_quaternion, decompress_quaternion

from orchestrator.distributed import REPO, _child_env, free_port
from simulator.emulator.record import load_record
from swarm_common.bus import BusConfig, free_udp_ports, on_zenoh_thread, open_session, watch_liveliness
from swarm_common.wire import Keys, Pose, decode

pytestmark = pytest.mark.slow  # processes or closed-loop flights: `make test-fast` skips them

DRONES = ("cf1", "cf2", "cf3", "cf4", "cf5", "cf6")
STARTS = {d: (1.0 * i, -0.5) for i, d in enumerate(DRONES)}
HIDE_AFTER = 1.0  # s, cf3's mocap disappears this long after its take-off
MOCAP_RATE = 50.0
LEGACY_PROTOCOL = 7  # cf5: firmware before the supervisor port and the new commander types


def f32(value: float) -> float:
    """What a float becomes after cflib packs it as '<f'."""
    return float(np.float32(value))


def mm(value: float) -> float:
    """What a value becomes after cflib packs it as int16 millimetres (truncation)."""
    return int(value * 1000) / 1000.0


def write_crazyflies(path: Path, ports: dict[str, int]) -> Path:
    lines = ["[flight]", ""]
    for drone, port in ports.items():
        lines += ["[[drone]]", f'id = "{drone}"', f'uri = "udp://127.0.0.1:{port}"', f'body = "{drone}"', ""]
    path.write_text("\n".join(lines))
    return path


def wait_until(predicate: Callable[[], Any], timeout: float, what: str, alive: Callable[[], None] = lambda: None):
    """Poll a condition until it holds (returns its value) or the deadline passes (fails the test)."""
    deadline = time.monotonic() + timeout
    while True:
        alive()
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.02)


@dataclass
class PoseLog:
    """Every Pose seen on the bus, per rigid body."""

    cond: threading.Condition = field(default_factory=threading.Condition)
    poses: dict[str, list[Pose]] = field(default_factory=dict)

    def on_sample(self, sample: zenoh.Sample) -> None:
        msg = decode(sample.payload.to_bytes(), Pose)
        with self.cond:
            self.poses.setdefault(msg.name, []).append(msg)
            self.cond.notify_all()

    def wait(self, predicate: Callable[[dict[str, list[Pose]]], Any], timeout: float, what: str):
        with self.cond:
            value = self.cond.wait_for(lambda: predicate(self.poses), timeout)
        if not value:
            pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")
        return value

    def of(self, body: str) -> list[Pose]:
        with self.cond:
            return list(self.poses.get(body, []))


@dataclass
class Running:
    proc: subprocess.Popen
    uris: dict[str, str]
    ports: dict[str, int]
    record: Path
    poses: PoseLog
    keys: Keys

    def check_alive(self) -> None:
        if self.proc.poll() is not None:
            pytest.fail(f"emulator exited with code {self.proc.returncode}")

    def entries(self) -> list[dict]:
        return load_record(self.record)

    def wait_record(self, predicate: Callable[[list[dict]], Any], what: str, timeout: float = 10.0):
        return wait_until(lambda: predicate(self.entries()), timeout, what, self.check_alive)


def phases(entries: list[dict], drone: str, what: str | None = None) -> list[dict]:
    return [e for e in entries if e["event"] == "phase" and e["drone"] == drone and (what is None or e["what"] == what)]


def packets(entries: list[dict], drone: str, kind: str) -> list[dict]:
    return [e for e in entries if e["event"] == "packet" and e["drone"] == drone and e["kind"] == kind]


def states(entries: list[dict], drone: str) -> list[dict]:
    return [e for e in entries if e["event"] == "state" and e["drone"] == drone]


def stop_process(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def wait_tokens(session: zenoh.Session, keys: Keys, drones: set[str], proc: subprocess.Popen, timeout: float):
    """Block until every drone's liveliness token is up (the emulator's ready signal)."""
    alive: set[str] = set()
    cond = threading.Condition()

    def on_alive(sample: zenoh.Sample) -> None:
        with cond:
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            (alive.add if sample.kind == zenoh.SampleKind.PUT else alive.discard)(name)
            cond.notify_all()

    sub = watch_liveliness(session, keys.alive("emulator"), on_alive, history=True)
    deadline = time.monotonic() + timeout
    with cond:
        while not drones <= alive:
            if proc.poll() is not None:
                pytest.fail(f"emulator exited during start-up (code {proc.returncode})")
            if time.monotonic() > deadline:
                pytest.fail(f"emulator tokens not up after {timeout:.0f} s: missing {sorted(drones - alive)}")
            cond.wait(0.2)
    return sub, alive, cond


@pytest.fixture(scope="module")
def bus():
    """The loopback hub every process connects to (the test owns it, as the orchestrator would)."""
    port = free_port()
    session = open_session(BusConfig(hub_port=port, is_hub=True))
    try:
        yield session, port
    finally:
        session.close()


@pytest.fixture(scope="module")
def emulator(bus, tmp_path_factory):
    session, hub_port = bus
    cflib.crtp.init_drivers()
    tmp = tmp_path_factory.mktemp("emulator")
    ports = dict(zip(DRONES, free_udp_ports(len(DRONES))))
    toml = write_crazyflies(tmp / "crazyflies.toml", ports)
    keys = Keys(f"emu{uuid.uuid4().hex[:6]}")
    poses = PoseLog()
    pose_sub = session.declare_subscriber(keys.mocap("*"), on_zenoh_thread(poses.on_sample))
    record = tmp / "record.jsonl"
    args = [sys.executable, "-m", "orchestrator.cli", "emulator", "--crazyflies", str(toml),
            "--swarm-id", keys.root.split("/", 1)[1], "--hub-port", str(hub_port), "--record", str(record),
            "--hide-mocap", f"cf3@{HIDE_AFTER}", "--mocap-rate", str(MOCAP_RATE),
            "--protocol-version", f"cf5={LEGACY_PROTOCOL}"]
    for d in DRONES:
        args += ["--start", f"{STARTS[d][0]},{STARTS[d][1]}"]
    log_file = open(tmp / "emulator.log", "w")
    proc = subprocess.Popen(args, env=_child_env(), cwd=str(REPO), stdout=log_file, stderr=subprocess.STDOUT)
    try:
        token_sub, _, _ = wait_tokens(session, keys, set(DRONES), proc, timeout=45.0)
        yield Running(proc, {d: f"udp://127.0.0.1:{p}" for d, p in ports.items()}, ports, record, poses, keys)
        token_sub.undeclare()
    finally:
        stop_process(proc)
        pose_sub.undeclare()
        log_file.close()


@contextmanager
def connected(uri: str, timeout: float = 15.0):
    """A real cflib connection: open_link (in a thread, with a deadline) and all parameter values."""
    cf = Crazyflie(rw_cache=None)
    params_done = threading.Event()
    cf.fully_connected.add_callback(lambda _uri: params_done.set())
    scf = SyncCrazyflie(uri, cf=cf)
    errors: list[BaseException] = []

    def open_link() -> None:
        try:
            scf.open_link()
        except Exception as exc:
            errors.append(exc)

    opener = threading.Thread(target=open_link, daemon=True)
    opener.start()
    opener.join(timeout)
    if opener.is_alive():
        pytest.fail(f"cflib open_link to {uri} did not complete within {timeout:.0f} s")
    if errors:
        raise errors[0]
    try:
        if not params_done.wait(timeout):
            pytest.fail(f"cflib never received all parameter values from {uri}")
        yield cf
    finally:
        scf.close_link()


def stream(send: Callable[[], None], until: Callable[[], bool], what: str, rate: float = 20.0,
           timeout: float = 10.0) -> None:
    """Send at a fixed rate (as the radio bridge does) until a condition holds."""
    deadline = time.monotonic() + timeout
    next_send = time.monotonic()
    while not until():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout:.0f} s streaming until {what}")
        send()
        next_send += 1.0 / rate
        time.sleep(max(0.0, next_send - time.monotonic()))


def latest_z(poses: PoseLog, body: str) -> float:
    seen = poses.of(body)
    return float(seen[-1].pos[2]) if seen else -1.0


# --- link, parameters, log ----------------------------------------------------------------------

def test_open_link_completes_and_params_read_and_write(emulator):
    with connected(emulator.uris["cf1"]) as cf:
        assert cf.platform.get_protocol_version() == 12
        assert cf.param.get_value("stabilizer.estimator") == "1"
        assert cf.param.get_value("commander.enHighLevel") == "1"
        assert cf.mem.nbr_of_mems == 0
        assert cf.log.toc.get_element_by_complete_name("stateEstimate.z") is not None
        cf.param.set_value("stabilizer.estimator", 2)
        cf.param.set_value("locSrv.extPosStdDev", 0.005)
        wait_until(lambda: cf.param.get_value("stabilizer.estimator") == "2", 5.0, "the estimator write's ack")
        wait_until(lambda: abs(float(cf.param.get_value("locSrv.extPosStdDev")) - 0.005) < 1e-9, 5.0,
                   "the float write's ack")
        pings = threading.Event()
        cf.link_statistics.latency_updated.add_callback(lambda latency: pings.set())
        assert pings.wait(5.0), "cflib's latency pings were not echoed"
        # cflib waits 0.2 s for the bitfield; a busy machine may need another try.
        bits = wait_until(lambda: cf.supervisor.read_bitfield(), 5.0, "the supervisor bitfield")
        assert cf.supervisor.decode_bitfield(bits) == ["Can be armed", "Is armed", "Is auto armed", "Can fly"]
    writes = {(e["name"], e["value"]) for e in emulator.entries() if e["event"] == "param" and e["drone"] == "cf1"}
    assert ("stabilizer.estimator", 2) in writes and ("locSrv.extPosStdDev", f32(0.005)) in writes
    with connected(emulator.uris["cf1"]) as cf:  # the emulator kept the values
        assert cf.param.get_value("stabilizer.estimator") == "2"


def test_log_block_streams_the_true_state(emulator):
    with connected(emulator.uris["cf1"]) as cf:
        config = LogConfig(name="state", period_in_ms=50)
        for name in ("stateEstimate.x", "stateEstimate.y", "stateEstimate.z", "pm.vbat", "supervisor.info"):
            config.add_variable(name)
        samples: list[dict] = []
        config.data_received_cb.add_callback(lambda ts, data, conf: samples.append(data))
        cf.log.add_config(config)
        config.start()
        wait_until(lambda: len(samples) >= 3, 5.0, "three log packets")
        config.stop()
    x, y = STARTS["cf1"]
    assert samples[-1]["stateEstimate.x"] == pytest.approx(x, abs=1e-3)
    assert samples[-1]["stateEstimate.y"] == pytest.approx(y, abs=1e-3)
    assert samples[-1]["stateEstimate.z"] == 0.0 and 3.0 < samples[-1]["pm.vbat"] < 4.3
    assert samples[-1]["supervisor.info"] & 0b1000  # can fly


# --- decoding against cflib's own packing ---------------------------------------------------------

def test_commands_decode_to_exactly_the_values_cflib_sent(emulator):
    quat = [0.0, 0.0, 0.3826834, 0.9238795]  # yaw 45 deg
    full = dict(pos=[0.123, -0.456, 1.789], vel=[0.1, -0.25, 0.3], acc=[0.5, -0.75, 0.125], orientation=quat,
                rollrate=1.5, pitchrate=-2.5, yawrate=10.25)
    n0 = len(emulator.entries())
    with connected(emulator.uris["cf1"]) as cf:
        cf.extpos.send_extpos(1.25, -0.3, 0.7)
        cf.commander.send_full_state_setpoint(**full)
        cf.commander.send_position_setpoint(0.5, -0.25, 1.2, 30.0)
        cf.commander.send_hover_setpoint(0.2, -0.1, 5.0, 0.8)
        cf.commander.send_velocity_world_setpoint(0.3, -0.2, 0.1, 15.0)
        cf.commander.send_zdistance_setpoint(2.0, -3.0, 4.0, 0.6)
        cf.commander.send_notify_setpoint_stop(250)
        cf.commander.send_stop_setpoint()
        cf.commander.send_setpoint(1.5, -2.5, 3.5, 12345)
        hl = cf.high_level_commander
        hl.takeoff(0.8, 1.5)
        hl.go_to(0.5, 0.25, 1.0, 0.3, 2.0, relative=False, linear=True)
        hl.land(0.05, 1.25)
        hl.stop()
        kinds = ("extpos", "full_state", "position", "hover", "velocity_world", "zdistance", "notify_setpoint_stop",
                 "stop_setpoint", "rpyt", "hl_takeoff", "hl_go_to", "hl_land", "hl_stop")
        got = emulator.wait_record(
            lambda es: (lambda new: new if all(packets(new, "cf1", k) for k in kinds) else None)(es[n0:]),
            "every command in the record")
    first = {k: packets(got, "cf1", k)[0]["values"] for k in kinds}
    assert first["extpos"] == {"x": 1.25, "y": f32(-0.3), "z": f32(0.7)}
    fs = first["full_state"]
    assert fs["pos"] == [mm(v) for v in full["pos"]] and fs["vel"] == [mm(v) for v in full["vel"]]
    assert fs["acc"] == [mm(v) for v in full["acc"]]
    assert [fs["rollrate"], fs["pitchrate"], fs["yawrate"]] == [mm(1.5), mm(-2.5), mm(10.25)]
    assert fs["quat_packed"] == compress_quaternion(quat)
    np.testing.assert_allclose(fs["orientation"], decompress_quaternion(compress_quaternion(quat)), atol=1e-9)
    assert first["position"] == {"x": 0.5, "y": -0.25, "z": f32(1.2), "yaw": 30.0}
    assert first["hover"] == {"vx": f32(0.2), "vy": f32(-0.1), "yawrate": 5.0, "zdistance": f32(0.8)}
    assert first["velocity_world"] == {"vx": f32(0.3), "vy": f32(-0.2), "vz": f32(0.1), "yawrate": 15.0}
    assert first["zdistance"] == {"roll": 2.0, "pitch": -3.0, "yawrate": 4.0, "zdistance": f32(0.6)}
    assert first["notify_setpoint_stop"] == {"remain_valid_milliseconds": 250}
    assert first["stop_setpoint"] == {}
    assert first["rpyt"] == {"roll": 1.5, "pitch": -2.5, "yawrate": 3.5, "thrust": 12345}
    assert first["hl_takeoff"] == {"group_mask": 0, "height": f32(0.8), "yaw": 0.0, "use_current_yaw": False,
                                   "duration": 1.5}
    assert first["hl_go_to"] == {"group_mask": 0, "relative": False, "linear": True, "x": 0.5, "y": 0.25,
                                 "z": 1.0, "yaw": f32(0.3), "duration": 2.0}
    assert first["hl_land"] == {"group_mask": 0, "height": f32(0.05), "yaw": 0.0, "use_current_yaw": False,
                                "duration": 1.25}
    assert first["hl_stop"] == {"group_mask": 0}
    extpos = packets(got, "cf1", "extpos")[0]
    assert extpos["true_pos"] == pytest.approx([*STARTS["cf1"], 0.0], abs=1e-3)


# --- flight ---------------------------------------------------------------------------------------

def test_takeoff_then_low_level_flight_then_watchdog_levels_and_cuts(emulator):
    x0, y0 = STARTS["cf2"]
    with connected(emulator.uris["cf2"]) as cf:
        cf.high_level_commander.takeoff(1.0, 1.0)
        emulator.poses.wait(lambda p: p.get("cf2") and p["cf2"][-1].pos[2] >= 0.95, 10.0, "cf2 at 1 m on the bus")
        goal = [x0 + 0.6, y0, 1.0]
        stream(lambda: cf.commander.send_full_state_setpoint(goal, [0, 0, 0], [0, 0, 0], [0, 0, 0, 1], 0, 0, 0),
               lambda: emulator.poses.of("cf2")[-1].pos[0] >= x0 + 0.5, "cf2 moved 0.5 m along x")
        # Setpoints stop here: the commander watchdog levels out, then cuts the motors.
        got = emulator.wait_record(lambda es: es if phases(es, "cf2", "crashed") and any(
            s["pos"][2] == 0.0 for s in states(es[-20:], "cf2")) else None, "cf2 cut and on the ground")
        whats = [e["what"] for e in phases(got, "cf2")]
        assert whats.index("takeoff") < whats.index("low-level") < whats.index("watchdog-level") \
            < whats.index("watchdog-cut") < whats.index("crashed")
        level = [s for s in states(got, "cf2") if s["mode"] == "watchdog-level"]
        assert level and all(abs(s["pos"][2] - 1.0) < 0.1 for s in level)  # levelled out, height held
        assert states(got, "cf2")[-1]["motors"] is False
        n0 = len(got)
        cf.high_level_commander.takeoff(1.0, 1.0)  # refused until the crash is cleared
        cf.supervisor.send_crash_recovery_request()
        got = emulator.wait_record(lambda es: es if phases(es[n0:], "cf2", "recovered") else None, "recovery")
        assert packets(got[n0:], "cf2", "hl_takeoff")[0]["ignored"].startswith("crashed")


def test_notify_setpoint_stop_hands_back_to_high_level_landing(emulator):
    x0, y0 = STARTS["cf6"]
    with connected(emulator.uris["cf6"]) as cf:
        for name, value in (("stabilizer.estimator", 2), ("commander.enHighLevel", 1), ("kalman.resetEstimation", 1),
                            ("locSrv.extPosStdDev", 0.001)):
            cf.param.set_value(name, value)
        cf.high_level_commander.takeoff(0.8, 1.0)
        emulator.poses.wait(lambda p: p.get("cf6") and p["cf6"][-1].pos[2] >= 0.75, 10.0, "cf6 at 0.8 m")

        def send() -> None:
            here = emulator.poses.of("cf6")[-1].pos
            cf.extpos.send_extpos(*here)
            cf.commander.send_full_state_setpoint([x0 + 0.4, y0, 0.8], [0.2, 0, 0], [0, 0, 0], [0, 0, 0, 1], 0, 0, 0)

        stream(send, lambda: emulator.poses.of("cf6")[-1].pos[0] >= x0 + 0.3, "cf6 moved 0.3 m")
        cf.commander.send_notify_setpoint_stop()
        cf.high_level_commander.land(0.0, 1.0)
        got = emulator.wait_record(lambda es: es if phases(es, "cf6", "landing-done") and any(
            s["pos"][2] == 0.0 and not s["motors"] for s in states(es[-20:], "cf6")) else None, "cf6 landed")
    mine = phases(got, "cf6")
    whats = [e["what"] for e in mine]
    assert "estimator-reset" in whats and not {"crashed", "watchdog-level", "watchdog-cut"} & set(whats)
    assert whats.index("low-level") < whats.index("landing") < whats.index("landing-done")
    assert whats[whats.index("landing-done"):].count("motors-off") == 1
    assert states(got, "cf6")[-1]["pos"][0] >= x0 + 0.3  # landed where it was, not back at the take-off spot


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_emergency_stop_cuts_the_motors_at_once_and_latches(emulator):
    with connected(emulator.uris["cf4"]) as cf:
        cf.high_level_commander.takeoff(1.0, 1.0)
        emulator.poses.wait(lambda p: p.get("cf4") and p["cf4"][-1].pos[2] >= 0.5, 10.0, "cf4 above 0.5 m")
        n0 = len(emulator.entries())
        cf.loc.send_emergency_stop()  # protocol 12: cflib sends it on the supervisor port
        got = emulator.wait_record(lambda es: es if phases(es[n0:], "cf4", "emergency-stop") else None,
                                   "the emergency stop")
        cf.high_level_commander.takeoff(1.0, 1.0)
        got = emulator.wait_record(lambda es: es if packets(es[n0:], "cf4", "hl_takeoff") and any(
            s["pos"][2] == 0.0 for s in states(es[-20:], "cf4")) else None, "cf4 down, take-off refused")
    new = got[n0:]
    assert packets(new, "cf4", "emergency_stop")[0]["values"] == {"via": "supervisor"}
    cf4 = [e for e in new if e.get("drone") == "cf4" and e["event"] in ("phase", "state")]
    first = next(i for i, e in enumerate(cf4) if e.get("what") == "emergency-stop")
    assert cf4[first + 1]["event"] == "phase" and cf4[first + 1]["what"] == "motors-off"
    assert all(s["motors"] is False and s["locked"] for s in cf4[first:] if s["event"] == "state")
    assert packets(new, "cf4", "hl_takeoff")[0]["ignored"] == "locked by emergency stop"


@pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::UserWarning")
def test_old_firmware_legacy_packets_and_emergency_stop_watchdog(emulator):
    n0 = len(emulator.entries())
    with connected(emulator.uris["cf5"]) as cf:
        assert cf.platform.get_protocol_version() == LEGACY_PROTOCOL
        cf.commander.send_velocity_world_setpoint(0.1, 0.2, -0.3, 12.0)
        cf.commander.send_hover_setpoint(0.25, 0.5, -8.0, 0.4)
        cf.commander.send_zdistance_setpoint(1.0, 2.0, 3.0, 0.5)
        cf.commander.send_notify_setpoint_stop()
        cf.high_level_commander.takeoff(0.6, 1.0)
        emulator.poses.wait(lambda p: p.get("cf5") and p["cf5"][-1].pos[2] >= 0.55, 10.0, "cf5 at 0.6 m")
        cf.high_level_commander.go_to(0.25, 0.0, 0.0, 0.0, 1.0, relative=True)  # protocol < 8: the old go_to
        cf.loc.send_emergency_stop_watchdog()  # arms the watchdog; no keepalive follows
        got = emulator.wait_record(lambda es: es if phases(es[n0:], "cf5", "emergency-stop") else None,
                                   "the emergency-stop watchdog to expire")
        cf.loc.send_emergency_stop()
        cf.supervisor.send_crash_recovery_request()  # old firmware: cflib falls back to the platform port
        got = emulator.wait_record(lambda es: es if packets(es[n0:], "cf5", "crash_recovery") else None,
                                   "the legacy crash recovery request")
    new = got[n0:]
    assert packets(new, "cf5", "velocity_world_legacy")[0]["values"] == {"vx": f32(0.1), "vy": f32(0.2),
                                                                         "vz": f32(-0.3), "yawrate": 12.0}
    assert packets(new, "cf5", "hover_legacy")[0]["values"] == {"vx": 0.25, "vy": 0.5, "yawrate": -8.0,
                                                                "zdistance": f32(0.4)}
    assert packets(new, "cf5", "zdistance_legacy")[0]["values"] == {"roll": 1.0, "pitch": 2.0, "yawrate": 3.0,
                                                                    "zdistance": 0.5}
    go_to = packets(new, "cf5", "hl_go_to")[0]["values"]
    assert go_to["relative"] is True and go_to["x"] == 0.25 and go_to["duration"] == 1.0
    stop = phases(new, "cf5", "emergency-stop")[0]
    assert stop["reason"] == "emergency-stop watchdog expired"
    assert packets(new, "cf5", "emergency_stop_watchdog")[0]["values"] == {"via": "localization"}
    assert packets(new, "cf5", "emergency_stop")[0]["values"] == {"via": "localization"}
    assert packets(new, "cf5", "crash_recovery")[0]["values"] == {"via": "platform"}


def test_hidden_mocap_body_stops_while_the_others_continue(emulator):
    with connected(emulator.uris["cf3"]) as cf:
        cf.high_level_commander.takeoff(1.0, 1.0)
        hidden = emulator.wait_record(lambda es: phases(es, "cf3", "mocap-hidden"), "cf3's mocap to disappear")[0]
        frame = hidden["frame"]
        emulator.poses.wait(lambda p: any(m.frame >= frame + 25 for m in p.get("cf1", [])), 10.0,
                            "25 more frames of cf1")
        emulator.poses.wait(lambda p: any(m.frame >= frame + 25 for m in p.get("cf6", [])), 10.0,
                            "25 more frames of cf6")
    cf3 = emulator.poses.of("cf3")
    assert cf3 and max(m.frame for m in cf3) < frame
    assert max(m.pos[2] for m in cf3) > 0.05  # it was seen flying before it vanished
    assert hidden["body"] == "cf3"


def test_garbage_datagrams_are_counted_and_the_drone_still_answers(emulator):
    port = emulator.ports["cf1"]
    nan_extpos = bytes([0x60]) + struct.pack("<fff", float("nan"), 0.0, 0.0)
    junk = [b"", b"\x00" * 64, bytes([0x70, 0xFF]), bytes([0x70, 6, 1, 2]), bytes([0x70, 7]) + b"\0" * 5,
            bytes([0x80, 99]), bytes([0x80, 7, 0]), bytes([0x30, 1, 2, 3]), bytes([0x60, 1, 2]), nan_extpos,
            bytes([0x20]), bytes([0x22, 0x00]), bytes([0x22, 0x09, 0x00, 0x01]), bytes([0x51, 0x09]),
            bytes([0xD1, 7]), bytes([0xF3, 1]), bytes([0x91, 0x7F]), bytes([0x40, 9])]
    rng = random.Random(7)  # random payloads on ports nothing listens on
    junk += [bytes([rng.choice((0x10, 0xA0, 0xB0, 0xC0, 0xE0)) | rng.randrange(4)])
             + bytes(rng.randrange(256) for _ in range(rng.randrange(0, 30))) for _ in range(20)]
    n0 = len(emulator.entries())
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(5.0)
        for datagram in junk:
            sock.sendto(datagram, ("127.0.0.1", port))
        sock.sendto(b"\xff", ("127.0.0.1", port))  # cflib's udp scan probe
        assert sock.recvfrom(64)[0] == b"\xff"  # the only answer: none of the junk was taken as a request
    def counted(entries: list[dict]) -> list[dict] | None:
        bad = [e for e in entries[n0:] if e["event"] == "bad-packet" and e["drone"] == "cf1"]
        return bad if len(bad) >= 15 else None

    bad = emulator.wait_record(counted, "the bad packets in the record")
    assert bad[0]["reason"] == "empty datagram"
    emulator.check_alive()
    with connected(emulator.uris["cf1"]) as cf:
        assert cf.param.get_value("stabilizer.controller") == "1"


def test_sigterm_closes_sockets_session_and_record(bus, tmp_path):
    session, hub_port = bus
    (udp_port,) = free_udp_ports(1)
    keys = Keys(f"term{uuid.uuid4().hex[:6]}")
    record = tmp_path / "record.jsonl"
    toml = write_crazyflies(tmp_path / "crazyflies.toml", {"cf1": udp_port})
    proc = subprocess.Popen([sys.executable, "-m", "orchestrator.cli", "emulator", "--crazyflies", str(toml),
                             "--swarm-id", keys.root.split("/", 1)[1], "--hub-port", str(hub_port),
                             "--record", str(record), "--scenario", "forest-a", "--seed", "2"],
                            env=_child_env(), cwd=str(REPO), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        token_sub, alive, cond = wait_tokens(session, keys, {"cf1"}, proc, timeout=45.0)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(15.0) == 0
        with cond:
            assert cond.wait_for(lambda: "cf1" not in alive, 10.0), "liveliness token still declared"
        token_sub.undeclare()
    finally:
        stop_process(proc)
    entries = load_record(record)
    assert entries[0]["event"] == "start" and entries[-1]["event"] == "stop"
    from swarm_common.scenario import load_scenario
    from swarm_common.world import make_world

    start = make_world(load_scenario("forest-a"), 2).start[0]
    assert entries[0]["drones"][0]["start"] == pytest.approx([start[0], start[1]])
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", udp_port))  # the port was released


def test_a_link_opened_before_the_emulator_listens_is_retried_until_it_does(bus, tmp_path):
    """The start-up race of `swarm fly`: the radio bridge may open its links before the emulator
    (or a drone still booting) answers; cflib then fails the link at once ("connection refused"),
    and the link is opened again until its connect timeout."""
    from radio_bridge.link import CrazyflieLink, LinkError

    session, hub_port = bus
    cflib.crtp.init_drivers()
    (udp_port,) = free_udp_ports(1)
    with pytest.raises(LinkError, match=r"not connected after 1 s \([2-9]\d* attempts\)"):
        CrazyflieLink("cf1", f"udp://127.0.0.1:{udp_port}").connect(1.0)  # nobody listens: fails, retried
    link = CrazyflieLink("cf1", f"udp://127.0.0.1:{udp_port}")
    outcome: dict[str, Any] = {}

    def open_it() -> None:
        try:
            link.connect(40.0)
            outcome["ok"] = True
        except LinkError as exc:
            outcome["error"] = str(exc)

    opener = threading.Thread(target=open_it, daemon=True)
    opener.start()
    wait_until(lambda: link.attempts >= 2, 10.0, "the link refused and opened again")
    keys = Keys(f"late{uuid.uuid4().hex[:6]}")
    toml = write_crazyflies(tmp_path / "crazyflies.toml", {"cf1": udp_port})
    proc = subprocess.Popen([sys.executable, "-m", "orchestrator.cli", "emulator", "--crazyflies", str(toml),
                             "--swarm-id", keys.root.split("/", 1)[1], "--hub-port", str(hub_port)],
                            env=_child_env(), cwd=str(REPO), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        opener.join(45.0)
        assert outcome == {"ok": True}
        assert link.connected.is_set() and not link.lost.is_set() and link.attempts >= 2
    finally:
        link.close()
        stop_process(proc)


def test_closing_lets_a_drone_with_its_motors_off_fall_to_the_ground_first(bus, tmp_path):
    """A drone stopped in the air (the emergency stop) is still falling when `swarm fly` ends, and
    the emulator with it: the record holds the fall down to the ground, not the drone frozen in
    the air (a clean-clone CI run once ended one 0.17 m up)."""
    from simulator.emulator.config import DroneSpec, EmulatorConfig
    from simulator.emulator.emulator import Emulator

    _, hub_port = bus
    (port,) = free_udp_ports(1)
    emulator = Emulator(EmulatorConfig(drones=(DroneSpec("cf1", "cf1", "127.0.0.1", port, (0.0, 0.0)),),
                                       swarm_id="falls", bus=BusConfig(hub_port=hub_port),
                                       record=tmp_path / "emulator.jsonl"))
    emulator.start()
    with emulator.lock:
        model = emulator.drones["cf1"].model
        model.pos, model.vel, model.motors = np.array([0.0, 0.0, 1.0]), np.zeros(3), False
    emulator.close()
    states = [e for e in load_record(tmp_path / "emulator.jsonl") if e["event"] == "state"]
    assert states[-1]["pos"][2] == 0.0 and not states[-1]["motors"]
    assert any(0.0 < s["pos"][2] < 1.0 for s in states)  # it was recorded falling
