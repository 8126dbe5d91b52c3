"""``swarm sim-bridge``: the simulated drones on the bus.

Owns the physics of every drone, publishes their states, applies the setpoints it receives.
Lockstep clock: publish tick k (states, then the clock), wait for the setpoint of tick k from
every live controller, or a deadline, then step; reproducible whatever the scheduling.
Real-time clock: step every dt of wall time with the latest fresh setpoint of each drone.
A drone without a fresh setpoint brakes; without a live controller it hovers, then lands
(``simulator/failsafe.py``). The flight ends when every drone not landed by the failsafe has crossed.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import zenoh

from simulator.failsafe import Failsafe
from simulator.physics import make_physics
from swarm_common.bus import BadMessages, BusConfig, PhysicalBounds, StatePublishers, TickOrder, open_session, subscribe, watch_liveliness
from swarm_common.dynamics import braking_acceleration
from swarm_common.nearby import NearbyRelay, publish_states, slots
from swarm_common.schema import ConfigError
from swarm_common.wire import Clock, Command, Event, Keys, Sequencer, Setpoint, State, drone_ids, encode
from swarm_common.world import World

log = logging.getLogger("swarm.sim")
# Real time: a setpoint answers the state of its tick and steers for FRESH_TICKS control periods
# after that state, judged by ticks, so no two hosts' wall clocks are ever compared.
FRESH_TICKS = 3
STALE_MISSES = 3  # setpoints missed in a row: the drone's controller is written off (it hovers)


class SimBridge:
    def __init__(self, world: World, bus: BusConfig, swarm_id: str, lockstep: bool = True,
                 deadline: float | None = None, stale_misses: int = STALE_MISSES, autostart: bool = False,
                 repeat: float = 0.25, holds: set[int] | frozenset[int] = frozenset(),
                 hold_timeout: float = 120.0) -> None:
        """``deadline``: lockstep, s to wait for a tick's setpoints (counted from the latest one of
        them that came in) before braking the late drones; default 10 s, or 0.25 s per drone when
        that is longer. Long, because a missed deadline makes the run depend on the scheduling: every
        agent of a large swarm shares a laptop's cores, and a shared or throttled machine can be
        several times slower than usual. It is the last resort against a hung agent (a crashed one
        is not waited for: its liveliness token goes).
        ``holds``: lockstep ticks at which to stop, before their states go out, until a ``resume``
        command (the orchestrator injects a fault there: at an exact tick, so the run reproduces)."""
        self.world = world
        self.scenario = world.scenario
        self.ids = drone_ids(self.scenario.swarm.n_agents)
        self.index = {d: i for i, d in enumerate(self.ids)}
        self.keys = Keys(swarm_id)
        self.lockstep = lockstep
        self.deadline = deadline if deadline is not None else max(10.0, 0.25 * len(self.ids))
        self.repeat = repeat  # lockstep: s between repeats of a tick whose setpoints are missing
        self.stale_misses = stale_misses
        self.physics = make_physics(self.scenario, world.start, seed=world.seed)
        self.dt = self.scenario.mission.dt
        self.cond = threading.Condition()
        self.outbox: list[tuple[str, str, float]] = []  # events queued under ``cond``, in their order
        self.publishing = threading.Lock()  # one flush at a time: the bus gets the outbox's order
        self.setpoints: dict[str, Setpoint] = {}
        self.controllers: set[str] = set()
        self.gone: set[str] = set()  # controllers whose token went away
        self.misses = {d: 0 for d in self.ids}
        self.started = autostart
        self.stopped = False
        self.finished = False
        self.physics_time = 0.0
        self.published_tick = -1  # the newest tick whose states are out: no setpoint can answer a later one
        self.holds, self.hold_timeout = set(holds) if lockstep else set(), hold_timeout
        self.resumed: set[int] = set()  # the held ticks a resume command has ended
        self.final_lost: list[str] | None = None  # fixed when the flight ends (or at the stop command)
        self.unapplied: list[str] = []  # the drones whose setpoint of the last tick stepped was not applied
        self.failsafe = Failsafe(self.ids, self.scenario.limits.a_max, self.dt)
        # Real time with mission.phases: the period's slots, each with its drones' Nearby messages and
        # setpoints (lockstep: one slot, every drone at once).
        refused = self.scenario.slots_refused(realtime=not lockstep)
        if refused:
            raise ConfigError(refused)
        self.phases = 1 if lockstep else self.scenario.mission.phases
        slot_of = slots(self.ids, self.phases)
        self.slot_drones = [{d for d in self.ids if slot_of[d] == g} for g in range(self.phases)]
        self.slot_acc = np.zeros((len(self.ids), 3))  # each drone's command, as its slot last decided it
        self.bad = BadMessages("sim-bridge")
        self.seq = Sequencer()
        self.session = open_session(bus)
        self._subs = [
            subscribe(self.session, self.keys.setpoint(), Setpoint, self._on_setpoint, self.bad, set(self.ids),
                      order=TickOrder(self.dt, ceiling=lambda: self.published_tick),
                      bounds=PhysicalBounds.of_scenario(self.scenario)),
            subscribe(self.session, self.keys.cmd("**"), Command, self._on_cmd, self.bad),
            watch_liveliness(self.session, self.keys.alive("controller"), self._on_alive, history=True),
        ]
        radius = self.scenario.swarm.comm_radius
        self.relay = None if radius is None else NearbyRelay(
            self.session, self.keys, self.ids, radius, self.scenario.swarm.neighbours, self.bad,
            TickOrder(self.dt, keep_old=True, ceiling=lambda: self.published_tick),
            PhysicalBounds.of_scenario(self.scenario))
        self.token = self.session.liveliness().declare_token(self.keys.alive("sim", "bridge"))
        self.state_pubs = StatePublishers(self.session, self.keys)
        self.clock_pub = self.session.declare_publisher(self.keys.clock())

    # --- bus callbacks ------------------------------------------------------------------
    def _on_setpoint(self, msg: Setpoint, key: str) -> None:
        with self.cond:
            self.setpoints[msg.drone] = msg
            self.cond.notify_all()

    def _on_cmd(self, msg: Command, key: str) -> None:
        """start / stop the whole simulation: only commands to ``all`` (one drone's stop is not the
        run's). The orchestrator's fault holds: ``resume`` to all ends the hold of ``msg.tick``; to
        one drone it takes that drone's controller back (waited for again); ``writeoff`` to one drone
        writes it off now (the harness froze it: no three deadlines of waiting for it)."""
        if msg.command in ("resume", "writeoff"):
            with self.cond:
                if msg.target == "all" and msg.command == "resume":
                    self.resumed.add(msg.tick)
                elif msg.target in self.misses and msg.command == "resume":
                    self.misses[msg.target] = 0
                elif msg.target in self.misses and self.misses[msg.target] < self.stale_misses:
                    self.misses[msg.target] = self.stale_misses
                    self._queue("controller-stale", msg.target)
                self.cond.notify_all()
            self._flush()
            return
        if msg.target != "all":
            return
        with self.cond:
            if msg.command == "start":
                self.started = True
            elif msg.command in ("stop", "emergency", "land"):
                if self.final_lost is None:  # the controllers that end because of the stop are not lost
                    self.final_lost = self.lost()
                self.stopped = True
            self.cond.notify_all()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        drone = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.cond:
            if sample.kind != zenoh.SampleKind.PUT and not self.finished:
                self._queue("controller-lost", drone)  # before the step that sees it gone queues "hovering"
            if sample.kind == zenoh.SampleKind.PUT and drone in self.gone:
                self._queue("controller-back", drone)  # its token again (a frozen agent, reconnected)
            if sample.kind == zenoh.SampleKind.PUT:
                self.controllers.add(drone)
                self.gone.discard(drone)
            else:
                self.controllers.discard(drone)
                self.gone.add(drone)
            self.cond.notify_all()
        self._flush()

    def _queue(self, what: str, drone: str = "") -> None:
        """Queue an event at the physics time; the caller holds ``cond``. Events go out in the order
        they were queued, so a cause (``controller-lost``) precedes its effect (``hovering``)."""
        self.outbox.append((what, drone, self.physics_time))

    def _flush(self) -> None:
        """Publish the queued events, in order; called without ``cond`` (no Zenoh call under the lock
        its callbacks take)."""
        with self.publishing:
            with self.cond:
                batch, self.outbox = self.outbox, []
            for what, drone, t in batch:
                log.info("t=%.1f %s %s", t, what, drone)
                event = Event(source="sim", what=what, drone=drone, t=t)
                self.session.put(self.keys.event("sim"), encode(self.seq.stamp(event)))

    def _event(self, what: str, drone: str = "") -> None:
        with self.cond:
            self._queue(what, drone)
        self._flush()

    # --- stepping -----------------------------------------------------------------------
    def publish(self, tick: int, done: bool = False, slot: int = 0) -> None:
        """The states of ``tick`` (with a range, the Nearby messages first), then its clock. With
        mission.phases, ``slot`` > 0 is a later slot of the period: its drones' Nearby messages (every
        drone's state at the slot's time), no State messages (the record's are the period's start), and
        the slot's clock, stamped before them (the recorder's latency of the slot's drones counts from it)."""
        t = tick * self.dt + slot * self.dt / self.phases
        self.published_tick = max(self.published_tick, tick)  # before the states: answers may come at once
        states = [State(drone=d, tick=tick, t=t, pos=self.physics.pos[i].copy(), vel=self.physics.vel[i].copy())
                  for d, i in self.index.items()]
        if self.phases == 1:
            publish_states(states, self.state_pubs, self.seq, self.relay)  # (with a range, the Nearby messages first)
            self.clock_pub.put(encode(self.seq.stamp(self._clock(tick, done))))
            return
        clock = self.seq.stamp(self._clock(tick, done, slot))
        if slot == 0:
            publish_states(states, self.state_pubs, self.seq, self.relay, self.slot_drones[0])
        else:
            self.relay.publish(states, self.slot_drones[slot])
        self.clock_pub.put(encode(clock))

    def _clock(self, tick: int, done: bool, slot: int = 0) -> Clock:
        """The clock of ``tick`` (of its ``slot``), naming the drones written off; the last one (every
        repeat of it) names those that ended the flight so, as fixed when it ended."""
        lost = self.final_lost if done and self.final_lost is not None else self.lost()
        # With slots, only the drones of the slots decided so far this tick (those of later slots still
        # carry the tick before's verdict); the recorder joins a tick's clocks.
        judged = set().union(*self.slot_drones[:slot + 1])
        return Clock(tick=tick, t=tick * self.dt + slot * self.dt / self.phases, done=done, lost=list(lost),
                     unapplied=[d for d in self.unapplied if d in judged], slot=slot)

    def lost(self) -> list[str]:
        """Drones written off: landed (or landing) by the failsafe, or without a live controller whose
        setpoints come in (a drone taken back by a resume command is not, from that tick on). After
        the flight, ``final_lost``."""
        held = set(self.failsafe.ever_lost()) | {d for d, ok in self.controlled().items() if not ok}
        return [d for d in self.ids if d in held]

    def _waiting_for(self, tick: int) -> list[str]:
        return [d for d in self.ids if d in self.controllers and self.misses[d] < self.stale_misses
                and (d not in self.setpoints or self.setpoints[d].tick < tick)]

    def _answered(self, tick: int) -> set[str]:
        """The drones whose setpoint of ``tick`` is in."""
        return {d for d, sp in self.setpoints.items() if sp.tick >= tick}

    def controlled(self) -> dict[str, bool]:
        """Per drone: its controller is alive and its setpoints are not stale."""
        return {d: d in self.controllers and self.misses[d] < self.stale_misses for d in self.ids}

    def decide(self, tick: int, drones: set[str] | None = None) -> np.ndarray:
        """The accelerations of tick ``tick`` (``commands``), its events published."""
        with self.cond:
            acc, events = self.commands(tick, drones)
            for what, drone in events:
                self._queue(what, drone)
        self._flush()
        return acc

    def commands(self, tick: int, drones: set[str] | None = None) -> tuple[np.ndarray, list[tuple[str, str]]]:
        """Accelerations for tick k (the drone's setpoint, or braking without a fresh one; the
        failsafe's landing once it lands a drone), and the events (what, drone) to publish once
        the lock is released. ``drones``: only theirs (a slot's, mission.phases); the other rows brake."""
        brake = braking_acceleration(self.physics.vel, self.scenario.limits.a_max, self.dt)
        acc = brake.copy()
        events: list[tuple[str, str]] = []
        judged = self.index if drones is None else {d: i for d, i in self.index.items() if d in drones}
        for d, i in judged.items():
            sp = self.setpoints.get(d)
            fresh = sp is not None and (sp.tick == tick if self.lockstep else 0 <= tick - sp.tick <= FRESH_TICKS)
            if fresh and d in self.controllers:
                acc[i] = sp.acc
                self.misses[d] = 0
            elif d in self.controllers:
                self.misses[d] += 1
                if self.misses[d] == self.stale_misses:
                    events.append(("controller-stale", d))
        for event in self.failsafe.update(self.physics_time, self.controlled(), self.physics.pos, self.index):
            what, drone = event.split(":", 1)
            events.append((what, drone))
        applied = set()
        for d, i in judged.items():
            sp = self.setpoints.get(d)
            if self.failsafe.overrides(d):
                acc[i] = self.failsafe.acceleration(d, self.physics.pos[i], self.physics.vel[i])
            elif self.misses[d] == 0 and d in self.controllers and sp is not None:
                applied.add(d)
        before = set(self.unapplied) - set(judged)  # (a slot's drones judged anew, the others as they were)
        self.unapplied = [d for d in self.ids if d in before or (d in judged and d not in applied)]
        return acc, events

    def _await_setpoints(self, tick: int) -> None:
        """Lockstep: until every live controller's setpoint of ``tick`` is in, or the deadline, which
        counts from the tick's publication or the latest setpoint of it that came in: agents that
        share a laptop's cores answer one after another, and a late one is one that nothing has
        been heard from for the deadline, not one that queued behind the others' solves.

        While some are missing the tick is published again every ``repeat`` s: a message lost
        while the mesh was still forming (a subscription not yet known to its publisher) is sent
        again, and controllers answer a repeated tick by resending, not recomputing, so the
        result does not depend on when the mesh settled.
        """
        end = time.perf_counter() + self.deadline
        answered: set[str] = set()

        def progress() -> None:  # a setpoint of this tick came in: the deadline counts from it
            nonlocal answered, end
            now = self._answered(tick)
            if now - answered:
                end = time.perf_counter() + self.deadline
            answered = now

        while True:
            with self.cond:
                progress()
                next_repeat = min(end, time.perf_counter() + self.repeat)
                while self._waiting_for(tick) and not self.stopped:
                    woken = self.cond.wait(max(0.0, next_repeat - time.perf_counter()))
                    progress()
                    if not woken:
                        break
                late = self._waiting_for(tick) if time.perf_counter() >= end and not self.stopped else []
                if not self._waiting_for(tick) or self.stopped or late:
                    break
            self.publish(tick)
        for drone in late:  # the run now depends on the scheduling: the record says where
            self._event("deadline-missed", drone)

    def _fly_slots(self, tick: int, next_wall: float) -> float:
        """Real time with mission.phases: one period slot by slot. At each slot its drones' commands
        are decided from their newest setpoints (those answering the tick before: this tick's
        states are not out yet), held for a period, then their Nearby messages go out (the states at
        the slot's time), with the slot's clock naming the drones not applied. So each drone's setpoint
        steers one period after the state it answered, as without slots; the plant moves slot by
        slot. The wall clock of the slot after the period's last (perf_counter) is returned."""
        h = self.dt / self.phases
        acc = self.slot_acc
        for slot, drones in enumerate(self.slot_drones):
            self.physics_time = tick * self.dt + slot * h
            rows = [self.index[d] for d in drones]
            acc[rows] = self.decide(tick, drones)[rows]  # (before the slot's messages: its clock says which it applied)
            self.publish(tick, slot=slot)
            next_wall += h
            time.sleep(max(0.0, next_wall - time.perf_counter()))
            self.physics.substep(acc, h)
        return next_wall

    def _hold(self, tick: int) -> None:
        """Lockstep: stop before tick ``tick`` until the resume command of that tick (a ``hold``
        event, repeated each second, tells the orchestrator that the swarm waits for it)."""
        end = time.perf_counter() + self.hold_timeout
        while time.perf_counter() < end:
            self._event("hold")
            with self.cond:
                if self.cond.wait_for(lambda: self.stopped or tick in self.resumed, 1.0):
                    return
        log.warning("hold at tick %d: no resume command within %.0f s; going on", tick, self.hold_timeout)

    def wait_start(self, timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: self.started or self.stopped, timeout)

    def wait_controllers(self, timeout: float) -> None:
        """Until this bridge has seen every drone's controller token (or ``timeout`` s). The start
        command comes once the orchestrator saw them all, but this session may learn of them a
        little later: a drone whose controller it does not know yet is not waited for, and in
        lockstep it would brake through tick 0 (a run that then depends on the scheduling)."""
        with self.cond:
            if not self.cond.wait_for(lambda: self.stopped or set(self.ids) <= self.controllers, timeout):
                log.warning("starting without the controllers of %s",
                            ", ".join(d for d in self.ids if d not in self.controllers))

    def run(self, start_timeout: float = 300.0, ack_timeout: float = 5.0, controller_timeout: float = 10.0) -> int:
        """Fly until every drone crossed the arrival plane, the cap, or a stop command."""
        if not self.wait_start(start_timeout) or self.stopped:
            log.warning("no start command; exiting")
            return 1
        self.wait_controllers(controller_timeout)
        u_ref = np.asarray(self.scenario.mission.direction)
        crossed = np.zeros(len(self.ids), dtype=bool)
        max_ticks = int(round(self.scenario.mission.duration / self.dt))
        next_wall = time.perf_counter()
        tick = 0
        for tick in range(max_ticks + 1):
            self.physics_time = tick * self.dt
            crossed |= self.physics.pos @ u_ref >= self.scenario.arrival
            with self.cond:  # landed (or landing) by the failsafe: a hovering drone may still come back
                down = np.array([d in self.failsafe.ever_lost() for d in self.ids])
            if (crossed | down).all() or tick == max_ticks or self.stopped:
                break
            if tick in self.holds:
                self._hold(tick)
            if self.phases > 1:
                next_wall = self._fly_slots(tick, next_wall)
                continue
            self.publish(tick)
            if self.lockstep:
                self._await_setpoints(tick)
            acc = self.decide(tick)
            if not self.lockstep:
                next_wall += self.dt
                time.sleep(max(0.0, next_wall - time.perf_counter()))
            self.physics.step(acc)
        with self.cond:
            self.finished = True
            if self.final_lost is None:  # a drone that crossed and then lost its controller made it
                made_it = {d for d, c in zip(self.ids, crossed) if c}
                self.final_lost = [d for d in self.lost() if d in self.failsafe.ever_lost() or d not in made_it]
        self.publish(tick, done=True)
        # The orchestrator answers "done" with "stop" (then the last samples are out); "done" goes
        # again every `repeat` s meanwhile: a congested link that drops it delays the end, no more.
        end = time.perf_counter() + ack_timeout
        while True:
            with self.cond:
                if self.cond.wait_for(lambda: self.stopped, min(self.repeat, max(0.0, end - time.perf_counter()))):
                    break
            if time.perf_counter() >= end:
                break
            with self.cond:
                last = self._clock(tick, done=True)
            self.clock_pub.put(encode(self.seq.stamp(last)))
        return 0

    def close(self) -> None:
        if self.relay is not None:
            self.relay.close()
        self.token.undeclare()
        self.session.close()
