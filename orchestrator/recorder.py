"""Records what crosses the bus into the run record (states, setpoints, telemetry, events).

With a view sink (orchestrator/view/rerun_view.py) it also logs everything, plans included, to Rerun as it
arrives, so simulated, centralized and real flights look the same and no agent needs Rerun.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Callable

import numpy as np
import zenoh

from swarm_common.bus import TRAFFIC_FIELDS, BadMessages, PhysicalBounds, TickOrder, counter_step, subscribe
from swarm_common.clock import host_name, wall_time
from swarm_common.nearby import slots
from swarm_common.runrecord import Trajectory, write_info, write_trajectory
from swarm_common.wire import Clock, Event, Keys, PlanMsg, Setpoint, State, Telemetry

log = logging.getLogger("swarm.recorder")


class Recorder:
    def __init__(self, session: zenoh.Session, keys: Keys, drones: list[str], sink=None, dt: float = 0.1,
                 events_on_state_clock: bool = False, bounds: PhysicalBounds | None = None, phases: int = 1) -> None:
        """``events_on_state_clock`` (real flights, where every process has a clock of its own):
        an event's time is its arrival here put on the states' clock (never its sender's stamp: the
        sender's host clock may be off). ``bounds``: states and setpoints beyond what a drone can
        do are not recorded (counted as bad). ``phases``: the scenario's mission.phases (a drone's
        latency counts from its slot's clock, when the simulator flies slots)."""
        self.drones = drones
        self.slot_of = slots(drones, phases)
        self.slot_stamps: dict[tuple[int, int], float] = {}  # (tick, slot) -> its clock's stamp (the earliest)
        self.sink, self.dt = sink, dt
        self.events_on_state_clock = events_on_state_clock
        self.host = host_name()
        # This host's wall clock at the states' t = 0: the lower envelope of (arrival - t) over the
        # states, so the state that came fastest fixes it (within its transit time).
        self.state_clock_origin: float | None = None
        # (arrival here - sender's stamp): the sender's clock behind this one's, plus the transit
        # (docs/multi-machine.md "Clocks"). States: their sender's (the simulator or the mocap
        # bridge); setpoints: per drone, its controller's.
        self.state_lag = LagEstimate()
        self.setpoint_lag: dict[str, LagEstimate] = defaultdict(LagEstimate)
        # Per controller: its traffic counters added up over the flight (they wrap on the wire),
        # the latest (tick, counters) and the ticks they span.
        self.traffic_total: dict[str, list[int]] = {}
        self.traffic_last: dict[str, tuple[int, tuple[int, ...]]] = {}
        self.traffic_first_tick: dict[str, int] = {}
        self.index = {d: i for i, d in enumerate(drones)}
        self.lock = threading.Lock()
        self.changed = threading.Condition(self.lock)  # notified on every state and event
        self.done = threading.Event()
        self.states: dict[int, dict[str, State]] = defaultdict(dict)
        self.setpoints: dict[int, dict[str, Setpoint]] = defaultdict(dict)
        self.telemetry: dict[int, dict[str, Telemetry]] = defaultdict(dict)
        self.setpoint_arrival: dict[tuple[int, str], float] = {}  # wall clock at this process
        self.setpoint_stamp: dict[tuple[int, str], float] = {}  # the first one's stamp (its controller's clock)
        self.events: list[dict] = []
        self.latest: dict[str, State] = {}
        # ``swarm fly``: the tick of the hand-over to the agents. The trajectory starts there and its
        # times count from it, as a simulated flight's do (not the drones on the ground, taking off).
        self.first_tick: int | None = None
        self.messages = 0
        self.last_tick = -1
        self.lost: list[str] = []  # from the simulator's last clock: drones that ended without a controller
        self.done_tick: int | None = None  # the tick of the simulator's end-of-run clock
        self.held: list[float] = []  # times of the simulator's holds (lockstep faults), in order
        self.unapplied: dict[int, frozenset[str]] = {}  # tick -> drones whose setpoint the simulator did not apply
        self.bad = BadMessages("recorder")
        known = set(drones)
        # Its handlers wait on the lock a checkpoint holds while it copies the record: on threads of
        # their own, so that Zenoh's receiving thread never waits with them.
        own = {"own_thread": True}
        # Filed by tick, so older ones count (reordered on the way); forged far-future ticks do not.
        ticked = {**own, "order": TickOrder(dt, keep_old=True), "bounds": bounds}
        self._subs = [
            subscribe(session, keys.state(), State, self._on_state, self.bad, known, **ticked),
            subscribe(session, keys.setpoint(), Setpoint, self._on_setpoint, self.bad, known, **ticked),
            subscribe(session, keys.telemetry(), Telemetry, self._on_telemetry, self.bad, known, **ticked),
            subscribe(session, keys.clock(), Clock, self._on_clock, self.bad, known, **ticked),
            subscribe(session, keys.event(), Event, self._on_event, self.bad, **own),
        ]
        if sink is not None:
            self._subs.append(subscribe(session, keys.plan(), PlanMsg, self._on_plan, self.bad, known, **own))

    def _on_telemetry(self, msg: Telemetry, key: str) -> None:
        with self.lock:
            self.telemetry[msg.tick][msg.drone] = msg
            self.messages += 1
            counters = tuple(getattr(msg, name) for name in TRAFFIC_FIELDS)
            last = self.traffic_last.get(msg.drone)
            if last is None:
                self.traffic_total[msg.drone] = [0] * len(counters)
                self.traffic_first_tick[msg.drone] = msg.tick
            elif msg.tick > last[0]:
                total = self.traffic_total[msg.drone]
                for i, (before, now) in enumerate(zip(last[1], counters)):
                    total[i] += counter_step(before, now)
            if last is None or msg.tick > last[0]:
                self.traffic_last[msg.drone] = (msg.tick, counters)
        if self.sink is not None:
            self.sink.telemetry(msg.drone, msg.tick * self.dt, msg.solve_time, msg.status, msg.violation)

    def _on_plan(self, msg: PlanMsg, key: str) -> None:
        self.sink.plan(msg.drone, msg.t0, msg.dt, msg.states)

    def _on_state(self, msg: State, key: str) -> None:
        arrival = wall_time()
        with self.lock:
            self.state_clock_origin = _lower(self.state_clock_origin, arrival - msg.t)
            self.state_lag.add(arrival, arrival - msg.stamp)
            first_of_tick = self.states[msg.tick].setdefault(msg.drone, msg) is msg  # what agents act on
            self.latest[msg.drone] = msg
            self.messages += 1
            self.changed.notify_all()
        if self.sink is not None and first_of_tick:  # one state per drone and control step, as simulated
            self.sink.state(msg.drone, msg.t, msg.pos, msg.vel)

    def missing_ticks(self) -> list[int]:
        """The ticks, up to the last one, of which some drone's state never reached the recorder
        (traffic lost on the way: a loaded machine, a link that dropped); the trajectory has no row
        for them."""
        with self.lock:
            last = self.done_tick if self.done_tick is not None else max(self.states, default=-1)
            return [k for k in range(last + 1) if len(self.states.get(k, {})) < len(self.drones)]

    def wait_last_states(self, timeout: float) -> bool:
        """After the end-of-run clock: until every drone's state of its tick is in (the handlers run
        on threads of their own, and a loaded machine, or a Rerun sink, can leave them behind the
        clock), or ``timeout`` s. True if they are."""
        return self.wait_for(lambda: self.done_tick is not None
                             and len(self.states.get(self.done_tick, {})) == len(self.drones), timeout)

    def latest_state(self, drone: str) -> State | None:
        with self.lock:
            return self.latest.get(drone)

    def wait_for(self, predicate, timeout: float) -> bool:
        """Block until ``predicate()`` holds (checked on every state and event) or the timeout."""
        with self.changed:
            return self.changed.wait_for(predicate, timeout)

    def wait_change(self, timeout: float) -> None:
        """Block until the next state or event arrives, or the timeout."""
        with self.changed:
            self.changed.wait(timeout)

    def _on_setpoint(self, msg: Setpoint, key: str) -> None:
        arrival = wall_time()
        with self.lock:
            self.setpoint_lag[msg.drone].add(arrival, arrival - msg.stamp)
            self.setpoints[msg.tick][msg.drone] = msg
            self.setpoint_arrival.setdefault((msg.tick, msg.drone), arrival)
            self.setpoint_stamp.setdefault((msg.tick, msg.drone), msg.stamp)
            self.messages += 1

    def _first_and_last_telemetry(self) -> tuple[dict[str, Telemetry], dict[str, Telemetry]]:
        """Per controller, its first and its latest telemetry."""
        with self.lock:
            first: dict[str, Telemetry] = {}
            last: dict[str, Telemetry] = {}
            for tick in sorted(self.telemetry):
                for drone, msg in self.telemetry[tick].items():
                    first.setdefault(drone, msg)
                    last[drone] = msg
        return first, last

    def received_per_second(self) -> dict[str, float]:
        """Each controller's intake (states and plans it took in) per second of flight, from its telemetry."""
        first, last = self._first_and_last_telemetry()
        return {d: (last[d].received - first[d].received) / ((last[d].tick - first[d].tick) * self.dt)
                for d in last if last[d].tick > first[d].tick}

    def intake(self) -> dict[str, dict[str, int]]:
        """Per controller, from its latest telemetry: states and plans taken in, those that reached
        it from beyond its communication range and were dropped, and the bad messages it rejected."""
        _, last = self._first_and_last_telemetry()
        return {d: {"received": m.received, "overheard": m.overheard, "bad_messages": m.bad_messages}
                for d, m in sorted(last.items())}

    def controller_hosts(self) -> dict[str, str]:
        """Per drone, the host its controller said it runs on (its latest telemetry)."""
        _, last = self._first_and_last_telemetry()
        return {d: m.host for d, m in sorted(last.items()) if m.host}

    def loop_latency(self, dt: float) -> dict:
        """State-to-setpoint latency through the bus (state stamp to setpoint arrival here), over
        every drone and per controller host (``by_host``; ``local``: the host of this recorder).

        A control step misses its deadline when its setpoint never came or came later than dt
        after the state (by then the next state is out). With the simulator's slots
        (mission.phases), a drone's state is its slot's: the latency counts from that slot's
        clock (from the period's states if it never came). Both ends are this host's clock: the
        states' sender (the simulator, or the mocap bridge) runs beside the recorder, and the
        controllers' clocks never enter (``state_sender_ahead_ms`` checks the first).
        """
        hosts = self.controller_hosts()
        with self.lock:
            ticks = sorted(self.states)[:-1]  # the last tick is the end of the run
            latencies: dict[str, list[float]] = defaultdict(list)
            missed: Counter = Counter()
            expected: Counter = Counter()
            answered, returned = [], []  # controllers on this host: state to setpoint stamp, stamp to arrival
            for k in ticks:
                for d, st in self.states[k].items():
                    host = hosts.get(d, "")
                    expected[host] += 1
                    arrival = self.setpoint_arrival.get((k, d))
                    slot = self.slot_of.get(d, 0)  # from the state its step answered: (slots) its slot's clock's
                    sent = self.slot_stamps.get((k, slot), st.stamp) if slot else st.stamp
                    if arrival is None or arrival - sent > dt:
                        missed[host] += 1
                    if arrival is not None:
                        latencies[host].append(arrival - sent)
                        put = self.setpoint_stamp.get((k, d))
                        if host == self.host and put is not None:
                            answered.append(put - sent)
                            returned.append(arrival - put)
            lag = self.state_lag.value()
        out = _latency_figures(sum(expected.values()), sum(missed.values()), [x for v in latencies.values() for x in v])
        out["clock"] = "state stamps (with slots, the slot's clock) and setpoint arrivals both on the recorder's host"
        out["state_sender_ahead_ms"] = None if lag is None else -lag * 1e3
        if answered:
            out["split"] = {"steps": len(answered), "to_setpoint_ms": _median_p99(answered),
                            "to_recorder_ms": _median_p99(returned),
                            "of": "the controllers on the recorder's host (one clock): from the state's stamp to "
                                  "the setpoint's (the bus to the controller, and its step), then to the arrival here"}
        if hosts:
            out["by_host"] = {h or "unknown": {**_latency_figures(expected[h], missed[h], latencies[h]),
                                               "local": h == self.host}
                              for h in sorted(expected)}
        return out

    def clock_offsets(self) -> dict:
        """Per controller host: how far its wall clock is ahead of this host's (ms), estimated from
        the traffic as minus the lower envelope of (setpoint arrival here - its stamp) over that
        host's controllers (``LagEstimate``). The estimate is low by the fastest transit (well
        under a millisecond on a LAN); the states' sender is reported alongside."""
        hosts = self.controller_hosts()
        with self.lock:
            lags = {d: est.value() for d, est in self.setpoint_lag.items()}
            state_lag = self.state_lag.value()
        per_host: dict[str, float] = {}
        for d, lag in lags.items():
            if lag is None:
                continue
            host = hosts.get(d, "unknown")
            per_host[host] = min(per_host.get(host, lag), lag)
        return {"method": "minus the median over seconds of the lowest (arrival at the recorder - sender's stamp)",
                "recorder_host": self.host,
                "state_sender_ahead_ms": None if state_lag is None else -state_lag * 1e3,
                "controller_hosts_ahead_ms": {h: -lag * 1e3 for h, lag in sorted(per_host.items())}}

    def traffic_per_host(self) -> dict[str, dict]:
        """Per controller host, from its controllers' telemetry over the flight: drones, and the
        messages and payload bytes they took in and put out per second (summed over the host)."""
        hosts = self.controller_hosts()
        with self.lock:
            spans = {d: (last[0] - self.traffic_first_tick[d]) * self.dt for d, last in self.traffic_last.items()}
            totals = {d: list(t) for d, t in self.traffic_total.items()}
        out: dict[str, dict] = {}
        for d in sorted(spans):
            if spans[d] <= 0:
                continue
            row = out.setdefault(hosts.get(d, "unknown"), {"drones": [], **{f"{n}_per_s": 0.0 for n in TRAFFIC_FIELDS}})
            row["drones"].append(d)
            for name, total in zip(TRAFFIC_FIELDS, totals[d]):
                row[f"{name}_per_s"] += total / spans[d]
        return out

    def _on_clock(self, msg: Clock, key: str) -> None:
        with self.lock:
            # The earliest stamp of a (tick, slot): a repeat, or a clock put later by another, never shortens the
            # latency counted from it.
            key = (msg.tick, msg.slot)
            self.slot_stamps[key] = min(self.slot_stamps.get(key, msg.stamp), msg.stamp)
            self.last_tick = max(self.last_tick, msg.tick)
            if msg.done and not self.done.is_set():  # the first end-of-run clock (its repeats say the same)
                self.lost = list(msg.lost)
                self.done_tick = msg.tick
            if msg.unapplied and msg.tick > 0:  # (with slots, each slot's clock names its own: joined)
                self.unapplied[msg.tick - 1] = self.unapplied.get(msg.tick - 1, frozenset()) | frozenset(msg.unapplied)
        if msg.done:
            self.done.set()

    def _on_event(self, msg: Event, key: str) -> None:
        arrival = wall_time()
        with self.lock:
            if self.events_on_state_clock and self.state_clock_origin is not None:
                msg.t = arrival - self.state_clock_origin
            event = {"t": msg.t, "source": msg.source, "what": msg.what, "drone": msg.drone}
            if msg.what == "hold" and msg.source == "sim":  # repeated each second until answered: once per tick
                if msg.t in self.held:
                    return
                self.held.append(msg.t)
            self.events.append(event)
            self.changed.notify_all()
        if self.sink is not None:
            self.sink.event(msg.t, msg.source, msg.what, msg.drone)

    def add_event(self, event: dict) -> None:
        """Record an event of this process (a fault it injected)."""
        with self.lock:
            self.events.append(event)
            self.changed.notify_all()

    def holds(self) -> list[float]:
        """Times of the simulator's holds (lockstep ticks waiting for the orchestrator), each once, in order."""
        with self.lock:
            return list(self.held)

    def count_events(self, source: str, what: str, drone: str) -> int:
        with self.lock:
            return sum(e["source"] == source and e["what"] == what and e["drone"] == drone for e in self.events)

    def wait_event(self, source: str, what: str, drone: str, timeout: float) -> bool:
        """Until an event (source, what, drone) is recorded, or ``timeout`` s; True if it was."""
        def seen() -> bool:
            return any(e["source"] == source and e["what"] == what and e["drone"] == drone for e in self.events)

        with self.changed:
            return self.changed.wait_for(seen, timeout)

    def trajectory(self, dt: float, hold_missing: bool = False) -> Trajectory:
        """Arrays over the ticks at which every drone's state was received.

        ``hold_missing`` (real flights, where a body can drop out of the mocap): every tick from
        the first at which all drones were seen, a missing drone held at its previous state
        (the ``seen`` array marks the states that really arrived). From ``first_tick`` on, if set.
        """
        with self.lock:  # a snapshot, held briefly: the handlers wait on this lock, and the arrival
            # times they take (the loop's latency) must not wait with them
            first = self.first_tick or 0
            ticks = sorted(self.states)
            states = [(k, dict(self.states[k])) for k in ticks]
            setpoints = {k: dict(self.setpoints[k]) for k in ticks if k >= first and k in self.setpoints}
            telemetry = {k: dict(self.telemetry[k]) for k in ticks if k >= first and k in self.telemetry}
            unapplied = dict(self.unapplied)
        rows: list[tuple[int, dict[str, State]]] = []
        held: dict[str, State] = {}
        for k, row in states:
            held.update(row)
            if k < first:
                continue
            if len(row) == len(self.drones):
                rows.append((k, row))
            elif hold_missing and len(held) == len(self.drones):
                rows.append((k, {**held, **row}))
        n, steps = len(self.drones), len(rows)
        pos, vel, acc = np.zeros((steps, n, 3)), np.zeros((steps, n, 3)), np.zeros((steps, n, 3))
        solve, status = np.zeros((steps, n)), np.full((steps, n), -1, dtype=np.int8)
        violation, iterations = np.zeros((steps, n)), np.zeros((steps, n), dtype=np.int32)
        stale, seen = np.zeros((steps, n), dtype=np.int32), np.zeros((steps, n), dtype=bool)
        used = np.zeros((steps, n), dtype=np.int32)
        for r, (k, row) in enumerate(rows):
            for d, i in self.index.items():
                st = row[d]
                pos[r, i], vel[r, i] = st.pos, st.vel
                seen[r, i] = st.tick == k
                if d in unapplied.get(k, ()):
                    continue  # braked (late, lost, written off): what it sent did not fly
                if d in setpoints.get(k, {}):
                    acc[r, i] = setpoints[k][d].acc
                tm = telemetry.get(k, {}).get(d)
                if tm is not None:
                    solve[r, i], status[r, i] = tm.solve_time, tm.status
                    violation[r, i], iterations[r, i] = tm.violation, tm.iterations
                    stale[r, i], used[r, i] = tm.stale_neighbours, tm.neighbours
        extra = {"solve_time": solve, "status": status, "violation": violation, "iterations": iterations,
                 "stale_neighbours": stale, "neighbours": used}
        if hold_missing:
            extra["seen"] = seen
        return Trajectory(t=(np.array([k for k, _ in rows]) - first) * dt, pos=pos, vel=vel, acc_cmd=acc, extra=extra)


def hosts_table(info: dict) -> str | None:
    """Per controller host, from a run record's ``run.json``: its drones, state-to-setpoint
    latency, missed steps, clock offset and traffic; None for a run whose controllers shared one
    host (or a record without these figures). Whatever a hand-edited record holds, no exception."""
    def table(value) -> dict:
        return value if isinstance(value, dict) else {}

    def number(value, fmt: str, scale: float = 1.0) -> str:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        return format(value * scale, fmt) if ok else "-"

    traffic = table(info.get("traffic_per_host"))
    if len(traffic) < 2:
        return None
    latency = table(table(info.get("loop_latency")).get("by_host"))
    ahead = table(table(info.get("clock_offsets")).get("controller_hosts_ahead_ms"))
    lines = ["  per host (controllers; latency from the state's stamp to the setpoint's arrival at the recorder)",
             f"  {'host':<14} {'drones':<14} {'latency median/p99 ms':>22} {'missed':>12} {'clock ahead ms':>15} "
             f"{'msg in/out per s':>17} {'kB in/out per s':>16}"]
    for host, row in sorted(traffic.items()):
        row, lat = table(row), table(latency.get(host))
        drones = row.get("drones") if isinstance(row.get("drones"), list) else []
        where = " (here)" if lat.get("local") is True else ""
        missed = f"{number(lat.get('missed'), '.0f')} / {number(lat.get('steps'), '.0f')}"
        lines.append(f"  {str(host) + where:<14} {','.join(map(str, drones)):<14} "
                     f"{number(lat.get('median_ms'), '.1f') + ' / ' + number(lat.get('p99_ms'), '.1f'):>22} "
                     f"{missed:>12} {number(ahead.get(host), '.1f'):>15} "
                     f"{number(row.get('messages_in_per_s'), '>8.0f')} / {number(row.get('messages_out_per_s'), '<6.0f')} "
                     f"{number(row.get('bytes_in_per_s'), '>7.1f', 1e-3)} / {number(row.get('bytes_out_per_s'), '<6.1f', 1e-3)}")
    return "\n".join(lines)


def _lower(current: float | None, value: float) -> float:
    return value if current is None or value < current else current


class LagEstimate:
    """A sender's (arrival - stamp), robustly: the lowest in each second of arrivals (the fastest
    transit that second), and the median of those. One stamp far off (a garbled or forged one)
    moves one second's minimum, not the estimate; a sender's clock that is really off moves them all."""

    def __init__(self, window: float = 1.0) -> None:
        self.window = window
        self.minima: list[float] = []
        self.current: tuple[int, float] | None = None  # (window index, its minimum so far)

    def add(self, arrival: float, lag: float) -> None:
        index = int(arrival // self.window)
        if self.current is None or index != self.current[0]:
            if self.current is not None:
                self.minima.append(self.current[1])
            self.current = (index, lag)
        elif lag < self.current[1]:
            self.current = (index, lag)

    def value(self) -> float | None:
        values = self.minima + ([self.current[1]] if self.current is not None else [])
        return float(np.median(values)) if values else None


def _median_p99(seconds: list[float]) -> dict:
    """The median and p99 of durations given in s, in ms."""
    lat = np.array(seconds)
    return {"median": float(np.median(lat) * 1e3), "p99": float(np.percentile(lat, 99) * 1e3)}


def _latency_figures(steps: int, missed: int, latencies: list[float]) -> dict:
    """steps, missed and, with any latency, its median, p99 and max in ms."""
    if not latencies:
        return {"steps": steps, "missed": missed}
    lat = np.array(latencies)
    return {"steps": steps, "missed": missed, "median_ms": float(np.median(lat) * 1e3),
            "p99_ms": float(np.percentile(lat, 99) * 1e3), "max_ms": float(lat.max() * 1e3)}


class Checkpoint:
    """Writes the run record while the flight goes: ``trajectory.npz`` and ``run.json`` every ``period`` s.

    Each file is replaced whole, so a killed orchestrator (``kill -9``) leaves the record of the
    last second, readable by ``swarm metrics`` and ``swarm view``. A write that fails (a full
    disk) is reported once and the flight goes on.
    """

    def __init__(self, recorder: Recorder, run_dir: Path, dt: float, info: Callable[[], dict],
                 hold_missing: bool = False, period: float = 1.0) -> None:
        self.recorder, self.run_dir, self.dt, self.info = recorder, run_dir, dt, info
        self.hold_missing, self.period = hold_missing, period
        self.stopping = threading.Event()
        self.failed: str | None = None
        self.thread = threading.Thread(target=self._loop, name="checkpoint", daemon=True)

    def start(self) -> "Checkpoint":
        self.thread.start()
        return self

    def stop(self) -> None:
        self.stopping.set()
        self.thread.join(10.0)

    def _loop(self) -> None:
        wait = self.period
        while not self.stopping.wait(wait):
            started = time.perf_counter()
            self.write()
            # A long record costs more to write: never spend more than a tenth of the time on it.
            wait = max(self.period, 9.0 * (time.perf_counter() - started))

    def write(self) -> None:
        """One checkpoint; a failure (a full disk, a value the arrays cannot hold) is reported once."""
        try:
            trajectory = self.recorder.trajectory(self.dt, self.hold_missing)
            if len(trajectory.t):
                write_trajectory(self.run_dir, trajectory, compressed=False)
            write_info(self.run_dir, {**self.info(), "status": "flying (partial record)"})
        except Exception as exc:  # the flight goes on without checkpoints; the final write reports it again
            if self.failed is None:
                self.failed = f"cannot write the run record in {self.run_dir}: {type(exc).__name__}: {exc}"
                log.warning("%s; flying on (the metrics are kept in memory, the end of the run tries "
                            "again)", self.failed)
