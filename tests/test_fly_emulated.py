"""End to end with no hardware: emulator <- real cflib <- radio bridge <- agents <- mocap bridge.

Every process is real and separate (``swarm fly --emulate``): the emulated Crazyflies answer
cflib over ``udp://``, publish their true positions as mocap poses, and record every packet
they decode, which is what these tests check against.
"""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np
import pytest

from orchestrator.distributed import Fault
from conftest import alive, children_of, end_processes, wait_until
from orchestrator.fly import run_fly
from swarm_common.fleet import Flight
from simulator.emulator.record import load_record
from swarm_common.bus import free_udp_ports
from swarm_common.runrecord import load_run
from swarm_common.scenario import load_scenario

pytestmark = pytest.mark.slow  # processes or closed-loop flights: `make test-fast` skips them

REPO = Path(__file__).resolve().parent.parent
# crazyflow Crazyflies behind cflib, the radio bridge and the mocap came up to 5.3 cm inside the
# planned keep-out of this forest (docs/emulator.md): they fly with the margin budgeted for that.
OVERLAYS = {"point-mass": [], "crazyflow": [REPO / "scenarios" / "overlays" / "crazyflow-margin.toml"]}


@pytest.fixture
def crazyflies(tmp_path):
    ports = free_udp_ports(3)
    text = "[flight]\ntakeoff_height = 1.0\ntakeoff_duration = 1.5\nland_duration = 1.5\nhover_timeout = 1.5\n"
    for i, port in enumerate(ports):
        text += f'\n[[drone]]\nid = "cf{i + 1}"\nuri = "udp://127.0.0.1:{port}"\nbody = "cf{i + 1}"\n'
    path = tmp_path / "crazyflies.toml"
    path.write_text(text)
    return path


@pytest.fixture
def forest():
    return load_scenario("small-forest")  # scenarios/small-forest.toml


def by_drone(entries, event, drone):
    return [e for e in entries if e.get("event") == event and e.get("drone") == drone]


def phases_of(entries, drone):
    return [e["what"] for e in by_drone(entries, "phase", drone)]


def final_state(entries, drone):
    return by_drone(entries, "state", drone)[-1]


@pytest.mark.parametrize("physics, comm_radius", [("point-mass", None), ("crazyflow", None), ("point-mass", 1.2)],
                         ids=["point-mass", "crazyflow", "point-mass-ranged"])
def test_three_drones_take_off_cross_the_forest_and_land_past_the_plane(crazyflies, tmp_path, physics, comm_radius):
    """Ranged: the agents hear only the Nearby messages the mocap bridge relays (``--comm-radius``)."""
    forest = load_scenario("small-forest", OVERLAYS[physics]).with_overrides(swarm={"comm_radius": comm_radius})
    out = run_fly(crazyflies, forest, emulate=True, runs_root=tmp_path, progress=False, physics=physics)
    record = load_record(out.run_dir / "emulator.jsonl")
    rec = load_run(out.run_dir)
    limits = Flight()  # the test file keeps the default limits
    assert out.phases == {"cf1": "landed", "cf2": "landed", "cf3": "landed"}
    for d in ("cf1", "cf2", "cf3"):
        end = final_state(record, d)
        assert end["pos"][0] >= forest.arrival and end["pos"][2] < 0.02 and not end["motors"]
        assert "takeoff" in phases_of(record, d) and "landing-done" in phases_of(record, d)
        flown = by_drone(record, "state", d)
        assert not any(e["crashed"] for e in flown)
        # degrees: it never spun nor tipped over (crazyflow flies its attitude; the point mass stays level)
        assert max(abs(e["yaw"]) for e in flown) < 60 and max(e["tilt"] for e in flown) < 60
        setpoints = [e["values"] for e in by_drone(record, "packet", d) if e["kind"] == "full_state"]
        assert len(setpoints) > 50  # the swarm really flew it, at the streaming rate
        vel, acc = np.array([s["vel"] for s in setpoints]), np.array([s["acc"] for s in setpoints])
        z = np.array([s["pos"][2] for s in setpoints])
        quantum = 2e-3  # cflib sends mm and mm/s
        assert np.linalg.norm(vel, axis=1).max() <= limits.v_max + quantum
        assert np.linalg.norm(acc, axis=1).max() <= limits.a_max + quantum
        assert limits.z_min - quantum <= z.min() and z.max() <= limits.z_max + quantum
    assert out.summary.agent_collisions == 0 and out.summary.obstacle_collisions == 0
    assert rec.info["runtime"] == "fly" and all(link["sent"] > 0 for link in rec.info["links"].values())
    assert rec.info["physics"] == physics and record[0]["physics"] == physics
    # The record's flight is the agents' part, from the hand-over (the drones airborne at t = 0), so
    # that its metrics compare with a simulated flight's: not the drones on the ground, taking off.
    assert rec.trajectory.t[0] == 0.0 and (rec.trajectory.pos[0, :, 2] > 0.8).all()
    if comm_radius is not None:  # each agent took in its own state and those in range, nothing beyond
        intake = rec.info["intake"]
        assert all(intake[d]["received"] > 50 and intake[d]["overheard"] == 0 for d in ("cf1", "cf2", "cf3"))


def test_a_killed_agent_hovers_then_lands_and_a_drone_without_mocap_lands(crazyflies, forest, tmp_path):
    """Three faults in one flight: cf2's agent killed, cf3's body hidden, cf1 leaves the geofence."""
    fence_x = forest.arrival - 0.5
    crazyflies.write_text(crazyflies.read_text().replace(
        "[flight]\n", f"[flight]\ngeofence = [-2.0, {fence_x}, -1.0, 4.0]\n"))
    out = run_fly(crazyflies, forest, emulate=True, runs_root=tmp_path, progress=False,
                  faults=[Fault("kill", "cf2", 1.0)], hide_mocap=["cf3@4.0"])
    record = load_record(out.run_dir / "emulator.jsonl")
    events = [(e["drone"], e["what"]) for e in load_run(out.run_dir).info["events"] if e["source"] == "radio"]
    # cf2: its agent is gone -> brake, hover, land where it hovers (before the plane)
    cf2 = [what for drone, what in events if drone == "cf2"]
    assert cf2.index("braking: agent silent or setpoints stale") < cf2.index("hovering") \
        < cf2.index("landing: hovered without an agent") < cf2.index("landed")
    assert final_state(record, "cf2")["pos"][0] < forest.arrival
    # cf3: its body vanished from the mocap -> it lands at once
    assert ("cf3", "landing: mocap lost") in events and out.phases["cf3"] == "landed"
    assert by_drone(record, "phase", "cf3") and "mocap-hidden" in phases_of(record, "cf3")
    # cf1 flies on, past where cf2 stopped, until it leaves the geofence: there it lands
    assert ("cf1", "landing: left the geofence") in events and out.phases["cf1"] == "landed"
    assert final_state(record, "cf1")["pos"][0] > max(fence_x, final_state(record, "cf2")["pos"][0])
    for d in ("cf1", "cf2", "cf3"):
        assert final_state(record, d)["pos"][2] < 0.02 and not final_state(record, d)["crashed"]


@pytest.mark.parametrize("secure", [False, True], ids=["plain", "secure"])
def test_swarm_radio_land_and_stop_from_another_terminal(crazyflies, forest, tmp_path, secure):
    """`swarm radio land --drone cf2`, then `swarm radio stop` (the emergency stop), as a user types
    them; secure: the flight over mTLS and access control, the commands with the operator's certificate."""
    import subprocess
    import sys
    import threading

    from orchestrator.distributed import _child_env
    from swarm_common.bus import BadMessages, BusConfig, free_port, open_session, subscribe
    from swarm_common.wire import Keys, State

    port, swarm_id = free_port(), "radio-cli"
    pki = str(tmp_path / "pki") if secure else None
    result = {}
    # A longer way to the plane: the commands below (a few seconds each to start on a loaded
    # machine) must reach cf2 while it flies, not after it crossed and was sent to its pad.
    longer = forest.with_overrides(region={"length": 6.0})
    flight = threading.Thread(target=lambda: result.setdefault("out", run_fly(
        crazyflies, longer, emulate=True, runs_root=tmp_path, progress=False, swarm_id=swarm_id,
        bus=BusConfig(hub_port=port, pki=pki))), daemon=True)
    flight.start()
    airborne, changed = set(), threading.Condition()

    def on_state(msg, key):  # mocap states stream all along: a late joiner still sees them
        if msg.pos[2] > 0.9:
            with changed:
                airborne.add(msg.drone)
                changed.notify_all()

    cli = [sys.executable, "-m", "orchestrator.cli", "radio", "--swarm-id", swarm_id, "--hub-port", str(port),
           *(["--secure", "--pki", pki] if secure else [])]
    wait_for_listener(port, 60)
    session = open_session(BusConfig(hub_port=port, pki=pki, identity="operator"))  # joins the flight's bus
    try:
        sub = subscribe(session, Keys(swarm_id).state(), State, on_state, BadMessages("test"))
        with changed:
            assert changed.wait_for(lambda: len(airborne) == 3, 90), airborne
        land = subprocess.run([*cli, "land", "--drone", "cf2"], env=_child_env(), capture_output=True, text=True,
                              timeout=30)
        assert land.returncode == 0 and "cf2: landing" in land.stdout
        stop = subprocess.run([*cli, "stop"], env=_child_env(), capture_output=True, text=True, timeout=30)
        assert stop.returncode == 0 and stop.stdout.count("stopped") == 3, stop.stdout + stop.stderr
        sub.undeclare()
    finally:
        session.close()
        flight.join(60)
    out = result["out"]
    record = load_record(out.run_dir / "emulator.jsonl")
    assert out.phases == {"cf1": "stopped", "cf2": "stopped", "cf3": "stopped"}
    events = [(e["drone"], e["what"]) for e in load_run(out.run_dir).info["events"] if e["source"] == "radio"]
    assert events.index(("cf2", "landing: land command")) < events.index(("cf2", "stopped: emergency stop"))
    for d in ("cf1", "cf2", "cf3"):
        stop = next(e for e in by_drone(record, "phase", d) if e["what"] == "emergency-stop")
        after = [e for e in by_drone(record, "state", d) if e["t"] > stop["t"]]
        assert after and not any(e["motors"] for e in after)  # motors never came back on
        assert final_state(record, d)["pos"][2] < 0.02  # fell to the ground


def test_a_killed_orchestrator_lands_every_drone(crazyflies, forest, tmp_path):
    """`swarm fly` SIGKILLed in flight: its liveliness token goes, the radio bridge lands everyone."""
    import signal
    import subprocess
    import sys
    import threading
    import time

    from orchestrator.distributed import _child_env
    from swarm_common.bus import BadMessages, BusConfig, free_port, open_session, subscribe
    from swarm_common.wire import Keys, State

    port, swarm_id = free_port(), f"orphan-{free_port()}"
    orphans: list[tuple[int, str]] = []
    world = tmp_path / "forest.toml"
    world.write_text(forest.to_toml())
    fly = subprocess.Popen([sys.executable, "-m", "orchestrator.cli", "fly", "--crazyflies", str(crazyflies),
                            "--scenario", str(world), "--emulate", "--swarm-id", swarm_id, "--hub-port", str(port),
                            "--runs", str(tmp_path), "--view", "none"], env=_child_env(),
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    airborne, changed = set(), threading.Condition()

    def on_state(msg, key):
        if msg.pos[2] > 0.9:
            with changed:
                airborne.add(msg.drone)
                changed.notify_all()

    wait_for_listener(port, 60)
    session = open_session(BusConfig(hub_port=port))
    try:
        sub = subscribe(session, Keys(swarm_id).state(), State, on_state, BadMessages("test"))
        with changed:
            assert changed.wait_for(lambda: len(airborne) == 3, 90), airborne
        sub.undeclare()
        orphans = children_of(fly.pid)  # its processes (own sessions): stopped by PID at the end
        assert len(orphans) >= 5, orphans  # mocap, radio, emulator and the agents
        fly.send_signal(signal.SIGKILL)
        fly.wait(10)
        record_path = next(tmp_path.glob("*/emulator.jsonl"))
        deadline = time.monotonic() + 30
        landed: set[str] = set()
        while len(landed) < 3 and time.monotonic() < deadline:  # the record is the orphans' only witness
            landed = {e["drone"] for e in load_record(record_path)
                      if e.get("event") == "phase" and e.get("what") == "landing-done"}
            time.sleep(0.2)
        assert landed == {"cf1", "cf2", "cf3"}
        assert not any(e.get("what") == "crashed" for e in load_record(record_path))
        assert "orchestrator lost: landing every drone" in (record_path.parent / "logs" / "radio.log").read_text()
        # Then nothing is left: the radio bridge ends once every drone is down, the mocap bridge and the
        # emulator 5 s after it (FlightWatch), the agents 10 s after their states' source.
        assert wait_until(lambda: not any(alive(p) for p in orphans), timeout=40.0), [p for p in orphans if alive(p)]
    finally:
        session.close()
        if fly.poll() is None:
            orphans = orphans or children_of(fly.pid)
            fly.kill()
        end_processes(orphans)


def wait_for_listener(port: int, timeout: float) -> None:
    """Until the flight's hub accepts connections on 127.0.0.1:port (a session opened before it
    would depend on Zenoh's reconnection timing)."""
    import time

    deadline = time.monotonic() + timeout
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
