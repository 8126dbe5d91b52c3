"""``swarm radio``: the agents' acceleration setpoints to real Crazyflies, through cflib.

One cflib link per drone (several radios allowed), each driven by its own thread, so that a
congested link delays only its own drone. Each drone's mocap position goes to it as ``extpos``
(its Kalman filter fuses it); the agents' accelerations are integrated into full-state
setpoints (radio_bridge/setpoints.py) and streamed at a fixed rate, so the firmware's
commander watchdog (level after 0.5 s without setpoints, motors cut after 2 s) never fires
while the bridge lives.

Phases per drone, on command from the bus (``swarm radio takeoff|start|land|stop``)::

    connecting -> ready -> arming -> taking-off -> airborne -> flying <-> braking -> hovering
                                                    -> [to-pad ->] landing -> landed
    (any) --emergency--> stopped          link lost --> lost

Watchdogs: no fresh setpoint (or the agent's liveliness token gone) -> brake, then hover;
hovering longer than ``hover_timeout`` -> land; no mocap for ``mocap_timeout`` -> land; out
of the ``geofence`` -> land; a lost link is reported and the other drones fly on. Emergency
stops go out from threads of their own, never queued behind a drone's loop.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import zenoh

from swarm_common.fleet import Crazyflies, Drone
from radio_bridge.link import CrazyflieLink, LinkError
from radio_bridge.setpoints import SetpointIntegrator
from swarm_common.bus import BadMessages, BusConfig, open_session, subscribe
from swarm_common.wire import Command, Event, Keys, LinkStats, Sequencer, Setpoint, State, encode

log = logging.getLogger("swarm.radio")

PHASES = ("connecting", "ready", "arming", "taking-off", "airborne", "flying", "braking", "hovering", "to-pad",
          "landing", "landed", "stopped", "lost")
AIRBORNE = ("taking-off", "airborne", "flying", "braking", "hovering", "to-pad")
DRIVEN = ("flying", "braking", "hovering")  # the bridge streams low-level setpoints
FINAL = ("ready", "landed", "stopped", "lost")  # nothing left to do for this drone
LANDED_HEIGHT = 0.1  # m above the landing height: on the ground, motors may stop
LANDING_SETTLE = 0.3  # s after the landing duration before the motors stop (the trajectory has ended)
LANDING_GRACE = 2.0  # s after the landing duration: motors stop whatever the mocap says


@dataclass
class Received:
    """A bus message with the wall-clock time it arrived here."""

    msg: State | Setpoint
    at: float


class DroneFlight:
    """One drone's phase, watchdogs and setpoint reference, driven by its own thread."""

    def __init__(self, drone: Drone, bridge: "RadioBridge") -> None:
        self.drone = drone
        self.id = drone.id
        self.bridge = bridge
        self.flight = bridge.config.flight
        self.link: CrazyflieLink | None = None
        self.lock = threading.RLock()  # phase and reference; held by the loop and by commands
        self.commands: queue.SimpleQueue[Command] = queue.SimpleQueue()
        self.phase = "connecting"
        self.since = time.monotonic()
        self.integrator = SetpointIntegrator(self.flight)
        self.ref_time = 0.0  # the time the integrator's reference stands at
        self.next_setpoint = 0.0
        self.applied_tick = -1
        self.last_position: State | None = None  # the last mocap state sent as extpos
        self.positions_since: float | None = None  # extpos streaming without a gap since then
        self.start_when_airborne = False
        self.pad_time = 0.0

    def enter(self, phase: str, why: str = "") -> None:
        """Change phase; the event says ``phase`` or ``phase: why`` (other radio events never start with a phase)."""
        if phase != self.phase:
            self.phase, self.since = phase, time.monotonic()
            self.bridge.event(phase if not why else f"{phase}: {why}", self.id)

    # --- checks on the latest inputs ---------------------------------------------------
    def mocap(self, now: float) -> State | None:
        got = self.bridge.states.get(self.id)
        return got.msg if got is not None and now - got.at <= self.flight.mocap_timeout else None

    def agent_setpoint(self, now: float) -> Setpoint | None:
        got = self.bridge.setpoints.get(self.id)
        fresh = got is not None and now - got.at <= self.flight.agent_timeout
        return got.msg if fresh and self.id not in self.bridge.controllers_gone else None

    # --- commands (run by this drone's thread) -------------------------------------------
    def handle(self, cmd: Command, now: float) -> None:
        if cmd.command == "takeoff":
            self.takeoff(now)
        elif cmd.command == "start":
            self.start(now)
        else:  # land, stop (end of the flight)
            self.land(f"{cmd.command} command", cmd.pos or None, now)

    def takeoff(self, now: float) -> None:
        """Reset the estimator at the mocap position; take off once it has had positions a while."""
        if self.phase != "ready":
            return
        state = self.mocap(now)
        if state is None:
            self.bridge.event("takeoff refused: no mocap position", self.id)
            return
        self.link.reset_estimator(state.pos)
        self.positions_since = now
        self.enter("arming", "estimator reset at the mocap position")

    def start(self, now: float) -> None:
        if self.phase in ("arming", "taking-off"):
            self.start_when_airborne = True
        elif self.phase == "airborne":
            self._hand_over(now)

    def land(self, why: str = "", pad: list[float] | None = None, now: float | None = None) -> None:
        """Land where it is, or (``pad`` [x, y]) fly there at its altitude first (high-level go_to).

        A drone already on its way to a pad keeps going; ``touch_down`` lands it in place.
        """
        if self.phase == "arming":
            self.enter("ready", why)
            return
        if self.phase not in AIRBORNE or self.phase == "to-pad":
            return
        state = self.mocap(time.monotonic() if now is None else now)
        if pad and state is not None:
            self.link.hand_back()
            target = np.array([pad[0], pad[1], state.pos[2]])
            self.pad_time = max(1.0, float(np.linalg.norm(target - state.pos)) / self.flight.pad_speed)
            self.link.go_to(target, self.pad_time)
            self.enter("to-pad", why)
        else:
            self.touch_down(why)

    def touch_down(self, why: str = "") -> None:
        """Land in place now (high-level commander)."""
        if self.phase in AIRBORNE:
            self.link.hand_back()
            self.link.land(self.flight.land_height, self.flight.land_duration)
            self.enter("landing", why)

    def emergency(self) -> None:
        """Motors off at once: the packets go out first (from the caller's thread), then the phase."""
        if self.link is None or self.phase in ("lost", "connecting"):
            return
        try:
            self.link.emergency_stop()
        finally:
            with self.lock:
                self.enter("stopped", "emergency stop")

    def _hand_over(self, now: float) -> None:
        state = self.mocap(now)
        if state is None:
            self.touch_down("no mocap at hand-over")
            return
        self.integrator.anchor(state.pos, state.vel)
        self.integrator.hold()
        self.ref_time = self.next_setpoint = now
        self.enter("hovering", "waiting for the agent")

    # --- the drone's loop ----------------------------------------------------------------
    def run(self) -> None:
        """Until the bridge closes: commands, then one update, at the extpos rate."""
        period = 1.0 / self.flight.extpos_rate
        next_loop = time.monotonic()
        while not self.bridge.closing.is_set():
            now = time.monotonic()
            with self.lock:
                try:
                    while not self.commands.empty():
                        self.handle(self.commands.get_nowait(), now)
                    self.update(now)
                except Exception as exc:  # one drone's failure must not take the others down
                    log.exception("%s: %s", self.id, exc)
                    self.bridge.event(f"error: {type(exc).__name__}: {exc}", self.id)
                    self._land_after_error()
            next_loop = max(next_loop + period, time.monotonic())  # no catch-up burst after a stall
            self.bridge.closing.wait(max(0.0, next_loop - time.monotonic()))

    def _land_after_error(self) -> None:
        try:
            self.touch_down("after an error")
        except Exception as exc:
            log.error("%s: cannot land after an error: %s", self.id, exc)

    def update(self, now: float) -> None:
        if self.link is None or self.phase in ("connecting", "lost", "stopped"):
            return
        if self.link.lost.is_set():
            self.enter("lost", self.link.error or "link lost")
            return
        state = self.mocap(now)
        if state is not None:
            if state is not self.last_position:  # a new mocap sample: to the on-board estimator
                self.link.send_position(state.pos)
                self.last_position = state
            if self.phase in AIRBORNE and self.flight.outside_geofence(state.pos):
                self.touch_down("left the geofence")
        else:
            self.positions_since = None
            if self.phase in AIRBORNE:
                self.touch_down("mocap lost")
            elif self.phase == "arming":
                self.enter("ready", "mocap lost before take-off")
        if self.phase == "arming" and self.positions_since is not None \
                and now - self.positions_since >= self.flight.estimator_settle:
            self.link.takeoff(self.flight.takeoff_height, self.flight.takeoff_duration)
            self.enter("taking-off")
        elif self.phase == "taking-off" and now - self.since >= self.flight.takeoff_duration:
            self.enter("airborne")
            if self.start_when_airborne:
                self._hand_over(now)
        elif self.phase == "to-pad" and now - self.since >= self.pad_time:
            self.touch_down("over the pad")
        elif self.phase == "landing" and now - self.since >= self.flight.land_duration + LANDING_SETTLE:
            down = state is not None and state.pos[2] <= self.flight.land_height + LANDED_HEIGHT
            if down or now - self.since >= self.flight.land_duration + LANDING_GRACE:
                self.link.motors_off()
                self.enter("landed", "" if down else "motors off after the grace time")
        if self.phase in DRIVEN:
            self._drive(now, state)

    def _drive(self, now: float, state: State | None) -> None:
        setpoint = self.agent_setpoint(now)
        if setpoint is not None and state is not None:
            if self.phase != "flying":
                self.enter("flying")
            if setpoint.tick != self.applied_tick:  # a new acceleration acts on the drone as it is now
                self.applied_tick = setpoint.tick
                self.integrator.anchor(state.pos, state.vel)
                self.integrator.command(setpoint.acc)
                self.ref_time = now
        elif self.phase == "flying":
            self.enter("braking", "agent silent or setpoints stale")
        step = min(now - self.ref_time, 2.0 / self.flight.setpoint_rate)  # a stall never jumps the reference
        if self.phase == "braking" and self.integrator.brake(max(step, 1e-3)):
            self.enter("hovering")
        if self.phase == "hovering":
            self.integrator.hold()
            if now - self.since >= self.flight.hover_timeout:
                self.land("hovered without an agent")
                return
        if now >= self.next_setpoint:
            ref = self.integrator.step(step)
            self.ref_time = now
            self.link.send_full_state(ref.pos, ref.vel, ref.acc)
            self.next_setpoint = max(self.next_setpoint + 1.0 / self.flight.setpoint_rate, now)


class RadioBridge:
    def __init__(self, config: Crazyflies, bus: BusConfig, swarm_id: str) -> None:
        import cflib.crtp

        cflib.crtp.init_drivers()
        self.config = config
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
        self.bad = BadMessages("radio-bridge")
        self.seq = Sequencer()
        self.session = open_session(bus)
        known = set(self.flights)
        self._subs = [
            subscribe(self.session, self.keys.state(), State, self._on_state, self.bad, known),
            subscribe(self.session, self.keys.setpoint(), Setpoint, self._on_setpoint, self.bad, known),
            subscribe(self.session, self.keys.cmd("**"), Command, self._on_cmd, self.bad),
            self.session.liveliness().declare_subscriber(self.keys.alive("controller"), self._on_alive,
                                                         history=True),
            self.session.liveliness().declare_subscriber(self.keys.alive("orchestrator"), self._on_orchestrator,
                                                         history=True),
        ]
        self.token = None
        self.threads: list[threading.Thread] = []

    # --- bus ----------------------------------------------------------------------------
    def event(self, what: str, drone: str = "") -> None:
        t = time.monotonic() - self.started
        log.info("t=%.2f %s %s", t, drone, what)
        self.session.put(self.keys.event(), encode(self.seq.stamp(Event(source="radio", what=what, drone=drone, t=t))))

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
            self.event("orchestrator lost: landing every drone")
            self.request_stop()

    def _on_cmd(self, msg: Command, key: str) -> None:
        """Commands are queued to each drone's thread; emergency stops go out at once."""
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
        threads = [threading.Thread(target=f.emergency, name=f"estop-{f.id}", daemon=True) for f in targets]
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
                flight.enter("lost", str(exc))
                return
            flight.link = link
            flight.enter("ready")

        with ThreadPoolExecutor(max_workers=len(self.flights)) as pool:
            list(pool.map(one, self.flights.values()))
        ready = sum(f.phase == "ready" for f in self.flights.values())
        self.token = self.session.liveliness().declare_token(self.keys.alive("radio", "bridge"))
        return ready

    def publish_link_stats(self) -> None:
        for flight in self.flights.values():
            link = flight.link
            msg = LinkStats(drone=flight.id, phase=flight.phase, connected=link is not None and not link.lost.is_set(),
                            sent=link.sent if link else 0, link_quality=link.link_quality if link else -1.0,
                            latency_ms=link.latency_ms if link else -1.0)
            self.session.put(self.keys.link(flight.id), encode(self.seq.stamp(msg)))

    def run(self) -> int:
        """Drive every drone until a stop (command or ``request_stop``) has them all on the ground."""
        if self.connect() == 0:
            log.error("no Crazyflie connected; see the events above")
            return 1
        self.threads = [threading.Thread(target=f.run, name=f"drone-{f.id}", daemon=True)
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
        self.closing.set()
        for thread in self.threads:
            thread.join(5.0)
        for flight in self.flights.values():
            if flight.link is not None:
                flight.link.close()
        if self.token is not None:
            self.token.undeclare()
        self.session.close()
