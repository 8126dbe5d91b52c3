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


@pytest.mark.slow  # builds and compiles a JAX simulation
def test_a_built_fleet_compiles_nothing_more_while_it_flies():
    """Every step is compiled when the fleet is built: a compile in flight stalls the emulator
    (the second step's, 0.25 s, cost the drone that much of its take-off), whatever is commanded."""
    import jax.monitoring

    from simulator.crazyflow import CrazyflowFleet, full_state
    compiles: list[str] = []

    def heard(name: str, secs: float, **_) -> None:
        if "compile" in name:
            compiles.append(name)

    jax.monitoring.register_event_duration_secs_listener(heard)
    try:
        fleet = CrazyflowFleet(np.array([[0.5, -0.5, 0.0], [1.0, 0.0, 0.0]]))
        assert compiles  # (the listener hears JAX: the build did compile, or fetched from the disk cache)
        compiles.clear()
        fleet.fly(3)
        fleet.command(0, full_state(np.array([0.5, -0.5, 0.3]), np.array([0.0, 0.0, 0.3]), np.zeros(3)))
        fleet.fly(2)
        fleet.place(np.array([[0.5, -0.5, 0.0], [1.0, 0.0, 0.0]]), np.zeros((2, 3)), np.array([False, True]))
        fleet.fly(2)
    finally:
        jax.monitoring.unregister_event_duration_listener(heard)
    assert compiles == []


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


FEED_GAP = 0.15  # s between setpoints (3 periods of the 20 Hz stream): the line was not fed
SETTLE = 0.5  # s after a step onto the line (the stream's start, or after a gap) before it is judged


def fed(times: list[float]) -> list[tuple[float, float]]:
    """The spans of a setpoint stream (times of its setpoints) in which the drone had been fed the
    moving line for SETTLE s without a gap longer than FEED_GAP."""
    spans, begin = [], times[0] if times else 0.0
    for a, b in zip(times, times[1:]):
        if b - a > FEED_GAP:
            if a > begin + SETTLE:
                spans.append((begin + SETTLE, a))
            begin = b
    if times and times[-1] > begin + SETTLE:
        spans.append((begin + SETTLE, times[-1]))
    return spans


def test_a_fed_span_starts_settled_and_ends_at_a_gap():
    assert fed([]) == [] and fed([0.0, 0.05]) == []
    times = [0.05 * i for i in range(41)]  # 2 s at 20 Hz, then a 0.3 s stall, then 1 s
    times += [times[-1] + 0.3 + 0.05 * i for i in range(21)]
    (a1, b1), (a2, b2) = fed(times)
    assert (a1, b1) == pytest.approx((0.5, 2.0)) and (a2, b2) == pytest.approx((2.8, 3.3))


@pytest.mark.slow  # starts the emulator (a JAX build of about 15 s) and flies over cflib in real time
@pytest.mark.parametrize("physics", ["crazyflow", "point-mass"])
def test_cflib_flies_an_emulated_crazyflow_drone_through_take_off_a_setpoint_stream_and_landing(physics, tmp_path):
    """The radio bridge's path over the real link: cflib over udp:// to ``swarm emulator
    --physics``, mocap poses back over Zenoh. Take-off, 4.5 s of full-state setpoints at 0.3 m/s
    along x (with the pose fed back as external position), hand-back, landing. The crazyflow
    Crazyflie follows within centimetres and lands with its motors off; the point mass is the
    reference: the same path, with the bus's lag as its only error. Judged wherever the line was
    fed: a stall of this (sending) process holds the firmware's setpoint, as a real one would,
    and the line's jump after it is a step of the reference, like the start's (``fed``); so is
    a stall of the emulator's flight loop, which its record names (``behind``). A late delivery
    of setpoints inside the emulator is judged."""
    import subprocess
    import sys
    import time
    import uuid

    import cflib.crtp

    from orchestrator.distributed import REPO, _child_env, free_port
    from simulator.emulator.record import load_record
    from swarm_common.bus import BusConfig, free_udp_ports, on_zenoh_thread, open_session
    from swarm_common.wire import Keys
    from test_emulator import PoseLog, connected, phases, states, stop_process, stream, wait_tokens, write_crazyflies, \
        wait_until

    cflib.crtp.init_drivers()
    hub_port = free_port()
    session = open_session(BusConfig(hub_port=hub_port, is_hub=True))
    keys = Keys(f"cfl{uuid.uuid4().hex[:6]}")
    poses = PoseLog()
    pose_sub = session.declare_subscriber(keys.mocap("*"), on_zenoh_thread(poses.on_sample))
    (udp_port,) = free_udp_ports(1)
    toml = write_crazyflies(tmp_path / "crazyflies.toml", {"cf1": udp_port})
    record = tmp_path / "record.jsonl"
    x0, y0, z_fly = 0.5, -0.5, 0.6
    log = open(tmp_path / "emulator.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "orchestrator.cli", "emulator", "--crazyflies", str(toml),
                             "--swarm-id", keys.root.split("/", 1)[1], "--hub-port", str(hub_port),
                             "--record", str(record), "--mocap-rate", "100", "--start", f"{x0},{y0}",
                             "--physics", physics], env=_child_env(), cwd=str(REPO), stdout=log,
                            stderr=subprocess.STDOUT)
    try:
        token_sub, _, _ = wait_tokens(session, keys, {"cf1"}, proc, timeout=120.0)
        errors: list[float] = []
        with connected(f"udp://127.0.0.1:{udp_port}") as cf:
            for name, value in (("stabilizer.estimator", 2), ("commander.enHighLevel", 1),
                                ("kalman.resetEstimation", 1), ("locSrv.extPosStdDev", 0.001)):
                cf.param.set_value(name, value)
            cf.high_level_commander.takeoff(z_fly, 1.5)
            poses.wait(lambda p: p.get("cf1") and p["cf1"][-1].pos[2] >= z_fly - 0.05, 20.0, "cf1 at take-off height")
            wait_until(lambda: phases(load_record(record), "cf1", "takeoff-done"), 20.0, "the take-off's end")
            start = time.monotonic()
            sends: list[float] = []

            def send() -> None:
                cf.extpos.send_extpos(*poses.of("cf1")[-1].pos)
                t = time.monotonic() - start
                ref = [x0 + 0.3 * t, y0, z_fly]
                cf.commander.send_full_state_setpoint(ref, [0.3, 0, 0], [0, 0, 0], [0, 0, 0, 1], 0, 0, 0)
                sends.append(t)

            # (0.5 s to spare: a stall of the emulator, which this side does not see, is a gap there too)
            stream(send, lambda: sum(b - a for a, b in fed(sends)) >= 4.0, "4 s of the line fed", timeout=10.0)
            cf.commander.send_notify_setpoint_stop()
            cf.high_level_commander.land(0.0, 1.5)
            got = wait_until(lambda: (lambda es: es if phases(es, "cf1", "landing-done") and any(
                s["pos"][2] == 0.0 and not s["motors"] for s in states(es[-5:], "cf1")) else None)(load_record(record)),
                20.0, "cf1 landed with its motors off", lambda: None if proc.poll() is None else pytest.fail(
                    f"emulator exited with code {proc.returncode}"))
        token_sub.undeclare()
    finally:
        stop_process(proc)
        pose_sub.undeclare()
        session.close()
        log.close()
    assert got[0]["event"] == "start" and got[0]["physics"] == physics  # the plant that flew
    whats = [e["what"] for e in phases(got, "cf1")]
    assert not {"crashed", "watchdog-level", "watchdog-cut"} & set(whats)
    assert whats.index("low-level") < whats.index("landing") < whats.index("landing-done")
    last = states(got, "cf1")[-1]
    assert last["pos"][2] == 0.0 and not last["motors"] and last["pos"][0] > x0 + 0.8  # down where it flew to
    # Tracking judged on the emulator's clock: each recorded state against the setpoint in force
    # then, moved on by its velocity (so the bus's lag in delivering poses does not count).
    from test_emulator import packets
    sent = packets(got, "cf1", "full_state")
    sent_t = np.array([p["t"] for p in sent])
    assert len(sent) == len(sends)  # every setpoint reached the emulator (loopback): packet j is send j
    from simulator.emulator.plants import MAX_TICK
    unfed = [(sent_t[j], sent_t[j + 1] + SETTLE) for j in range(len(sends) - 1) if sends[j + 1] - sends[j] > FEED_GAP]
    unfed += [(e["t"] - e["lost"] - MAX_TICK, e["t"] + SETTLE) for e in got if e["event"] == "behind"]
    for s in states(got, "cf1"):
        k = int(np.searchsorted(sent_t, s["t"], side="right")) - 1
        if sent_t[0] + SETTLE <= s["t"] <= sent_t[-1] and not any(a <= s["t"] <= b for a, b in unfed):
            ref = np.array(sent[k]["values"]["pos"]) + np.array(sent[k]["values"]["vel"]) * (s["t"] - sent_t[k])
            errors.append(float(np.linalg.norm(np.array(s["pos"]) - ref)))
    median, worst = float(np.median(errors)), max(errors)
    gaps = [round(b - a, 3) for a, b in zip(sends, sends[1:]) if b - a > FEED_GAP]
    lost = [e["lost"] for e in got if e["event"] == "behind"]
    print(f"{physics}: tracking error over {len(errors)} recorded states: median {median * 100:.1f} cm, "
          f"max {worst * 100:.1f} cm; sending gaps over {FEED_GAP} s: {gaps}; emulator stalls, s lost: {lost}")
    assert len(errors) >= 30  # 10 Hz states over the 4 s fed (less what a stall of the emulator took out)
    assert median < 0.05 and worst < 0.10  # a Crazyflie under Mellinger holds a 0.3 m/s line within centimetres


class HeldPlant:
    """A plant whose physics takes as long as the test says: it waits inside ``unlocked()``."""

    def __init__(self) -> None:
        import threading
        self.inside, self.release, self.done = threading.Event(), threading.Event(), threading.Event()

    def advance(self, models, t, dt, unlocked):
        with unlocked():
            self.inside.set()
            self.release.wait(10.0)
            self.done.set()


@pytest.mark.slow  # a real emulator in this process: its UDP socket, its loops and a bus session
def test_packets_are_handled_while_the_plant_computes_its_physics(tmp_path):
    """A crazyflow step takes milliseconds (far more on a loaded machine). The emulator's loop
    must not hold the drones' lock meanwhile: held, the UDP thread waited, and setpoints reached
    the emulated drones in bursts up to 0.9 s late (the Mellinger then lost the drone). The time
    a stall cost the drones beyond one tick's 50 ms is in the record."""
    import socket
    import time

    from simulator.emulator.plants import MAX_TICK
    from simulator.emulator.record import load_record

    from test_emulator import wait_until

    from orchestrator.distributed import free_port
    from simulator.emulator.config import EmulatorConfig
    from simulator.emulator.emulator import Emulator
    from swarm_common.bus import BusConfig, free_udp_ports

    (port,) = free_udp_ports(1)
    emulator = Emulator(EmulatorConfig(drones=(DroneSpec("cf1", "cf1", "127.0.0.1", port, (0.0, 0.0)),),
                                       swarm_id="held", bus=BusConfig(hub_port=free_port(), is_hub=True),
                                       record=tmp_path / "record.jsonl"))
    plant = emulator.plant = HeldPlant()
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    began = time.monotonic()
    try:
        emulator.start()
        assert plant.inside.wait(10.0), "the flight loop never reached the plant"
        sender.sendto(b"\xff\x01\x02", ("127.0.0.1", port))  # a malformed packet: handled = counted
        drone = emulator.drones["cf1"]
        wait_until(lambda: drone.bad_packets, 5.0, "the packet handled while the plant holds")
        assert drone.bad_packets == 1 and not plant.done.is_set()  # handled while the physics still ran
        time.sleep(0.3)
        plant.inside.clear()
        plant.release.set()
        assert plant.inside.wait(10.0)  # the tick after the stall (the next one held again)
        stalled = time.monotonic() - began  # (the longest the stall can have been)
    finally:
        plant.release.set()
        sender.close()
        emulator.close()
    lost = [e["lost"] for e in load_record(tmp_path / "record.jsonl") if e["event"] == "behind"]
    assert lost and 0.3 - MAX_TICK - 0.001 <= max(lost) <= stalled - MAX_TICK


def test_a_drone_that_hits_the_ground_hard_has_crashed_and_one_that_lands_has_not():
    """A real Crazyflie that meets the ground at speed tumbles and its supervisor locks it; the
    emulator says so (``swarm fly`` prints it) instead of reporting a touchdown."""
    from simulator.emulator.firmware import HARD_TOUCHDOWN

    def touch(speed: float) -> tuple[DroneModel, list[tuple[str, dict]]]:
        events: list[tuple[str, dict]] = []
        model = DroneModel(DroneSpec("cf1", "cf1", "127.0.0.1", 19850, (0.0, 0.0)),
                           lambda what, **details: events.append((what, details)))
        model.pos = np.array([0.0, 0.0, 0.05])
        model.settle(np.array([0.0, 0.0, -0.01]), np.array([0.0, 0.0, -speed]), np.array([0.0, 0.0, -9.81]), True)
        return model, events

    soft, events = touch(0.5)
    assert [w for w, _ in events] == ["touchdown"] and not soft.crashed and soft.pos[2] == 0.0
    hard, events = touch(HARD_TOUCHDOWN + 0.5)
    assert [w for w, _ in events] == ["touchdown", "crashed"] and hard.crashed
    assert events[1][1]["reason"] == f"hit the ground at {HARD_TOUCHDOWN + 0.5:.1f} m/s"
    assert hard.update(1.0) is None and not hard.motors  # no setpoint flies a crashed drone
    _, again = touch(HARD_TOUCHDOWN)
    assert [w for w, _ in again] == ["touchdown"]  # at the bound: still a (hard) landing
