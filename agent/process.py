"""``swarm agent --drone cf3``: one drone's brain, knowing only what arrives on the bus.

Hears the drones' states and plans (every drone's; with a communication range, the one ``Nearby``
message per step that the states' source relays, ``swarm_common/nearby.py``); on each clock tick (lockstep) or each new own state (real time) it
picks its K nearest neighbours, uses their latest plans when fresh (their state at constant
velocity otherwise; the rule is ``agent/observation.py``), runs its controller, and publishes
setpoint, plan, telemetry.
In lockstep, tick k uses the neighbours' plans of tick k-1 and waits for them with no time limit
of its own (the simulator repeats a tick it lacks setpoints for, and the answer to a repeat resends
them) until they come, the simulator names a newer tick, or the states' source is gone.
In real time the agent does not hear the simulator's clock (one message less per step: at 50 agents,
a tenth of a core): the run's stop command ends it (or, once it has flown, the states' source gone), and
it starts the controller cold when the simulator's failsafe takes its drone back (the simulator's
``controller-recovered`` event) or at a step more than ``RESTART_AFTER`` s after its previous one.
A neighbour counts as cooperative until its controller's liveliness token is seen to go, so the
order in which tokens propagate at start-up cannot change what tick 0 computes.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Callable

import numpy as np
import zenoh

from agent.controller import ControlOutput, Controller, Observation, Plan
from agent.observation import Heard, build_observation, choose_neighbours, distances
from swarm_common.bus import (
    HANDLER_ERROR, IMPLAUSIBLE, TRAFFIC, BadMessages, BusConfig, ImpairedLink, Impairment, PhysicalBounds, TickOrder, open_session, subscribe,
    wait_matched, watch_liveliness,
)
from swarm_common.clock import host_name
from swarm_common.wire import (
    Clock, Command, Event, Keys, Message, Nearby, PlanMsg, Sequencer, Setpoint, State, Telemetry, encode,
)

log = logging.getLogger("swarm.agent")
# Lockstep: at most one resend per this many s, however often the clock of a tick comes again (the
# simulator repeats every 0.25 s; a replayed clock on the plain bus must not make every agent flood).
RESEND_GAP = 0.1
SOURCE_GRACE = 10.0  # s without the states' source (once in a run): the run is over, the agent ends
# Real time: a step more than this after the agent's previous one (a frozen or starved agent) starts its
# controller cold, as a lockstep agent's does when the simulator takes its drone back.
RESTART_AFTER = 1.0
UNRELAYED_AFTER = 5.0  # s after the start without its Nearby message (with a range): the agent says so, once


def command_messages(drone: str, tick: int, t: float, cmd: ControlOutput, **counters: int | str) -> list[Message]:
    """What a controller publishes per drone and step, in this order: plan (if any), setpoint,
    telemetry (``counters``: its other fields, such as bad_messages, received, neighbours). The
    plan goes first: with a communication range the simulator relays it (``swarm_common/nearby.py``),
    and its lockstep steps on once the setpoint is in, which then comes after the plan on the link."""
    out: list[Message] = []
    if cmd.plan is not None:
        out.append(PlanMsg(drone=drone, tick=tick, t0=cmd.plan.t0, dt=cmd.plan.dt, states=cmd.plan.states))
    out.append(Setpoint(drone=drone, tick=tick, t=t, acc=cmd.acc))
    s = cmd.stats
    out.append(Telemetry(drone=drone, tick=tick, solve_time=s.solve_time, iterations=s.iterations,
                         status=s.status, violation=s.violation, **counters))
    return out


class AgentProcess:
    def __init__(self, drone: str, drones: list[str], controller: Controller, obstacles: np.ndarray,
                 neighbours: int, plan_timeout: float, bus: BusConfig, swarm_id: str,
                 lockstep: bool = True, plan_wait: float = 1.0, impairment: Impairment | None = None,
                 ready_wait: float = 3.0, comm_radius: float | None = None, dt: float = 0.1,
                 bounds: PhysicalBounds | None = None, world_id: str = "") -> None:
        """``comm_radius``: a communication range, m (None: every drone's states and plans; set:
        only its ``Nearby`` messages, which the lossy-link ``impairment`` does not touch); ``dt``: the
        control period (how far ahead a stream's next tick may plausibly be); ``bounds``: states and
        plans beyond what a drone can do are dropped (``PhysicalBounds.of_scenario``); ``world_id``:
        the fingerprint of the world this agent flies (``World.fingerprint``): a start command for
        another world, or for the other clock, is refused and the agent ends (exit code 2).

        Once started, an agent whose states' source (the simulator or the mocap bridge) has been
        gone for ``SOURCE_GRACE`` s ends too: its run is over, or lost, and no later run may take
        it for one of its own."""
        if drone not in drones:
            raise ValueError(f"unknown drone {drone!r}; this swarm has {', '.join(drones)}")
        self.drone, self.drones = drone, list(drones)
        self.controller = controller
        self.obstacles = obstacles
        self.k = neighbours
        self.plan_timeout = plan_timeout
        self.lockstep = lockstep
        self.dt = dt
        self.plan_wait = plan_wait
        self.keys = Keys(swarm_id)
        self.cond = threading.Condition()
        self.states: dict[str, State] = {}
        self.plans: dict[str, dict[int, PlanMsg]] = {}  # drone -> tick -> plan (last few ticks)
        self.gone: set[str] = set()  # controllers whose liveliness token went away
        self.written_off_now: set[str] = set()  # lockstep: the drones the simulator's latest clock names lost
        self.lost_at: dict[int, frozenset[str]] = {}  # lockstep: tick -> the drones its clock named lost
        self.clock_tick = -1  # lockstep: the newest tick the simulator's clock has named
        # Lockstep: whether to wait for the neighbours' plans. Every drone of a swarm runs the same
        # controller, so theirs make plans when this one's last step made one (a controller that
        # makes none would have its neighbours wait for plans that never come).
        self.plans_expected = True
        self.send_lock = threading.Lock()  # resends (a Zenoh callback) against ``close``
        self.resent_at = -np.inf  # monotonic time of the latest resend
        self.unapplied_at: dict[int, frozenset[str]] = {}  # lockstep: tick -> whose setpoint of tick-1 did not fly
        self.ticks: queue.Queue[int | None] = queue.Queue()
        self.stopped = False
        self.world_id = world_id
        self.refused: str | None = None  # why this agent refused its run's start (then it ends, exit 2)
        self.started = False
        self.started_at = 0.0  # monotonic time of the start command
        self.said_unrelayed = False  # with a range: said that no Nearby message came after the start
        self.sources: set[str] = set()  # the states' sources whose liveliness tokens are up (sim, mocap)
        self.sources_gone_since: float | None = None
        self.bad = BadMessages(f"agent {drone}")
        self.seq = Sequencer()
        self.stale_count = 0
        self.received = 0  # states and plans taken in (the traffic this agent's cost depends on)
        self.overheard = 0  # states and plans relayed from beyond the range: dropped (a source's fault)
        self.neighbours_used = 0
        self.host = host_name()
        self.last_tick = -1
        self.comm_radius = comm_radius
        self.near: list[str] = []  # with a range: the drones in range in the newest Nearby message
        self.range_mismatch = False  # a Nearby relayed for another range than this agent's (said once)
        self.known = set(self.drones)
        # Test harness: the neighbours' states and plans cross a lossy link (own state does not).
        self.lossy = dict(impaired=ImpairedLink(impairment), spared=frozenset({drone})) if impairment else {}
        self.order = TickOrder(dt)  # states and clock: newest first, forged far-future ticks dropped
        self.plan_order = TickOrder(dt, keep_old=True, follows=self.order)  # plans are filed by tick: a resent
        # older one counts; a plan as new as the newest state is never far ahead
        self.lossy["order"] = self.order
        self.lossy["bounds"] = self.bounds = bounds
        self.session = open_session(bus)
        if comm_radius is None:
            heard = [subscribe(self.session, self.keys.state(), State, self._on_state, self.bad, self.known,
                               **self.lossy),
                     subscribe(self.session, self.keys.plan(), PlanMsg, self._on_plan, self.bad, self.known,
                               **{**self.lossy, "order": self.plan_order})]
        else:
            heard = [subscribe(self.session, self.keys.nearby(drone), Nearby, self._on_nearby, self.bad, self.known,
                               order=self.order, bounds=bounds)]  # (own state: the rest part by part, _take_nearest)
        self._subs = [
            *heard,
            *([subscribe(self.session, self.keys.clock(), Clock, self._on_clock, self.bad, order=self.order)]
              if lockstep else [subscribe(self.session, self.keys.event("sim"), Event, self._on_sim_event, self.bad)]),
            subscribe(self.session, self.keys.cmd("**"), Command, self._on_cmd, self.bad),
            watch_liveliness(self.session, self.keys.alive("controller"), self._on_alive, history=True),
            *(watch_liveliness(self.session, self.keys.alive(role), self._on_source, history=True)
              for role in ("sim", "mocap")),
        ]
        self.publishers = {kind: self.session.declare_publisher(key(drone)) for kind, key in
                           (("setpoint", self.keys.setpoint), ("plan", self.keys.plan),
                            ("telemetry", self.keys.telemetry))}
        self.sent: dict[int, list[tuple[str, bytes]]] = {}  # lockstep: the last two ticks' messages, encoded
        self.stepped = -1  # the newest tick computed
        self.written_off = False  # the simulator's clock names this drone lost (a frozen agent)
        self.taken_back = False  # real time: the simulator's failsafe gave this drone back to its agent
        self.readmitted = -1  # the first tick, after being written off, whose clock no longer names it
        # Ready once the simulator's and recorder's subscriptions have reached this session (if any
        # run within a few seconds): the first setpoint and telemetry (with a range: plan, which the
        # simulator relays) then reach them.
        wait_matched([self.publishers[kind] for kind in ("setpoint", "telemetry", *(("plan",) if comm_radius else ()))],
                     ready_wait)
        self.token = self.session.liveliness().declare_token(self.keys.alive("controller", drone))

    # --- bus callbacks ------------------------------------------------------------------
    def _on_state(self, msg: State, key: str) -> None:
        with self.cond:
            previous = self.states.get(msg.drone)
            if previous is not None and (previous.seq, previous.stamp) == (msg.seq, msg.stamp):
                return  # the same message twice
            if previous is not None and previous.tick > msg.tick:
                self.received += 1
                return  # a late (reordered) state never replaces a newer one
            if not (self.lockstep and previous is not None and previous.tick == msg.tick):
                self.received += 1  # (a repeated lockstep tick is the same state again)
            self.states[msg.drone] = msg
            self.cond.notify_all()
        if not self.lockstep and msg.drone == self.drone and msg.tick > self.last_tick:
            self.last_tick = msg.tick  # real time: act once per control step, on its first state
            self.ticks.put(msg.tick)

    def _on_plan(self, msg: PlanMsg, key: str) -> None:
        with self.cond:
            self._file_plan(msg)
            self.cond.notify_all()

    def _file_plan(self, msg: PlanMsg) -> None:
        """Keep ``msg`` with the last few ticks of its drone's plans (the caller holds ``self.cond``)."""
        history = self.plans.setdefault(msg.drone, {})
        if not (self.lockstep and msg.tick in history):
            self.received += 1  # (a plan resent for a repeated lockstep tick is not new)
        history[msg.tick] = msg
        for old in [t for t in history if t < msg.tick - 3]:
            del history[old]

    def _on_nearby(self, msg: Nearby, key: str) -> None:
        """With a range: this step's own state, the states of the drones in range and their plans,
        in one message from the states' source. A drone it names beyond this agent's range is
        dropped and counted (``overheard``): the agent checks the range itself. Of those in range it
        takes the K nearest that are plausible (``_take_nearest``): the only ones a step can use.
        With the test harness's lossy link, each neighbour's state and plan cross it on their own
        (own state not)."""
        own, others = msg.states[0], msg.states[1:]
        dist = distances(own.pos.tolist(), [st.pos.tolist() for st in others])
        # (the distances as ``choose_neighbours`` and the relay work them out: the same bits)
        plans = {plan.drone: plan for plan in msg.plans}
        relayed = [(d, st, plans.get(st.drone)) for d, st in zip(dist, others) if d <= self.comm_radius]
        overheard = len(others) - len(relayed)
        impaired = self.lossy.get("impaired")
        late = []
        if impaired is not None:  # (real time only: lockstep refuses --impair) what the lossy link does to each
            verdicts = [impaired.verdict() for _ in relayed]
            late = [part for part, v in zip(relayed, verdicts) if v == "late"]
            relayed = [part for part, v in zip(relayed, verdicts) if v == "now"]
        taken, passed_over = self._take_nearest(relayed, key)
        with self.cond:
            previous = self.states.get(self.drone)
            if previous is not None and previous.tick > own.tick:
                return  # (the order lets no older tick through; a guard, not a path)
            if msg.radius != self.comm_radius and not self.range_mismatch:
                self.range_mismatch = True
                log.warning("agent %s: the states' source relays the drones within %g m, this agent's scenario "
                            "says %g m (give both the same scenario: swarm mocap --comm-radius)", self.drone,
                            msg.radius, self.comm_radius)
            repeat = self.lockstep and previous is not None and previous.tick == own.tick
            self.overheard += overheard
            if not repeat:
                self.received += 1 + passed_over  # (a repeated lockstep tick brings the same states again)
            self.states[self.drone], self.near = own, []
            for st, plan in taken:  # (all filed before a waiting step sees own state)
                self._file_relayed(st, plan, own.tick, count=not repeat)
            self.cond.notify_all()
        for _, st, plan in late:
            impaired.later(lambda st=st, plan=plan: self._hear_late(st, plan, key))
        if not self.lockstep and own.tick > self.last_tick:
            self.last_tick = own.tick  # real time: act once per control step
            self.ticks.put(own.tick)

    def _take_nearest(self, relayed: list[tuple[float, State, PlanMsg | None]],
                      key: str) -> tuple[list[tuple[State, PlanMsg | None]], int]:
        """The K nearest of the relayed (distance, state, plan) whose states are plausible, in drone
        order, each with its plan if that is plausible too; and how many states and plans, farther
        than those, were taken in unchecked (a step chooses its K nearest: it never uses them). An
        implausible state or plan is counted as bad and dropped alone (the next nearest takes its place)."""
        order = sorted(range(len(relayed)), key=lambda j: relayed[j][0])  # (stable: ties in drone order)
        taken: dict[int, PlanMsg | None] = {}  # index into relayed -> its plan, if plausible
        for n, j in enumerate(order):
            if len(taken) == self.k:
                return [(relayed[i][1], taken[i]) for i in sorted(taken)], \
                    sum(1 + (relayed[i][2] is not None) for i in order[n:])
            plausible, plan = self._checked(relayed[j][1], relayed[j][2], key)
            if plausible:
                taken[j] = plan
        return [(relayed[i][1], taken[i]) for i in sorted(taken)], 0

    def _checked(self, st: State, plan: PlanMsg | None, key: str) -> tuple[bool, PlanMsg | None]:
        """Whether a relayed state is within the bounds, and its plan if that is too; each that is
        not is counted as bad (no bounds: both pass)."""
        if self.bounds is None:
            return True, plan
        for part in (st, plan):
            why = self.bounds.violation(part) if part is not None else None
            if why:
                self.bad.add(key, f"{part.kind} of {part.drone}: {why}", IMPLAUSIBLE)
                if part is st:
                    return False, None
                plan = None
        return True, plan

    def _file_relayed(self, st: State, plan: PlanMsg | None, tick: int, count: bool) -> None:
        """Keep a relayed neighbour's state and plan; in range at ``tick`` if that is own state's
        (the caller holds ``self.cond``)."""
        held = self.states.get(st.drone)
        if held is None or held.tick <= st.tick:
            self.states[st.drone] = st
        if st.tick == tick and st.drone not in self.near:
            self.near.append(st.drone)
        if count:
            self.received += 1
        if plan is not None:
            self._file_plan(plan)

    def _hear_late(self, st: State, plan: PlanMsg | None, key: str) -> None:
        """A relayed neighbour that the lossy link delivers late (on its timer thread): a candidate
        only if own state is still of its tick. A failure is counted, never the timer's end."""
        try:
            plausible, plan = self._checked(st, plan, key)
            if not plausible:
                return
            with self.cond:
                self._file_relayed(st, plan, self.states[self.drone].tick, count=True)
                self.cond.notify_all()
        except Exception as exc:
            self.bad.add(key, f"handler error: {type(exc).__name__}: {exc}", HANDLER_ERROR)

    def _plan_for(self, drone: str, tick: int) -> PlanMsg | None:
        """Lockstep: the neighbour's plan of tick-1 exactly (none if it was written off then: a thawed
        agent's catching up); real time: its newest plan."""
        history = self.plans.get(drone, {})
        usable = [t for t in history if not self.lockstep or (t <= tick - 1 and drone not in self.lost_at.get(t, ()))]
        return history[max(usable)] if usable else None

    def _on_clock(self, msg: Clock, key: str) -> None:
        if msg.done:
            self.stop()
            return
        with self.cond:
            again = []
            if self.lockstep and msg.tick == self.clock_tick and time.monotonic() - self.resent_at >= RESEND_GAP:
                again, self.resent_at = self._to_resend(msg.tick), time.monotonic()
            self.clock_tick = max(self.clock_tick, msg.tick)
            self.unapplied_at[msg.tick] = frozenset(msg.unapplied)
            for old in [t for t in self.unapplied_at if t < msg.tick - 3]:
                del self.unapplied_at[old]
            self.written_off_now = set(msg.lost) - {self.drone}
            if self.lockstep:  # what each drone's plan of this tick is worth: nothing, from a written-off one
                self.lost_at[msg.tick] = frozenset(msg.lost)
                for old in [t for t in self.lost_at if t < msg.tick - 3]:
                    del self.lost_at[old]
            if self.drone in msg.lost:
                self.written_off, self.readmitted = True, -1
            elif self.written_off and self.readmitted < 0:
                self.readmitted = msg.tick
            self.cond.notify_all()  # a step waiting for this tick's states or plans may be passed
        with self.send_lock:  # (not under ``self.cond``, which the other callbacks take)
            for kind, payload in again if not self.stopped else []:
                self.publishers[kind].put(payload)
                TRAFFIC.put_out(len(payload))
        if self.lockstep:
            self.ticks.put(msg.tick)

    def _to_resend(self, tick: int) -> list[tuple[str, bytes]]:
        """Lockstep, the simulator repeats ``tick`` (it lacks setpoints: a message was lost, or a
        subscription not yet known to its publisher): what to send again, the plan of tick-1, which
        the others' steps of ``tick`` wait for, and, if this drone stepped ``tick``, that step's
        messages. Sent as the clock comes, not from the step loop: a drone that still waits for a
        plan itself must not hold back the plan that another one waits for."""
        again = [(kind, payload) for kind, payload in self.sent.get(tick - 1, []) if kind == "plan"]
        return again + (self.sent.get(tick, []) if self.stepped == tick else [])

    def _gone(self, d: str) -> bool:
        """``d``'s controller is gone: its token went away, or (lockstep) the simulator wrote it off
        (a frozen agent keeps its token a while; nobody waits for its plans, it is an obstacle)."""
        return d in self.gone or (self.lockstep and d in self.written_off_now)

    def _comes_back(self, tick: int) -> bool:
        """True once, at the first step after the simulator wrote this drone off and took it back
        (in real time also at a step more than ``RESTART_AFTER`` s after the previous one: the event
        that says it was taken back is not repeated, and a congested link may drop it)."""
        if not self.lockstep:
            with self.cond:
                back, self.taken_back = self.taken_back, False
            return back or (self.stepped >= 0 and (tick - self.stepped) * self.dt > RESTART_AFTER)
        with self.cond:
            if self.written_off and 0 <= self.readmitted <= tick:
                self.written_off, self.readmitted = False, -1
                return True
        return False

    def _on_cmd(self, msg: Command, key: str) -> None:
        if msg.target not in ("all", self.drone):
            return  # another drone's command
        if msg.command == "start" and msg.target == "all" and not self.started:
            why = self._refuses(msg)
            if why:
                self.refused = why
                log.error("agent %s: refusing the start: %s", self.drone, why)
                self.stop()
                return
            with self.cond:
                self.started, self.started_at = True, time.monotonic()
                self.cond.notify_all()
        if msg.command in ("stop", "emergency"):
            self.stop()

    def _on_sim_event(self, msg: Event, key: str) -> None:
        """Real time: the simulator's failsafe gave this drone back (its setpoints came in again)."""
        if msg.what == "controller-recovered" and msg.drone == self.drone:
            with self.cond:
                self.taken_back = True

    def _refuses(self, start: Command) -> str | None:
        """Why this agent cannot fly the run that ``start`` starts (None: it can)."""
        if start.world and self.world_id and start.world != self.world_id:
            return (f"the run flies world {start.world}, this agent {self.world_id} (another scenario file or "
                    "seed: give every process the same world.toml, docs/multi-machine.md)")
        clock = "lockstep" if self.lockstep else "realtime"
        if start.clock and start.clock != clock:
            return f"the run's clock is {start.clock}, this agent's {clock} (--realtime on both, or neither)"
        return None

    def _on_source(self, sample: zenoh.Sample) -> None:
        name = "/".join(str(sample.key_expr).split("/")[-2:])
        with self.cond:
            (self.sources.add if sample.kind == zenoh.SampleKind.PUT else self.sources.discard)(name)
            self.sources_gone_since = None if self.sources else time.monotonic()

    def source_lost(self) -> bool:
        """In a run (started, or stepped: an agent that joined after the start), and the states'
        source gone for ``SOURCE_GRACE`` s."""
        with self.cond:
            since, in_run = self.sources_gone_since, self.started or self.stepped >= 0
        return in_run and since is not None and time.monotonic() - since >= SOURCE_GRACE

    def _on_alive(self, sample: zenoh.Sample) -> None:
        drone = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.cond:
            (self.gone.discard if sample.kind == zenoh.SampleKind.PUT else self.gone.add)(drone)
            self.cond.notify_all()

    def stop(self) -> None:
        self.stopped = True
        self.ticks.put(None)

    # --- one control step ---------------------------------------------------------------
    def _candidates(self, own: State) -> list[str]:
        """The drones this step may choose from: every drone heard; with a range, those in range
        in the Nearby message that brought ``own`` (in drone order)."""
        if self.comm_radius is None:
            return [d for d in self.drones if d != self.drone and d in self.states]
        return [d for d in self.near if self.states[d].tick == own.tick]

    def _chosen_neighbours(self, own: State) -> list[str]:
        others = self._candidates(own)
        if not others:
            return []
        nearest = choose_neighbours(own.pos, [self.states[d].pos for d in others], self.k, self.comm_radius)
        return [others[j] for j in nearest]

    def _needed(self, tick: int) -> list[str]:
        """Lockstep: the drones whose states of ``tick`` this step waits for (every drone; with a
        range its own, which comes in one message with those in range); real time: only its own."""
        return self.drones if self.lockstep and self.comm_radius is None else [self.drone]

    def _await(self, missing: Callable[[], list[str]], what: str, tick: int, timeout: float) -> list[str]:
        """Hold ``self.cond`` until nothing is ``missing()`` or the stop; what is still missing.

        Real time: at most ``timeout`` s. Lockstep: no time limit of its own, so that the run never
        depends on the scheduling. A message lost on the way comes again, because the simulator
        repeats a tick whose setpoints it lacks (every ``repeat`` s) and the agents that stepped it
        answer with that tick's messages and the plan of the one before. The wait ends when the
        simulator names a newer tick (it no longer waits for this drone: its deadline passed, which
        its record names ``deadline-missed``, or it wrote the drone off) or the states' source has
        been gone for ``SOURCE_GRACE`` s.
        """
        if not self.lockstep:
            self.cond.wait_for(lambda: self.stopped or not missing(), timeout)
            return missing()
        waited = 0
        while not self.cond.wait_for(lambda: self.stopped or not missing() or self.clock_tick > tick, 1.0):
            waited += 1
            if waited == 1:
                log.warning("agent %s, tick %d: still waiting for %s of %s", self.drone, tick, what,
                            ",".join(missing()))
            if self.source_lost():
                break
        return missing()

    def _passed(self, tick: int) -> bool:
        """Stopped, or (lockstep) the simulator named a tick after ``tick``: it no longer waits for it."""
        return self.stopped or (self.lockstep and self.clock_tick > tick)

    def observation(self, tick: int) -> Observation | None:
        """Wait for own state of ``tick`` and (lockstep) the neighbours' states of ``tick`` and
        plans of tick-1, then build (None: stopped, own state missing, or the simulator stepped on
        without this tick)."""

        def states_missing() -> list[str]:  # callbacks may deliver them in any order
            return [d for d in self._needed(tick) if not (d in self.states and self.states[d].tick >= tick)]

        with self.cond:
            if self._await(states_missing, "the states", tick, self.plan_wait) or self._passed(tick):
                return None
            own = self.states[self.drone]
            chosen = self._chosen_neighbours(own)
            if self.lockstep and tick > 0 and self.plans_expected:
                def plans_missing() -> list[str]:  # (one whose setpoint of tick-1 was not applied may have none)
                    return [d for d in chosen if not (self._gone(d) or d in self.lost_at.get(tick - 1, ())
                                                      or d in self.unapplied_at.get(tick, ())
                                                      or tick - 1 in self.plans.get(d, {}))]
                if self._await(plans_missing, f"the plans of tick {tick - 1}", tick, 0.0) or self._passed(tick):
                    return None
            heard = []
            for d in chosen:
                st, pm = self.states[d], self._plan_for(d, tick)
                plan = Plan(pm.t0, pm.dt, pm.states) if pm is not None else None
                heard.append(Heard(d, st.t, st.pos, st.vel, plan, alive=not self._gone(d)))
        obs, stale = build_observation(own.t, own.pos, own.vel, heard, self.obstacles, self.plan_timeout,
                                       first_step=tick == 0)
        self.stale_count += stale
        self.neighbours_used = len(obs.neighbours)
        return obs

    def step(self, tick: int) -> bool:
        if self.lockstep and tick <= self.stepped:
            return True  # a repeated tick: answered by resending, as its clock came (``_to_resend``)
        obs = self.observation(tick)
        if obs is None:
            return False
        if self._comes_back(tick) and hasattr(self.controller, "reset"):
            self.controller.reset()  # what it computed while catching up does not steer what comes next
        cmd = self.controller.compute(obs)
        self.plans_expected = cmd.plan is not None
        counters = dict(bad_messages=self.bad.total, stale_neighbours=self.stale_count, received=self.received,
                        overheard=self.overheard, neighbours=self.neighbours_used, host=self.host,
                        **TRAFFIC.counters())
        out = [(msg.kind, encode(self.seq.stamp(msg))) for msg in
               command_messages(self.drone, tick, obs.t, cmd, **counters)]
        with self.cond:  # (before publishing: a repeat of this tick that comes meanwhile resends it)
            self.stepped = tick
            self.sent = {k: v for k, v in self.sent.items() if k == tick - 1} | {tick: out}
        for kind, payload in out:
            self.publishers[kind].put(payload)
            TRAFFIC.put_out(len(payload))
        return True

    def _say_if_unrelayed(self) -> None:
        """With a range, once: no Nearby message ``UNRELAYED_AFTER`` s after the start (a states'
        source that does not relay: a mocap bridge without ``--comm-radius``)."""
        with self.cond:
            silent = self.comm_radius is not None and self.started and self.drone not in self.states \
                and time.monotonic() - self.started_at >= UNRELAYED_AFTER and not self.said_unrelayed
            self.said_unrelayed |= silent
        if silent:
            log.warning("agent %s: no Nearby message on %s %.0f s after the start: with a communication range "
                        "(%g m) the states' source must relay each agent its message (swarm mocap --comm-radius %g; "
                        "swarm fly passes it from the scenario)", self.drone, self.keys.nearby(self.drone),
                        UNRELAYED_AFTER, self.comm_radius, self.comm_radius)

    def run(self) -> int:
        """Until stopped (0), the start refused (2) or the states' source lost (1)."""
        while not self.stopped:
            try:
                tick = self.ticks.get(timeout=1.0)
            except queue.Empty:
                if self.source_lost():
                    log.error("agent %s: the states' source (simulator or mocap bridge) has been gone for %.0f s: "
                              "ending", self.drone, SOURCE_GRACE)
                    return 1
                self._say_if_unrelayed()
                continue
            if tick is None:
                break
            while not self.ticks.empty():  # behind: skip to the newest tick
                newer = self.ticks.get()
                if newer is None:
                    self.stopped = True
                    break
                tick = newer
            if not self.stopped:
                self.step(tick)
        return 2 if self.refused else 0

    def close(self) -> None:
        with self.send_lock:  # a resend under way ends first; none starts after
            self.stopped = True
        self.token.undeclare()
        self.session.close()
