"""``swarm mocap``: motion-capture frames in, the drones' ``State`` messages out (docs/mocap.md).

A reader thread pulls ``BodyFrame``s from the source (``sources.py``), maps rigid-body names
to drone ids and updates each body's ``BodyTrack`` (``filter.py``: filtered finite-difference
velocity, outlier rejection, timeout). The main loop (``run``) publishes, every 1/rate s,
each tracked drone's latest estimate as ``State(tick, t)`` with ``t`` the bridge's clock since
it started publishing and ``tick = int(t / dt)``, the control step; ``body-lost`` and
``body-recovered`` events; and ``MocapStatus`` about once per status period. In-process users
get every accepted frame's estimate through ``add_listener``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from mocap_bridge.filter import BodyTrack, Estimate, FilterConfig, Outcome
from mocap_bridge.sources import SOURCES, BodyFrame, FrameSource, make_source
from swarm_common.fleet import load_crazyflies
from swarm_common.bus import BadMessages, BusConfig, StatePublishers, TickOrder, open_session
from swarm_common.nearby import NearbyRelay, publish_states
from swarm_common.schema import ConfigError, build, spec, to_plain
from swarm_common.wire import DRONE_ID, Event, Keys, MocapStatus, Sequencer, State, encode

log = logging.getLogger("swarm.mocap")
_TICK_SLACK = 1e-6  # s: a wake-up on the tick boundary, less float rounding, still counts as that tick

Listener = Callable[[str, Estimate], None]


@dataclass(frozen=True)
class MocapConfig:
    """What the bridge reads, which bodies are which drones, and how often it publishes."""

    bodies: tuple[tuple[str, str], ...] = spec([], doc="(rigid-body name, drone id) pairs")
    source: str = spec("bus", choices=SOURCES, doc="bus, or a motioncapture system type")
    host: str = spec("localhost", doc="motion-capture server (motioncapture sources)")
    options: tuple[tuple[str, str], ...] = spec([], doc="extra motioncapture.connect settings (key, value)")
    rate: float = spec(10.0, lo=0.5, hi=500.0, doc="State messages per drone per second")
    dt: float = spec(0.1, lo=0.001, hi=10.0, doc="control period: tick = int(t / dt), s")
    status_period: float = spec(1.0, lo=0.05, hi=60.0, doc="MocapStatus every this many seconds")
    comm_radius: float | None = spec(None, lo=0.1, hi=1000.0,
                                     doc="the scenario's communication range, m: relay each agent its Nearby message")
    neighbours: int = spec(3, lo=1, hi=50, doc="the K nearest a controller chooses (the plans a Nearby holds)")
    filter: FilterConfig = field(default_factory=FilterConfig)

    def validate(self, where: str) -> None:
        prefix = f"{where}." if where else ""
        if any(len(pair) != 2 for pair in self.bodies):
            raise ConfigError(f"{prefix}bodies: expected (rigid-body name, drone id) pairs")
        if not self.bodies:
            raise ConfigError(f"{prefix}bodies: no rigid bodies mapped to drones; pass --crazyflies FILE "
                              "or --body NAME=DRONE")
        for attr, values in (("rigid-body name", [b for b, _ in self.bodies]),
                             ("drone id", [d for _, d in self.bodies])):
            dup = sorted({v for v in values if values.count(v) > 1})
            if dup:
                raise ConfigError(f"{prefix}bodies: {attr} mapped twice: {', '.join(dup)}")
        for body, drone in self.bodies:
            if not body:
                raise ConfigError(f"{prefix}bodies: empty rigid-body name for drone {drone!r}")
            if not DRONE_ID.fullmatch(drone):
                raise ConfigError(f"{prefix}bodies: drone id {drone!r} for body {body!r}: letters, digits, "
                                  "- and _ only, starting with a letter")

    @property
    def drone_of(self) -> dict[str, str]:
        """Rigid-body name -> drone id."""
        return dict(self.bodies)


BodyPairs = tuple[tuple[str, str], ...]  # (rigid-body name, drone id)


def body_map(crazyflies: str | Path | None = None, flags: list[str] | tuple[str, ...] = ()) -> BodyPairs:
    """(body, drone) pairs from a crazyflies file (``Drone.rigid_body``) and ``NAME=DRONE`` flags.

    A flag replaces any pair of the file with the same body or the same drone.
    """
    pairs: dict[str, str] = {}
    if crazyflies is not None:
        pairs = {d.rigid_body: d.id for d in load_crazyflies(crazyflies).drone}
    for flag in flags:
        body, sep, drone = flag.partition("=")
        body, drone = body.strip(), drone.strip()
        if not sep or not body or not drone:
            raise ConfigError(f"--body {flag!r}: expected NAME=DRONE, e.g. --body cf1_marker=cf1")
        pairs = {b: d for b, d in pairs.items() if b != body and d != drone}
        pairs[body] = drone
    return tuple(pairs.items())


@dataclass
class MocapStats:
    """Counters since the bridge started (read them under ``MocapBridge.lock``)."""

    frames: int = 0  # frames of mapped bodies
    rejected: int = 0
    reasons: Counter = field(default_factory=Counter)  # Outcome value -> count
    unknown: Counter = field(default_factory=Counter)  # unmapped body name -> frames
    reinitialised: int = 0
    source_errors: int = 0
    listener_errors: int = 0
    states_published: int = 0


class MocapBridge:
    """The mocap bridge on the bus: ``run()`` blocks until ``stop()``; then ``close()``."""

    def __init__(self, config: MocapConfig, bus: BusConfig, swarm_id: str, source: FrameSource | None = None) -> None:
        self.config = build(MocapConfig, to_plain(config), "mocap")  # the same checks however it was made
        self.keys = Keys(swarm_id)
        self.drone_of = self.config.drone_of
        self.tracks = {body: BodyTrack(self.config.filter) for body in self.drone_of}
        self.lock = threading.Lock()
        self.stats = MocapStats()
        self.bad = BadMessages("mocap-bridge")
        self.seq = Sequencer()
        self.t_start: float | None = None
        self._stop = threading.Event()
        self._listeners: list[Listener] = []
        self._pending_events: list[tuple[str, str]] = []  # (what, drone), published by the main loop
        self._window: Counter[str] = Counter()  # frames per body since the last status
        self._reader: threading.Thread | None = None
        self._opened = False
        self.session = open_session(bus)
        self.source = source or make_source(self.config.source, self.session, self.keys, self.bad,
                                            self.config.host, dict(self.config.options))
        self.state_pubs = StatePublishers(self.session, self.keys)
        self.tick = 0  # the newest tick published
        self.relayed_tick = -1  # the newest tick whose Nearby messages are out
        self.relay = None if self.config.comm_radius is None else NearbyRelay(
            self.session, self.keys, sorted(set(self.drone_of.values())), self.config.comm_radius,
            self.config.neighbours, self.bad, TickOrder(self.config.dt, keep_old=True, ceiling=lambda: self.tick))
        self.event_pub = self.session.declare_publisher(self.keys.event("mocap"))
        self.status_pub = self.session.declare_publisher(self.keys.mocap_status())
        self.token = self.session.liveliness().declare_token(self.keys.alive("mocap", "bridge"))

    # --- in-process API -----------------------------------------------------------------
    def add_listener(self, listener: Listener) -> None:
        """Call ``listener(drone, estimate)`` on every accepted frame (reader thread, full frame rate)."""
        self._listeners.append(listener)

    def estimates(self) -> dict[str, Estimate]:
        """Drone id -> latest estimate, for the tracked bodies."""
        with self.lock:
            return {self.drone_of[b]: t.estimate for b, t in self.tracks.items() if t.tracked}

    def clock(self) -> float:
        """The bridge's time since it started publishing, s (0 before)."""
        return 0.0 if self.t_start is None else time.monotonic() - self.t_start

    # --- frames in ------------------------------------------------------------------------
    def ingest(self, frame: BodyFrame, now: float) -> Outcome | None:
        """Apply one frame at local time ``now``; None for an unmapped body. Never raises on bad data."""
        track = self.tracks.get(frame.name)
        if track is None:
            with self.lock:
                self.stats.unknown[frame.name] += 1
                first = self.stats.unknown[frame.name] == 1
            if first:
                log.info("mocap: ignoring rigid body %r (not mapped to a drone)", frame.name)
            return None
        drone = self.drone_of[frame.name]
        with self.lock:
            self.stats.frames += 1
            self._window[frame.name] += 1
            try:
                outcome = track.update(frame.t, frame.pos, now)
            except (TypeError, ValueError):  # a position that is not three numbers at all
                outcome = Outcome.REJECTED_NONFINITE
            estimate = track.estimate
            if outcome.rejected:
                self.stats.rejected += 1
                self.stats.reasons[outcome.value] += 1
                count = self.stats.reasons[outcome.value]
            elif outcome is Outcome.RECOVERED:
                self._pending_events.append(("body-recovered", drone))
            elif outcome is Outcome.REINITIALISED:
                self.stats.reinitialised += 1
        if outcome.rejected:
            if count <= 3 or count % 100 == 0:
                log.warning("mocap: rejected frame of %s (%s), %d of this kind so far", frame.name, outcome.value,
                            count)
            return outcome
        if outcome is Outcome.REINITIALISED:
            log.warning("mocap: %s re-initialised at %s after %d outliers in a row", frame.name,
                        np.round(estimate.pos, 3).tolist(), self.config.filter.reinit_after)
        for listener in self._listeners:
            try:
                listener(drone, estimate)
            except Exception as exc:  # a listener bug must not stop the frames
                self.stats.listener_errors += 1
                if self.stats.listener_errors <= 3:
                    log.warning("mocap: listener failed: %s: %s", type(exc).__name__, exc)
        return outcome

    def _read(self) -> None:
        backoff = 1.0
        while not self._stop.is_set():
            try:
                for frame in self.source.frames(self._stop):
                    self.ingest(frame, time.monotonic())
            except Exception as exc:  # broken connection or a source bug: log, wait, read again
                self.stats.source_errors += 1
                if self.stats.source_errors <= 3 or self.stats.source_errors % 100 == 0:
                    log.warning("mocap: source %s failed (#%d): %s: %s; retrying in %.0f s",
                                self.source.description, self.stats.source_errors, type(exc).__name__, exc, backoff)
                self._stop.wait(backoff)

    # --- states out -----------------------------------------------------------------------
    def publish_tick(self, now: float) -> None:
        """Time out silent bodies, publish pending events and every tracked drone's State."""
        t = now - self.t_start
        tick = int((t + _TICK_SLACK) / self.config.dt)
        with self.lock:
            for body, track in self.tracks.items():
                if track.expire(now):
                    self._pending_events.append(("body-lost", self.drone_of[body]))
            events, self._pending_events = self._pending_events, []
            states = [State(drone=self.drone_of[b], tick=tick, t=t, pos=tr.estimate.pos, vel=tr.estimate.vel)
                      for b, tr in self.tracks.items() if tr.tracked]
        for what, drone in events:
            log.info("mocap: t=%.2f %s %s", t, what, drone)
            self.event_pub.put(encode(self.seq.stamp(Event(source="mocap", what=what, drone=drone, t=t))))
        self.tick = max(self.tick, tick)
        relay = self.relay if tick > self.relayed_tick else None  # with a range: each agent's one message per tick
        self.relayed_tick = max(self.relayed_tick, tick)
        publish_states(states, self.state_pubs, self.seq, relay)  # (the Nearby messages first)
        self.stats.states_published += len(states)

    def status(self, window: float) -> MocapStatus:
        """The health summary over the last ``window`` seconds; starts a new window."""
        with self.lock:
            seen = len(self._window)
            frame_rate = sum(self._window.values()) / (window * seen) if seen and window > 0 else 0.0
            self._window.clear()
            lost = sorted(b for b, tr in self.tracks.items() if not tr.tracked)
            return MocapStatus(frame_rate=frame_rate, frames=self.stats.frames, rejected=self.stats.rejected,
                               lost=lost)

    def open(self) -> None:
        """Connect the source (``run()`` does it if not done). Raises RuntimeError if unreachable.

        motioncapture's connect blocks until the server answers and, for some systems (OptiTrack
        in v1.1), holds the GIL meanwhile: the whole process waits, signals included.
        """
        if not self._opened:
            self.source.open()
            self._opened = True

    def run(self) -> int:
        """Open the source, then publish every 1/rate s until ``stop()``; returns the exit code."""
        self.open()
        if self._stop.is_set():
            return 0
        log.info("mocap: reading %s; %d bodies (%s); states at %g Hz", self.source.description, len(self.drone_of),
                 ", ".join(f"{b}->{d}" for b, d in self.drone_of.items()), self.config.rate)
        if self.relay is not None:
            log.info("mocap: relaying each agent its Nearby message once per tick: the drones within %g m, the "
                     "plans of the %d nearest at least", self.config.comm_radius, self.config.neighbours)
        self.t_start = time.monotonic()
        self._reader = threading.Thread(target=self._read, name="mocap-reader", daemon=True)
        self._reader.start()
        period = 1.0 / self.config.rate
        slot = 0
        last_status = self.t_start
        while True:
            due = self.t_start + slot * period
            while not self._stop.is_set() and time.monotonic() < due:
                self._stop.wait(due - time.monotonic())
            if self._stop.is_set():
                return 0
            now = time.monotonic()
            self.publish_tick(now)
            if now - last_status >= self.config.status_period:
                self.status_pub.put(encode(self.seq.stamp(self.status(now - last_status))))
                last_status = now
            slot = max(slot + 1, int((now - self.t_start) / period) + 1)  # skip slots missed while late

    def stop(self) -> None:
        """Make ``run()`` return (from another thread; a signal handler should raise instead)."""
        self._stop.set()

    def close(self) -> None:
        """Stop, release the source and leave the bus."""
        self.stop()
        if self._reader is not None:
            self._reader.join(2.0)  # a source blocked in a vendor SDK call is a daemon thread: left behind
        self.source.close()
        if self.relay is not None:
            self.relay.close()
        self.token.undeclare()
        self.session.close()
