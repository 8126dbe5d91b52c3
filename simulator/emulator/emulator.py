"""The emulator process: every drone's UDP socket, the ~100 Hz flight loop (its plant: point mass or
crazyflow, ``plants.py``), mocap poses on the bus, the record."""

from __future__ import annotations

import logging
import selectors
import socket
import threading
import time
from contextlib import contextmanager
from typing import Any, Callable, Iterator

import numpy as np

from simulator.emulator.config import EmulatorConfig
from simulator.emulator.firmware import DroneModel
from simulator.emulator.plants import MAX_TICK, make_plant
from simulator.emulator.record import FlightRecord
from simulator.emulator.service import EmulatedCrazyflie
from swarm_common.bus import open_session
from swarm_common.schema import ConfigError
from swarm_common.wire import Event, Keys, Message, Pose, Sequencer, encode

log = logging.getLogger("swarm.emulator")
FALL_WAIT = 2.0  # s: at close, the most it waits for drones falling with their motors off (1 m: 0.45 s)


class Emulator:
    """Every emulated drone, its UDP socket, the 100 Hz loop, the bus publishers and the record."""

    def __init__(self, config: EmulatorConfig) -> None:
        self.config = config
        self.t0 = time.monotonic()
        self.lock = threading.RLock()
        self.stopping = threading.Event()
        self.record = FlightRecord(config.record)
        self.keys = Keys(config.swarm_id)
        self.seq = Sequencer()
        self.seq_lock = threading.Lock()  # stamped from the UDP thread (events) and the loop (poses)
        self.session = None
        self.tokens: list[Any] = []
        self.publishers: dict[str, Any] = {}
        self.hidden: set[str] = set()
        self.frame = 0
        self.threads: list[threading.Thread] = []
        self.selector = selectors.DefaultSelector()
        self.drones: dict[str, EmulatedCrazyflie] = {}
        try:
            for spec in config.drones:
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                try:
                    sock.bind((spec.host, spec.port))
                except OSError as exc:
                    sock.close()
                    raise ConfigError(f"{spec.id}: cannot listen on udp://{spec.host}:{spec.port}: {exc}") from None
                sock.setblocking(False)
                model = DroneModel(spec, self._emitter(spec.id))
                self.drones[spec.id] = EmulatedCrazyflie(spec, sock, model, self._write)
                self.selector.register(sock, selectors.EVENT_READ, self.drones[spec.id])
            if config.physics != "point-mass":
                log.info("building the %s plant (%s) for %d drones", config.physics, config.crazyflow_drone,
                         len(config.drones))
            self.plant = make_plant(config.physics, [s.start for s in config.drones], config.crazyflow_drone)
            self.models = [c.model for c in self.drones.values()]
        except Exception:
            self.close()
            raise

    def now(self) -> float:
        return time.monotonic() - self.t0

    def _stamp(self, msg: Message) -> Message:
        with self.seq_lock:
            return self.seq.stamp(msg)

    def _write(self, entry: dict[str, Any]) -> None:
        self.record.write({"t": round(self.now(), 4), **entry})

    def _emitter(self, drone: str) -> Callable[..., None]:
        def emit(what: str, **details: Any) -> None:
            t = self.now()
            log.info("t=%.2f %s %s %s", t, drone, what, details or "")
            self.record.write({"t": round(t, 4), "event": "phase", "drone": drone, "what": what, **details})
            if self.session is not None:
                msg = Event(source="emulator", what=what, drone=drone, t=t)
                self.session.put(self.keys.event("emulator"), encode(self._stamp(msg)))
        return emit

    def start(self) -> None:
        """Join the bus, start the loops, then declare one liveliness token per drone (= ready)."""
        self.session = open_session(self.config.bus)
        for spec in self.config.drones:
            self.publishers[spec.id] = self.session.declare_publisher(self.keys.mocap(spec.body))
        self.record.write({"t": 0.0, "event": "start", "swarm_id": self.config.swarm_id,
                           "mocap_rate": self.config.mocap_rate, "hide_mocap": self.config.hide_mocap,
                           "physics": self.config.physics,
                           **({"crazyflow_drone": self.config.crazyflow_drone}
                              if self.config.physics == "crazyflow" else {}),
                           "drones": [{"id": s.id, "body": s.body, "uri": f"udp://{s.host}:{s.port}",
                                       "start": list(s.start), "protocol_version": s.protocol_version}
                                      for s in self.config.drones]})
        for target, name in ((self._receive_loop, "emulator-udp"), (self._flight_loop, "emulator-loop")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self.threads.append(thread)
        for spec in self.config.drones:
            self.tokens.append(self.session.liveliness().declare_token(self.keys.alive("emulator", spec.id)))
        log.info("emulating %s on swarm %s", ", ".join(f"{s.id}@udp://{s.host}:{s.port}" for s in self.config.drones),
                 self.config.swarm_id)

    def _receive_loop(self) -> None:
        while not self.stopping.is_set():
            for key, _ in self.selector.select(timeout=0.2):
                drone: EmulatedCrazyflie = key.data
                try:
                    datagram, addr = key.fileobj.recvfrom(2048)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError as exc:  # e.g. ICMP port unreachable from a client that went away
                    log.debug("%s: receive error %s", drone.spec.id, exc)
                    continue
                with self.lock:
                    drone.handle(datagram, addr, self.now())

    def _flight_loop(self) -> None:
        cfg = self.config
        tick_rate = max(cfg.physics_rate, cfg.mocap_rate)
        period, mocap_period, state_period = 1.0 / tick_rate, 1.0 / cfg.mocap_rate, 1.0 / cfg.state_rate
        last = next_tick = next_mocap = next_state = self.now()
        while not self.stopping.is_set():
            t = self.now()
            if t < next_tick:
                self.stopping.wait(next_tick - t)
                continue
            next_tick = next_tick + period if next_tick + period > t - 0.1 else t + period
            with self.lock:
                dt = min(t - last, MAX_TICK)
                lost = round(t - last - MAX_TICK, 4)
                if lost > 0:  # stalled (a loaded machine): the drones lose that time
                    self.record.write({"t": round(t, 4), "event": "behind", "lost": lost})
                last = t
                self.plant.advance(self.models, t, dt, self._unlocked)
                for drone in self.drones.values():
                    drone.emit_log_data(t)
                self._hide_due_bodies(t)  # under the lock, as the UDP thread's phases are
                poses = {d: (c.spec.body, c.model.pos.copy()) for d, c in self.drones.items() if d not in self.hidden}
                if t >= next_state:
                    next_state = max(next_state + state_period, t - state_period)
                    for d, c in self.drones.items():
                        self.record.write({"t": round(t, 4), "event": "state", "drone": d, **c.model.snapshot()})
            if t >= next_mocap:
                next_mocap = max(next_mocap + mocap_period, t - mocap_period)
                self._publish_mocap(t, poses)

    @contextmanager
    def _unlocked(self) -> Iterator[None]:
        """Inside the flight loop's locked section: the lock released for the plant's physics."""
        self.lock.release()
        try:
            yield
        finally:
            self.lock.acquire()

    def _hide_due_bodies(self, t: float) -> None:
        """``--hide-mocap``: a body stops being published once its time after take-off has come."""
        for drone, hide_after in self.config.hide_mocap.items():
            model = self.drones[drone].model
            if drone not in self.hidden and model.took_off_at is not None and t >= model.took_off_at + hide_after:
                self.hidden.add(drone)
                model.emit("mocap-hidden", body=self.drones[drone].spec.body, frame=self.frame + 1)  # first without it

    def _publish_mocap(self, t: float, poses: dict[str, tuple[str, np.ndarray]]) -> None:
        self.frame += 1
        for drone, (body, pos) in poses.items():
            msg = Pose(name=body, frame=self.frame, t=t, pos=pos)
            self.publishers[drone].put(encode(self._stamp(msg)))

    def _falling(self) -> bool:
        """Some drone is in the air with its motors off (an emergency stop, a watchdog's cut)."""
        with self.lock:
            return any(not c.model.motors and c.model.airborne for c in self.drones.values())

    def close(self) -> None:
        """Let the drones whose motors are off fall to the ground (at most ``FALL_WAIT`` s: a drone
        stopped in the air is still falling when the radio bridge, and then the emulator, end), stop
        the loops, record every drone's final state, undeclare the tokens, close sockets, the
        session and the record."""
        end = time.monotonic() + FALL_WAIT
        while self.threads and self._falling() and time.monotonic() < end:
            time.sleep(0.01)
        self.stopping.set()
        for thread in self.threads:
            thread.join(timeout=2.0)
        with self.lock:
            t = round(self.now(), 4)
            for d, c in self.drones.items():
                self.record.write({"t": t, "event": "state", "drone": d, **c.model.snapshot()})
        for token in self.tokens:
            token.undeclare()
        self.tokens.clear()
        for drone in self.drones.values():
            try:
                self.selector.unregister(drone.sock)
            except (KeyError, ValueError):
                pass
            drone.sock.close()
        self.selector.close()
        if self.session is not None:
            session, self.session = self.session, None
            session.close()
        bad = {d: c.bad_packets for d, c in self.drones.items()}
        self.record.write({"t": round(self.now(), 4), "event": "stop", "bad_packets": bad})
        self.record.close()
