"""``swarm radio``: the agents' acceleration setpoints to real Crazyflies, through cflib.

One cflib link per drone (several radios allowed), each driven by its own thread, so that a
congested link delays only its own drone. Each drone's mocap position goes to it as ``extpos``
(its Kalman filter fuses it); the agents' accelerations are integrated into full-state
setpoints (swarm_common/setpoints.py) and streamed at a fixed rate, so the firmware's
commander watchdog (level after 0.5 s without setpoints, motors cut after 2 s) never fires
while the bridge lives.

Each drone's phases and watchdogs (take-off to landing, braking and hovering when its agent
goes silent, landing on lost mocap or outside the geofence) are ``radio_bridge/phases.py``, a
plain object this bridge feeds with what arrives (commands from ``swarm radio
takeoff|start|land|stop``, mocap states, setpoints, liveliness) and whose decisions it carries
out on the link. A lost link is reported and the other drones fly on. Emergency stops go out
from threads of their own, never queued behind a drone's loop.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor
import numpy as np
import zenoh

from radio_bridge.link import CrazyflieLink, LinkError
from radio_bridge.phases import FINAL, Action, DronePhases, Inputs, Received
from swarm_common.fleet import Crazyflies, Drone
from swarm_common.bus import BadMessages, BusConfig, TickOrder, open_session, subscribe, watch_liveliness
from swarm_common.wire import SIM_COMMANDS, Command, Event, Keys, LinkStats, Sequencer, Setpoint, State, encode

log = logging.getLogger("swarm.radio")
# The shortest control period a fleet flies, s: bounds how far ahead a state's or setpoint's tick may be.
TICK_DT = 0.01


class DroneFlight:
    """One drone's thread: feeds its ``DronePhases`` the latest inputs and carries out the decisions."""

    def __init__(self, drone: Drone, bridge: "RadioBridge") -> None:
        self.drone = drone
        self.id = drone.id
        self.bridge = bridge
        self.flight = bridge.config.flight
        self.link: CrazyflieLink | None = None
        self.lock = threading.RLock()  # the phase machine; held by the loop and by emergency stops
        self.commands: queue.SimpleQueue[Command] = queue.SimpleQueue()
        self.phases = DronePhases(drone.id, self.flight, time.monotonic(), act=self._carry_out,
                                  clock=time.monotonic, obstacles=bridge.obstacles, clearance=bridge.clearance)

    @property
    def phase(self) -> str:
        return self.phases.phase

    def inputs(self, now: float) -> Inputs:
        """What this thread knows now: the newest mocap state and setpoint, liveness, the link."""
        link = self.link
        lost = (link.error or "link lost") if link is not None and link.is_lost else None
        return Inputs(now, self.bridge.states.get(self.id), self.bridge.setpoints.get(self.id),
                      self.id not in self.bridge.controllers_gone, lost)

    def _carry_out(self, action: Action) -> None:
        """A decision of the phase machine, as it is made: an event to the bus, or a link call."""
        if action.name == "event":
            self.bridge.event(action.args[0], self.id)
        else:
            getattr(self.link, action.name)(*action.args)

    def connected(self, link: CrazyflieLink) -> None:
        self.link = link
        with self.lock:
            self.phases.connected(time.monotonic())

    def connect_failed(self, why: str) -> None:
        with self.lock:
            self.phases.connect_failed(why, time.monotonic())

    def emergency(self) -> None:
        """Motors off at once: the packets go out first (from the caller's thread), then the phase."""
        if self.link is None or not self.phases.can_emergency_stop():
            return
        try:
            self.link.emergency_stop()
        finally:
            with self.lock:
                self.phases.emergency_sent(time.monotonic())

    def run(self) -> None:
        """Until the bridge closes: commands, then one update, at the extpos rate."""
        period = 1.0 / self.flight.extpos_rate
        next_loop = time.monotonic()
        while not self.bridge.closing.is_set():
            now = time.monotonic()
            with self.lock:
                try:
                    while not self.commands.empty():
                        self.phases.command(self.commands.get_nowait(), self.inputs(now))
                    self.phases.update(self.inputs(now))
                except Exception as exc:  # one drone's failure must not take the others down
                    log.exception("%s: %s", self.id, exc)  # pragma: no mutate
                    self.bridge.event(f"error: {type(exc).__name__}: {exc}", self.id)
                    self._land_after_error()
            next_loop = max(next_loop + period, time.monotonic())  # no catch-up burst after a stall
            self.bridge.closing.wait(max(0.0, next_loop - time.monotonic()))

    def _land_after_error(self) -> None:
        try:
            self.phases.after_error(time.monotonic())
        except Exception as exc:
            log.error("%s: cannot land after an error: %s", self.id, exc)  # pragma: no mutate


class RadioBridge:
    def __init__(self, config: Crazyflies, bus: BusConfig, swarm_id: str, obstacles: np.ndarray | None = None,
                 clearance: float = 0.0) -> None:
        """``obstacles`` (x, y, r) of the world and ``clearance`` (m): what a flight to a pad keeps clear of."""
        import cflib.crtp

        cflib.crtp.init_drivers()
        self.config = config
        self.obstacles, self.clearance = obstacles, clearance
        self.keys = Keys(swarm_id)
        self.flights = {d.id: DroneFlight(d, self) for d in config.drone}
        self.states: dict[str, Received] = {}
        self.setpoints: dict[str, Received] = {}
        self.controllers_gone: set[str] = set()
        self.stop_requested = threading.Event()
        self.emergency_requested = threading.Event()  # set from signal handlers: no I/O there
        self.wake = threading.Event()  # the main loop's: a stop or an emergency was requested
        self.closing = threading.Event()
        self.started = time.monotonic()
        self.bad = BadMessages("radio-bridge")  # pragma: no mutate
        self.seq = Sequencer()
        self.session = open_session(bus)
        known = set(self.flights)
        order = TickOrder(TICK_DT)  # newest first; forged far-future ticks dropped
        self._subs = [
            subscribe(self.session, self.keys.state(), State, self._on_state, self.bad, known, order=order),
            subscribe(self.session, self.keys.setpoint(), Setpoint, self._on_setpoint, self.bad, known, order=order),
            subscribe(self.session, self.keys.cmd("**"), Command, self._on_cmd, self.bad),
            watch_liveliness(self.session, self.keys.alive("controller"), self._on_alive),
            watch_liveliness(self.session, self.keys.alive("orchestrator"), self._on_orchestrator),
        ]
        self.token = None
        self.threads: list[threading.Thread] = []

    # --- bus ----------------------------------------------------------------------------
    def event(self, what: str, drone: str = "") -> None:
        t = time.monotonic() - self.started
        log.info("t=%.2f %s %s", t, drone, what)  # pragma: no mutate
        self.session.put(self.keys.event("radio"), encode(self.seq.stamp(Event(source="radio", what=what, drone=drone, t=t))))

    def _on_state(self, msg: State, key: str) -> None:
        self.states[msg.drone] = Received(msg, time.monotonic())

    def _on_setpoint(self, msg: Setpoint, key: str) -> None:
        self.setpoints[msg.drone] = Received(msg, time.monotonic())

    def _on_alive(self, sample: zenoh.Sample) -> None:
        drone = str(sample.key_expr).rsplit("/", 1)[-1]
        (self.controllers_gone.discard if sample.kind == zenoh.SampleKind.PUT else self.controllers_gone.add)(drone)

    def _on_orchestrator(self, sample: zenoh.Sample) -> None:
        """The ``swarm fly`` that started this flight is gone (killed, crashed): land every drone."""
        if sample.kind == zenoh.SampleKind.DELETE and not self.stop_requested.is_set():
            self.request_stop()  # first the landing, then the word of it
            self.event("orchestrator lost: landing every drone")

    def _on_cmd(self, msg: Command, key: str) -> None:
        """Commands are queued to each drone's thread; emergency stops go out at once. ``resume``
        and ``writeoff`` are the simulator's (lockstep holds), not a drone's."""
        if msg.command in SIM_COMMANDS:
            return
        if msg.target == "all":
            targets = list(self.flights.values())
        elif msg.target in self.flights:
            targets = [self.flights[msg.target]]
        else:
            self.event(f"{msg.command} refused: unknown drone {msg.target!r}")
            return
        if msg.command == "emergency":
            self.emergency(targets)
            return
        if msg.pos and len(targets) > 1:
            self.event(f"{msg.command} to one pad for every drone refused: landing each where it is")
            msg.pos = []
        for flight in targets:
            flight.commands.put(msg)
        if msg.command == "stop" and msg.target == "all":
            self.request_stop()

    def emergency(self, targets: list[DroneFlight]) -> None:
        """Every target's stop in parallel, each from a thread of its own."""
        threads = [threading.Thread(target=f.emergency, name=f"estop-{f.id}", daemon=True)  # pragma: no mutate
                   for f in targets]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(5.0)

    # --- life cycle -------------------------------------------------------------------------
    def connect(self) -> int:
        """Open and configure every link in parallel; returns how many drones are ready."""
        def one(flight: DroneFlight) -> None:
            link = CrazyflieLink(flight.id, flight.drone.uri)
            try:
                link.connect(self.config.flight.connect_timeout)
                link.configure()
            except LinkError as exc:
                flight.connect_failed(str(exc))
                return
            flight.connected(link)

        with ThreadPoolExecutor(max_workers=len(self.flights)) as pool:
            list(pool.map(one, self.flights.values()))
        ready = sum(f.phase == "ready" for f in self.flights.values())
        self.token = self.session.liveliness().declare_token(self.keys.alive("radio", "bridge"))
        return ready

    def publish_link_stats(self) -> None:
        for flight in self.flights.values():
            link = flight.link
            msg = LinkStats(drone=flight.id, phase=flight.phase, connected=link is not None and not link.is_lost,
                            sent=link.sent if link else 0, link_quality=link.link_quality if link else -1.0,
                            latency_ms=link.latency_ms if link else -1.0)
            self.session.put(self.keys.link(flight.id), encode(self.seq.stamp(msg)))

    def run(self) -> int:
        """Drive every drone until a stop (command or ``request_stop``) has them all on the ground."""
        if self.connect() == 0:
            log.error("no Crazyflie connected; see the events above")  # pragma: no mutate
            return 1
        self.threads = [threading.Thread(target=f.run, name=f"drone-{f.id}", daemon=True)  # pragma: no mutate
                        for f in self.flights.values() if f.link is not None]
        for thread in self.threads:
            thread.start()
        while True:
            if self.emergency_requested.is_set():
                self.emergency_requested.clear()
                self.emergency(list(self.flights.values()))
            if self.stop_requested.is_set():
                for flight in self.flights.values():
                    flight.commands.put(Command(target=flight.id, command="stop"))
                if all(f.phase in FINAL for f in self.flights.values()):
                    break
            self.publish_link_stats()
            self.wake.wait(0.2 if self.stop_requested.is_set() else 1.0)
            self.wake.clear()
        self.publish_link_stats()
        return 0

    def request_stop(self) -> None:
        """Land every airborne drone, then end ``run`` (SIGINT, SIGTERM). Safe from a signal handler."""
        self.stop_requested.set()
        self.wake.set()

    def request_emergency(self) -> None:
        """Every motor off, from the bridge's own thread (a second SIGINT). Safe from a signal handler."""
        self.emergency_requested.set()
        self.request_stop()

    def close(self) -> None:
        """End every drone's thread, close the links, leave the bus. Safe to call twice."""
        self.closing.set()
        for thread in self.threads:
            thread.join(5.0)
        for flight in self.flights.values():
            if flight.link is not None:
                flight.link.close()
        if self.token is not None:
            self.token.undeclare()
            self.token = None
        self.session.close()
