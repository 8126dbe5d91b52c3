"""``swarm radio``: the agents' acceleration setpoints to real Crazyflies, through cflib.

One cflib link per drone (several radios allowed). Each drone's mocap position goes to it as
``extpos`` (its Kalman filter fuses it); the agents' accelerations are integrated into
full-state setpoints (radio_bridge/setpoints.py) and streamed at a fixed rate, so the
firmware's commander watchdog (level after 0.5 s without setpoints, motors cut after 2 s)
never fires while the bridge lives.

Phases per drone, on command from the bus (``swarm radio takeoff|start|land|stop``)::

    connecting -> ready -> taking-off -> airborne -> flying <-> braking -> hovering
                                -> [to-pad ->] landing -> landed
                                  (any) --emergency--> stopped        link lost --> lost

Watchdogs: no fresh setpoint (or the agent's liveliness token gone) -> brake, then hover;
hovering longer than ``hover_timeout`` -> land; no mocap for ``mocap_timeout`` -> land; out
of the ``geofence`` -> land; a lost link is reported and the other drones fly on.
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import zenoh

from radio_bridge.config import Crazyflies, Drone
from radio_bridge.link import CrazyflieLink, LinkError
from radio_bridge.setpoints import SetpointIntegrator
from swarm_common.bus import BadMessages, BusConfig, open_session, subscribe
from swarm_common.wire import Command, Event, Keys, LinkStats, Sequencer, Setpoint, State, encode

log = logging.getLogger("swarm.radio")

AIRBORNE = ("taking-off", "airborne", "flying", "braking", "hovering", "to-pad")
DRIVEN = ("flying", "braking", "hovering")  # the bridge streams low-level setpoints
FINAL = ("ready", "landed", "stopped", "lost")  # nothing left to do for this drone


@dataclass
class Received:
    """A bus message with the wall-clock time it arrived here."""

    msg: State | Setpoint
    at: float


class DroneFlight:
    """One drone's phase, watchdogs and setpoint reference; driven by the bridge's loop."""

    def __init__(self, drone: Drone, bridge: "RadioBridge") -> None:
        self.drone = drone
        self.id = drone.id
        self.bridge = bridge
        self.flight = bridge.config.flight
        self.link: CrazyflieLink | None = None
        self.phase = "connecting"
        self.since = time.monotonic()
        self.integrator = SetpointIntegrator(self.flight)
        self.last_sent = 0.0
        self.applied_tick = -1
        self.start_when_airborne = False
        self.pad_time = 0.0

    def enter(self, phase: str, why: str = "") -> None:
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

    # --- commands ----------------------------------------------------------------------
    def takeoff(self, now: float) -> None:
        if self.phase != "ready":
            return
        if self.mocap(now) is None:
            self.bridge.event("takeoff refused: no mocap position", self.id)
            return
        self.link.takeoff(self.flight.takeoff_height, self.flight.takeoff_duration)
        self.enter("taking-off")

    def start(self, now: float) -> None:
        if self.phase == "taking-off":
            self.start_when_airborne = True
        elif self.phase == "airborne":
            self._hand_over(now)

    def land(self, why: str = "", pad: list[float] | None = None, now: float | None = None) -> None:
        """Land where it is, or (``pad`` [x, y]) fly there at its altitude first (high-level go_to).

        A drone already on its way to a pad keeps going; ``touch_down`` lands it in place.
        """
        if self.phase not in AIRBORNE or self.phase == "to-pad":
            return
        self.link.hand_back()
        state = self.mocap(time.monotonic() if now is None else now)
        if pad and state is not None:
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
        """Motors off at once: the packets go out first, from the caller's thread, then the phase."""
        if self.link is not None and self.phase not in ("lost", "connecting"):
            self.link.emergency_stop()
            with self.bridge.lock:
                self.enter("stopped", "emergency stop")

    def _hand_over(self, now: float) -> None:
        state = self.mocap(now)
        if state is None:
            self.land("no mocap at hand-over")
            return
        self.integrator.anchor(state.pos, state.vel)
        self.integrator.hold()
        self.last_sent = now
        self.enter("hovering", "waiting for the agent")

    # --- one loop iteration ---------------------------------------------------------------
    def update(self, now: float) -> None:
        if self.link is None or self.phase in ("connecting", "lost", "stopped"):
            return
        if self.link.lost.is_set():
            self.enter("lost", self.link.error or "link lost")
            return
        state = self.mocap(now)
        if state is not None:
            self.link.send_position(state.pos)
            if self.phase in AIRBORNE and self.flight.outside_geofence(state.pos):
                self.touch_down("left the geofence")
        elif self.phase in AIRBORNE:
            self.touch_down("mocap lost")
        if self.phase == "taking-off" and now - self.since >= self.flight.takeoff_duration:
            self.enter("airborne")
            if self.start_when_airborne:
                self._hand_over(now)
        elif self.phase == "to-pad" and now - self.since >= self.pad_time:
            self.touch_down("over the pad")
        elif self.phase == "landing" and now - self.since >= self.flight.land_duration:
            self.link.motors_off()
            self.enter("landed")
        if self.phase in DRIVEN:
            self._drive(now, state)

    def _drive(self, now: float, state: State | None) -> None:
        setpoint = self.agent_setpoint(now)
        dt = now - self.last_sent
        if setpoint is not None and state is not None:
            if self.phase != "flying":
                self.enter("flying")
            if setpoint.tick != self.applied_tick:
                self.applied_tick = setpoint.tick
                self.integrator.anchor(state.pos, state.vel)
                self.integrator.command(setpoint.acc)
        elif self.phase == "flying":
            self.enter("braking", "agent silent or setpoints stale")
        if self.phase == "braking" and self.integrator.brake(max(dt, 1e-3)):
            self.enter("hovering")
        if self.phase == "hovering":
            self.integrator.hold()
            if now - self.since >= self.flight.hover_timeout:
                self.land("hovered without an agent")
                return
        if dt >= 1.0 / self.flight.setpoint_rate:
            ref = self.integrator.step(dt)
            self.link.send_full_state(ref.pos, ref.vel, ref.acc)
            self.last_sent = now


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
        self.lock = threading.RLock()
        self.stop_requested = threading.Event()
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
        ]
        self.token = None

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
        with self.lock:
            (self.controllers_gone.discard if sample.kind == zenoh.SampleKind.PUT else self.controllers_gone.add)(drone)

    def _on_cmd(self, msg: Command, key: str) -> None:
        if msg.target == "all":
            targets = list(self.flights.values())
        else:
            targets = [self.flights[msg.target]] if msg.target in self.flights else []
        if msg.command == "emergency":
            for flight in targets:
                flight.emergency()
            return
        now = time.monotonic()
        with self.lock:
            for flight in targets:
                if msg.command == "takeoff":
                    flight.takeoff(now)
                elif msg.command == "start":
                    flight.start(now)
                else:  # land, stop (end of the flight)
                    flight.land(f"{msg.command} command", msg.pos or None, now)
            if msg.command == "stop" and msg.target == "all":
                self.stop_requested.set()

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
        """Stream until a stop command (or ``request_stop``) has every drone on the ground."""
        if self.connect() == 0:
            log.error("no Crazyflie connected; see the events above")
            return 1
        period = 1.0 / self.config.flight.extpos_rate
        next_loop, next_stats = time.monotonic(), 0.0
        while True:
            now = time.monotonic()
            with self.lock:
                for flight in self.flights.values():
                    flight.update(now)
                if self.stop_requested.is_set():
                    for flight in self.flights.values():
                        flight.land("stop")
                    if all(f.phase in FINAL for f in self.flights.values()):
                        break
            if now >= next_stats:
                self.publish_link_stats()
                next_stats = now + 1.0
            next_loop += period
            time.sleep(max(0.0, next_loop - time.monotonic()))
        self.publish_link_stats()
        return 0

    def request_stop(self) -> None:
        """Land every airborne drone, then end ``run`` (what SIGINT / SIGTERM do)."""
        self.stop_requested.set()

    def emergency_all(self) -> None:
        for flight in self.flights.values():
            flight.emergency()

    def close(self) -> None:
        for flight in self.flights.values():
            if flight.link is not None:
                flight.link.close()
        if self.token is not None:
            self.token.undeclare()
        self.session.close()
