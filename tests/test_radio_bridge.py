"""The radio bridge's own rules (radio_bridge/bridge.py), in this process: which drone a command
reaches, what it hears on the bus, what it says, when it lands everything, and one drone's loop
carrying out its phase machine's decisions on a real cflib link to the emulator.

Everything is real and in one process: a Zenoh bus of its own, cflib over ``udp://``, the
emulator's drones (``simulator.emulator.Emulator``, threads). The phase machine itself is
tests/test_radio_phases.py; the whole fleet flying, in separate processes, tests/test_fly_emulated.py.
"""

from __future__ import annotations

import queue
from dataclasses import replace
import threading
import time
from pathlib import Path

from types import SimpleNamespace

import numpy as np
import pytest
import zenoh

from radio_bridge.bridge import RadioBridge
from simulator.emulator.config import DroneSpec, EmulatorConfig
from simulator.emulator.emulator import Emulator
from swarm_common.bus import FAR_AHEAD, MALFORMED, BusConfig, free_port, free_udp_ports, on_zenoh_thread, open_session
from swarm_common.fleet import load_crazyflies
from swarm_common.wire import Command, Event, Keys, LinkStats, Setpoint, State, decode, encode
from conftest import wait_until

# A Zenoh bus of its own per test (a few tenths of a second each): slow, for `make test-fast`. A wait
# that never ends fails its test (mutation testing relies on it: its own limit counts CPU seconds).
pytestmark = [pytest.mark.slow, pytest.mark.timeout(60)]

DRONES = ("cf1", "cf2", "cf3")
SWARM = "bridge-test"


def fleet_file(path: Path, ports: list[int], flight: str = "connect_timeout = 1.0\n") -> Path:
    text = "[flight]\n" + flight
    for drone, port in zip(DRONES, ports):
        text += f'\n[[drone]]\nid = "{drone}"\nuri = "udp://127.0.0.1:{port}"\nbody = "body-{drone}"\n'
    path.write_text(text)  # (a mocap body named apart from its drone: nothing may take one for the other)
    return path


class Bus:
    """The hub of a bus of its own (the test's session, as the orchestrator's), and what arrives on it."""

    def __init__(self) -> None:
        self.port = free_port()
        self.session = open_session(BusConfig(hub_port=self.port, is_hub=True))
        self.keys = Keys(SWARM)
        self.events: queue.Queue[Event] = queue.Queue()
        self.links: queue.Queue[LinkStats] = queue.Queue()
        self.subs = [self.session.declare_subscriber(self.keys.event("radio"), on_zenoh_thread(self._on(self.events))),
                     self.session.declare_subscriber(self.keys.link(), on_zenoh_thread(self._on(self.links)))]

    @staticmethod
    def _on(into: queue.Queue):
        return lambda sample: into.put(decode(bytes(sample.payload.to_bytes())))

    def event_texts(self, count: int, timeout: float = 5.0) -> list[tuple[str, str]]:
        return [(e.drone, e.what) for e in (self.events.get(timeout=timeout) for _ in range(count))]

    def no_more_events(self, wait: float = 0.3) -> bool:
        try:
            extra = self.events.get(timeout=wait)
        except queue.Empty:
            return True
        pytest.fail(f"unexpected event: {extra.drone} {extra.what}")

    def put(self, key: str, msg) -> None:
        self.session.put(key, encode(msg))

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        self.session.close()


@pytest.fixture
def bus():
    hub = Bus()
    yield hub
    hub.close()


@pytest.fixture
def bridge(bus, tmp_path):
    """A bridge for three drones whose links are never opened (nothing listens on their ports)."""
    radio = RadioBridge(load_crazyflies(fleet_file(tmp_path / "crazyflies.toml", free_udp_ports(3))),
                        BusConfig(hub_port=bus.port), SWARM)
    yield radio
    radio.close()


def queued(bridge: RadioBridge, drone: str) -> list[tuple[str, str, list]]:
    out = []
    while not bridge.flights[drone].commands.empty():
        cmd = bridge.flights[drone].commands.get_nowait()
        out.append((cmd.target, cmd.command, cmd.pos))
    return out


# --- commands -----------------------------------------------------------------------------------

def test_a_command_to_all_reaches_every_drone_and_one_to_a_drone_only_it(bridge):
    bridge._on_cmd(Command(target="all", command="takeoff"), "k")
    bridge._on_cmd(Command(target="cf2", command="start"), "k")
    assert queued(bridge, "cf1") == queued(bridge, "cf3") == [("all", "takeoff", [])]
    assert queued(bridge, "cf2") == [("all", "takeoff", []), ("cf2", "start", [])]
    assert not bridge.stop_requested.is_set()


def test_a_command_to_an_unknown_drone_is_refused_with_an_event(bridge, bus):
    bridge._on_cmd(Command(target="cf9", command="land"), "k")
    assert bus.event_texts(1) == [("", "land refused: unknown drone 'cf9'")]
    assert all(f.commands.empty() for f in bridge.flights.values())


def test_the_simulators_commands_are_not_the_bridges(bridge, bus):
    for command in ("resume", "writeoff"):
        bridge._on_cmd(Command(target="all", command=command), "k")
    assert all(f.commands.empty() for f in bridge.flights.values()) and bus.no_more_events()


def test_one_pad_for_every_drone_is_refused_and_each_lands_where_it_is(bridge, bus):
    bridge._on_cmd(Command(target="all", command="land", pos=[1.0, 2.0]), "k")
    assert bus.event_texts(1) == [("", "land to one pad for every drone refused: landing each where it is")]
    assert [queued(bridge, d) for d in DRONES] == [[("all", "land", [])]] * 3
    bridge._on_cmd(Command(target="cf2", command="land", pos=[1.0, 2.0]), "k")
    assert queued(bridge, "cf2") == [("cf2", "land", [1.0, 2.0])] and bus.no_more_events()


def test_stop_to_all_lands_everything_and_ends_the_bridge_but_stop_to_one_only_lands_it(bridge):
    bridge._on_cmd(Command(target="cf2", command="stop"), "k")
    assert not bridge.stop_requested.is_set() and queued(bridge, "cf2") == [("cf2", "stop", [])]
    bridge._on_cmd(Command(target="all", command="stop"), "k")
    assert bridge.stop_requested.is_set() and bridge.wake.is_set()
    assert [queued(bridge, d) for d in DRONES] == [[("all", "stop", [])]] * 3


def test_an_emergency_without_a_link_changes_nothing_and_queues_nothing(bridge):
    bridge._on_cmd(Command(target="all", command="emergency"), "k")
    assert all(f.commands.empty() and f.phase == "connecting" for f in bridge.flights.values())
    assert not bridge.stop_requested.is_set()


def test_signals_ask_for_a_stop_or_an_emergency(bridge):
    bridge.request_stop()
    assert bridge.stop_requested.is_set() and bridge.wake.is_set() and not bridge.emergency_requested.is_set()
    bridge.stop_requested.clear()
    bridge.wake.clear()  # as after the main loop woke
    bridge.request_emergency()
    assert bridge.emergency_requested.is_set() and bridge.stop_requested.is_set()  # motors off, and the bridge ends
    assert bridge.wake.is_set()  # the main loop acts on it now, not at its next poll


# --- what it hears ------------------------------------------------------------------------------

def test_states_setpoints_and_commands_arrive_over_the_bus_and_bad_ones_are_counted(bridge, bus):
    keys = bus.keys
    st = State(drone="cf1", tick=4, t=0.4, pos=np.array([0.5, 0.5, 1.0]), vel=np.zeros(3))
    before = time.monotonic()
    assert wait_until(lambda: (bus.put(keys.state_of(st), st), "cf1" in bridge.states)[1])
    assert bridge.states["cf1"].msg.tick == 4 and before <= bridge.states["cf1"].at <= time.monotonic()
    sp = Setpoint(drone="cf2", tick=4, t=0.4, acc=np.array([0.1, 0.0, 0.0]))
    assert wait_until(lambda: (bus.put(keys.setpoint("cf2"), sp), "cf2" in bridge.setpoints)[1])
    np.testing.assert_array_equal(bridge.setpoints["cf2"].msg.acc, [0.1, 0.0, 0.0])
    assert wait_until(lambda: (bus.put(keys.cmd("cf3"), Command(target="cf3", command="takeoff")),
                               not bridge.flights["cf3"].commands.empty())[1])
    assert bridge.bad.total == 0
    unknown = State(drone="cf9", tick=4, t=0.4, pos=np.zeros(3), vel=np.zeros(3))
    far = State(drone="cf1", tick=4 + 1_000_000, t=0.4, pos=np.array([0.5, 0.5, 1.0]), vel=np.zeros(3))
    bad = {keys.state_of(unknown): [encode(unknown)], keys.state_of(far): [encode(far)],
           keys.setpoint("cf2"): [b"garbage", encode(st), encode(replace(sp, tick=4 + 1_000_000))],
           keys.setpoint("cf9"): [encode(replace(sp, drone="cf9"))], keys.cmd("cf3"): [b"garbage", encode(Setpoint(drone="cf3", tick=5, t=0.5, acc=np.zeros(3)))],
           keys.state("cf1", "c7_7"): [encode(Setpoint(drone="cf1", tick=5, t=0.5, acc=np.zeros(3)))]}  # wrong kind
    assert len(bad) == 6  # (six keys: none of them replaced another in this dict)
    for key, payloads in bad.items():
        for payload in payloads:
            bus.session.put(key, payload)
    expected = {key: len(payloads) for key, payloads in bad.items()}
    assert wait_until(lambda: dict(bridge.bad.counts) == expected), dict(bridge.bad.counts)
    reasons = bridge.bad.reasons()
    assert reasons[keys.cmd("cf3")] == {MALFORMED: 2}  # a setpoint there: refused by its kind
    assert reasons[keys.setpoint("cf2")] == {MALFORMED: 2, FAR_AHEAD: 1}  # a state there too; a forged tick
    assert reasons[keys.setpoint("cf9")] == {MALFORMED: 1} and bridge.setpoints["cf2"].msg.tick == 4
    assert bridge.states["cf1"].msg.tick == 4 and "cf9" not in bridge.states


def test_an_agent_whose_token_goes_is_gone_and_back_when_it_returns(bridge, bus):
    token = bus.session.liveliness().declare_token(bus.keys.alive("controller", "cf2"))
    token.undeclare()
    assert wait_until(lambda: bridge.controllers_gone == {"cf2"})
    assert not bridge.flights["cf2"].inputs(time.monotonic()).agent_alive
    assert bridge.flights["cf1"].inputs(time.monotonic()).agent_alive
    token = bus.session.liveliness().declare_token(bus.keys.alive("controller", "cf2"))
    assert wait_until(lambda: not bridge.controllers_gone)
    token.undeclare()


def test_an_orchestrator_that_goes_lands_every_drone_once(bridge, bus):
    token = bus.session.liveliness().declare_token(bus.keys.alive("orchestrator", "fly"))
    probe = bus.session.liveliness().declare_token(bus.keys.alive("controller", "probe"))
    probe.undeclare()  # declared after the orchestrator's: once its loss arrived, so did the arrival before it
    assert wait_until(lambda: "probe" in bridge.controllers_gone)
    assert not bridge.stop_requested.is_set() and bus.no_more_events(0.1)  # its arrival changes nothing
    token.undeclare()
    assert bus.event_texts(1) == [("", "orchestrator lost: landing every drone")]
    assert bridge.stop_requested.is_set()
    bridge._on_orchestrator(SimpleNamespace(kind=zenoh.SampleKind.DELETE))  # lost again: already landing
    assert bus.no_more_events()  # said once


# --- what it says -------------------------------------------------------------------------------

def test_link_statistics_go_out_on_each_drones_own_key(bridge, bus):
    got: queue.Queue[str] = queue.Queue()
    sub = bus.session.declare_subscriber(bus.keys.link(), on_zenoh_thread(lambda sample: got.put(str(sample.key_expr))))
    bridge.publish_link_stats()
    assert sorted(got.get(timeout=5.0) for _ in DRONES) == [bus.keys.link(d) for d in DRONES]
    sub.undeclare()


def test_one_pad_for_two_drones_is_refused_too(bus, tmp_path):
    radio = RadioBridge(load_crazyflies(fleet_file(tmp_path / "two.toml", free_udp_ports(2))),
                        BusConfig(hub_port=bus.port), SWARM)
    try:
        radio._on_cmd(Command(target="all", command="land", pos=[1.0, 2.0]), "k")
        assert [queued(radio, d) for d in ("cf1", "cf2")] == [[("all", "land", [])]] * 2
    finally:
        radio.close()


def test_every_drone_keeps_clear_of_the_worlds_cylinders_on_its_way_to_a_pad(bus, tmp_path):
    cylinders = np.array([[1.0, 0.0, 0.2], [2.0, 1.0, 0.3]])
    radio = RadioBridge(load_crazyflies(fleet_file(tmp_path / "crazyflies.toml", free_udp_ports(3))),
                        BusConfig(hub_port=bus.port), SWARM, obstacles=cylinders, clearance=0.25)
    try:
        for flight in radio.flights.values():
            np.testing.assert_array_equal(flight.phases.obstacles, cylinders)
            assert flight.phases.clearance == 0.25 and flight.phases.id == flight.id
    finally:
        radio.close()


def test_without_a_world_a_flight_to_a_pad_has_nothing_to_keep_clear_of(bridge):
    assert all(f.phases.clearance == 0.0 and f.phases.obstacles.shape == (0, 3) for f in bridge.flights.values())


def test_link_statistics_without_links_say_so(bridge, bus):
    bridge.publish_link_stats()
    stats = sorted((bus.links.get(timeout=5.0) for _ in DRONES), key=lambda m: m.drone)
    assert [(s.drone, s.phase, s.connected, s.sent, s.link_quality, s.latency_ms) for s in stats] == [
        (d, "connecting", False, 0, -1.0, -1.0) for d in DRONES]


def test_an_event_names_its_drone_and_the_time_since_the_bridge_started(bridge, bus):
    bridge.event("hello", "cf2")
    event = bus.events.get(timeout=5.0)
    assert (event.source, event.drone, event.what) == ("radio", "cf2", "hello")
    assert 0.0 < event.t <= time.monotonic() - bridge.started


def test_no_drone_answering_ends_the_run_with_code_1_and_says_why_for_each(bridge, bus):
    assert bridge.run() == 1
    events = dict(bus.event_texts(3))
    assert set(events) == set(DRONES)
    assert all(text.startswith(f"lost: {drone} (udp://") for drone, text in events.items()), events  # and why
    assert all(f.phase == "lost" for f in bridge.flights.values())


# --- one drone flown on a real link -------------------------------------------------------------

@pytest.fixture
def emulated(bus, tmp_path):
    """The emulator's cf1 (in this process) on the test's bus, and a bridge driving it, started."""
    (port,) = free_udp_ports(1)
    emulator = Emulator(EmulatorConfig(drones=(DroneSpec("cf1", "cf1", "127.0.0.1", port, (0.0, 0.0)),),
                                       swarm_id=SWARM, bus=BusConfig(hub_port=bus.port),
                                       record=tmp_path / "emulator.jsonl"))
    emulator.start()
    flight = ("connect_timeout = 10.0\ntakeoff_height = 1.0\ntakeoff_duration = 1.0\nland_duration = 1.0\n"
              "estimator_settle = 0.2\nagent_timeout = 0.3\nhover_timeout = 0.6\n")
    text = "[flight]\n" + flight + f'\n[[drone]]\nid = "cf1"\nuri = "udp://127.0.0.1:{port}"\nbody = "cf1"\n'
    (tmp_path / "crazyflies.toml").write_text(text)
    radio = RadioBridge(load_crazyflies(tmp_path / "crazyflies.toml"), BusConfig(hub_port=bus.port), SWARM)
    ended: list[int] = []
    runner = threading.Thread(target=lambda: ended.append(radio.run()), daemon=True)
    runner.start()
    try:
        assert wait_until(lambda: radio.flights["cf1"].phase == "ready", 20.0), radio.flights["cf1"].phase
        yield emulator, radio, ended, runner
    finally:
        radio.request_emergency()
        runner.join(10.0)
        radio.close()
        emulator.close()


@pytest.fixture
def mocap(bus, emulated):
    """The mocap bridge's part, while the test runs: the emulated drone's true position as its State, at 50 Hz."""
    stop = threading.Event()
    thread = stream_mocap(bus, emulated[0], stop)
    yield
    stop.set()
    thread.join(2.0)


def stream_mocap(bus: Bus, emulator: Emulator, stop: threading.Event) -> threading.Thread:
    """The mocap bridge's part: the emulated drone's true position as its State, at 50 Hz."""
    def loop() -> None:
        tick = 0
        while not stop.is_set():
            model = emulator.drones["cf1"].model
            st = State(drone="cf1", tick=tick, t=tick * 0.02, pos=model.pos.copy(), vel=np.zeros(3))
            bus.put(bus.keys.state_of(st), st)
            tick += 1
            stop.wait(0.02)
    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    return thread


def phase_texts(bus: Bus, drone: str, until: str, timeout: float = 15.0) -> list[str]:
    """The drone's event texts, in order, up to the first that starts with ``until``."""
    texts: list[str] = []
    end = time.monotonic() + timeout
    while not (texts and texts[-1].startswith(until)):
        event = bus.events.get(timeout=max(0.01, end - time.monotonic()))
        if event.drone == drone:
            texts.append(event.what)
    return texts


def test_a_drone_takes_off_hovers_without_its_agent_then_lands_and_the_bridge_ends(emulated, mocap, bus):
    emulator, radio, ended, runner = emulated
    bus.put(bus.keys.cmd("all"), Command(target="all", command="takeoff"))
    assert wait_until(lambda: radio.flights["cf1"].phase == "airborne", 15.0), radio.flights["cf1"].phase
    assert emulator.drones["cf1"].model.pos[2] > 0.5
    bus.put(bus.keys.cmd("all"), Command(target="all", command="start"))
    # no agent at the hand-over: it hovers, waiting for one, then lands on its own after the hover timeout
    texts = phase_texts(bus, "cf1", "landed")
    assert texts[-4:-1] == ["airborne", "hovering: waiting for the agent", "landing: hovered without an agent"], texts
    radio.request_stop()
    runner.join(10.0)
    assert ended == [0]
    last = bus.links.get(timeout=5.0)
    while last.phase != "landed":  # the statistics published after the landing (delivered a moment later)
        last = bus.links.get(timeout=5.0)
    assert last.connected and last.sent > 0


def test_a_stop_lands_an_airborne_drone_and_ends_the_bridge(emulated, mocap, bus):
    emulator, radio, ended, runner = emulated
    bus.put(bus.keys.cmd("all"), Command(target="all", command="takeoff"))
    assert wait_until(lambda: radio.flights["cf1"].phase == "airborne", 15.0), radio.flights["cf1"].phase
    radio.request_stop()  # (airborne waits for a start without a time limit: only the stop lands it)
    texts = phase_texts(bus, "cf1", "landed")
    assert texts[-2:] == ["landing: stop command", "landed"], texts  # landed by the stop, not by an error
    runner.join(15.0)
    assert ended == [0] and radio.flights["cf1"].phase == "landed"
    assert emulator.drones["cf1"].model.pos[2] < 0.1


def test_an_emergency_asked_by_signal_stops_the_motors(emulated, mocap, bus):
    emulator, radio, ended, runner = emulated
    bus.put(bus.keys.cmd("all"), Command(target="all", command="takeoff"))
    assert wait_until(lambda: emulator.drones["cf1"].model.pos[2] > 0.3, 15.0)
    radio.request_emergency()  # what a second Ctrl-C does
    assert wait_until(lambda: radio.flights["cf1"].phase == "stopped", 5.0), radio.flights["cf1"].phase
    assert wait_until(lambda: emulator.drones["cf1"].model.locked, 5.0)
    runner.join(10.0)
    assert ended == [0]


def test_an_emergency_over_the_bus_stops_the_motors_at_once(emulated, mocap, bus):
    emulator, radio, ended, runner = emulated
    bus.put(bus.keys.cmd("all"), Command(target="all", command="takeoff"))
    assert wait_until(lambda: emulator.drones["cf1"].model.pos[2] > 0.3, 15.0)
    bus.put(bus.keys.cmd("cf1"), Command(target="cf1", command="emergency"))
    assert wait_until(lambda: radio.flights["cf1"].phase == "stopped", 5.0), radio.flights["cf1"].phase
    assert wait_until(lambda: emulator.drones["cf1"].model.locked, 5.0)  # the firmware's emergency lock


def stream_setpoints(bus: Bus, acc: list[float], stop: threading.Event) -> threading.Thread:
    """An agent's part: cf1's liveliness token and an acceleration setpoint at 10 Hz."""
    def loop() -> None:
        token = bus.session.liveliness().declare_token(bus.keys.alive("controller", "cf1"))
        tick = 0
        while not stop.is_set():
            bus.put(bus.keys.setpoint("cf1"), Setpoint(drone="cf1", tick=tick, t=tick * 0.1, acc=np.array(acc)))
            tick += 1
            stop.wait(0.1)
        token.undeclare()
    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    return thread


def airborne(bus: Bus, radio: RadioBridge) -> None:
    bus.put(bus.keys.cmd("all"), Command(target="all", command="takeoff"))
    assert wait_until(lambda: radio.flights["cf1"].phase == "airborne", 15.0), radio.flights["cf1"].phase


def test_the_agents_setpoints_fly_the_drone_and_their_end_brakes_it(emulated, mocap, bus):
    emulator, radio, ended, runner = emulated
    airborne(bus, radio)
    stop = threading.Event()
    agent = stream_setpoints(bus, [0.4, 0.0, 0.0], stop)
    try:
        bus.put(bus.keys.cmd("all"), Command(target="all", command="start"))
        assert wait_until(lambda: radio.flights["cf1"].phase == "flying", 10.0), radio.flights["cf1"].phase
        x0 = emulator.drones["cf1"].model.pos[0]
        assert wait_until(lambda: emulator.drones["cf1"].model.pos[0] > x0 + 0.1, 10.0)  # along +x, as asked
        assert abs(emulator.drones["cf1"].model.pos[1]) < 0.05
        # The drone's loop runs at the extpos rate (50 Hz): neither spinning nor stalling between updates.
        flight, loops = radio.flights["cf1"], []
        measured = flight.inputs
        flight.inputs = lambda now: (loops.append(now), measured(now))[1]
        time.sleep(1.0)  # (a window to count in, not a wait for something)
        flight.inputs = measured
        assert 0.3 * 50 <= len(loops) / (loops[-1] - loops[0]) <= 3 * 50, len(loops)
    finally:
        stop.set()
        agent.join(2.0)
    texts = phase_texts(bus, "cf1", "hovering")  # up to the hover that waits for the agent
    while texts[-1] != "hovering":  # the agent gone: it brakes, then hovers (a braking mid-flight, a
        texts += phase_texts(bus, "cf1", "hovering")  # setpoint late on a loaded machine, flies on)
    assert "flying" in texts and texts[-2:] == ["braking: agent silent or setpoints stale", "hovering"], texts


def test_a_lost_link_is_reported_and_an_emergency_then_sends_nothing(emulated, mocap, bus):
    emulator, radio, ended, runner = emulated
    airborne(bus, radio)
    emulator.close()  # the drone is gone: its radio stops answering
    assert wait_until(lambda: radio.flights["cf1"].phase == "lost", 15.0), radio.flights["cf1"].phase
    assert phase_texts(bus, "cf1", "lost")[-1].startswith("lost: ")
    last = bus.links.get(timeout=5.0)
    while last.phase != "lost":
        last = bus.links.get(timeout=5.0)
    assert not last.connected
    sent: list[str] = []
    radio.flights["cf1"].link.emergency_stop = lambda: sent.append("emergency")  # what would go out on it
    radio.emergency([radio.flights["cf1"]])  # (what an emergency command does, here in the test's thread)
    assert sent == [] and radio.flights["cf1"].phase == "lost"  # no link to send it on: nothing tried


def test_an_error_in_a_drones_loop_is_reported_and_the_drone_lands(emulated, mocap, bus):
    emulator, radio, ended, runner = emulated
    airborne(bus, radio)

    def jammed(*args) -> None:
        raise RuntimeError("radio jammed")

    link = radio.flights["cf1"].link
    link.send_full_state = jammed  # the next setpoint to the drone raises in its loop
    bus.put(bus.keys.cmd("all"), Command(target="all", command="start"))
    texts = phase_texts(bus, "cf1", "landed")
    assert "error: RuntimeError: radio jammed" in texts, texts
    assert texts[texts.index("error: RuntimeError: radio jammed") + 1] == "landing: after an error", texts
    assert wait_until(lambda: emulator.drones["cf1"].model.pos[2] < 0.1, 5.0)


def test_the_bridge_declares_itself_alive_once_its_links_are_up_and_not_after(emulated, bus):
    emulator, radio, ended, runner = emulated
    alive = lambda: [str(r.ok.key_expr) for r in bus.session.liveliness().get(bus.keys.alive("radio", "**"))]
    assert wait_until(lambda: alive() == [bus.keys.alive("radio", "bridge")], 5.0), alive()
    radio.request_stop()
    runner.join(10.0)
    radio.close()
    assert wait_until(lambda: alive() == [], 5.0), alive()


def test_a_link_whose_driver_cflib_dropped_without_a_word_is_lost_but_not_once_closed():
    from radio_bridge.link import CrazyflieLink

    link = CrazyflieLink("cf1", "udp://127.0.0.1:1")
    assert not link.is_lost  # never connected: a failure to connect is connect()'s to report
    link.connected.set()
    link.cf.link = None  # what cflib's error callback does first, before the callbacks that can raise
    assert link.is_lost
    link.close()
    assert not link.is_lost  # closed by us: not a loss


def test_a_disconnect_while_a_send_holds_cflibs_lock_does_not_wait_for_the_ping_thread():
    """A send that fails raises cflib's link error under its send lock, and the disconnect then
    stops the link statistics. cflib's own way joins its ping thread, which waits on that lock:
    a deadlock (it hung a CI run). Here the real ping thread is blocked on the held lock, as it was
    there, and the disconnect still returns; once the lock is free the ping thread ends."""
    from radio_bridge.link import CrazyflieLink

    link = CrazyflieLink("cf1", "udp://127.0.0.1:1")
    cf = link.cf
    assert not any(getattr(cb, "__name__", "") == "<lambda>" and "link_statistics" in cb.__code__.co_names
                   for cb in cf.disconnected.callbacks)  # cflib's joining callback is gone
    returned, pinging = threading.Event(), threading.Event()
    send = cf.send_packet

    def noted_send(packet, *args, **kwargs):  # the ping thread's way into the lock
        pinging.set()
        return send(packet, *args, **kwargs)

    cf.send_packet = noted_send
    with cf._send_lock:  # the failing send's thread holds it
        cf.link_statistics.start()  # the ping thread pings at once: it blocks on the lock
        pinger = cf.link_statistics.latency._ping_thread_instance
        assert wait_until(pinging.is_set, 5.0)  # inside its ping: it cannot end without the lock
        caller = threading.Thread(target=lambda: (cf.disconnected.call(link.uri), returned.set()), daemon=True)
        caller.start()
        assert wait_until(returned.is_set, 5.0)  # cflib's callback would wait forever here
    assert wait_until(lambda: not pinger.is_alive(), 5.0)
    link.close()
