"""``swarm agent --drone cf3``: one drone's brain, knowing only what arrives on the bus.

Subscribes to every drone's state and plan; on each clock tick (lockstep) or each new own state
(real time) it picks its K nearest neighbours, uses their latest plans when fresh (their state
at constant velocity otherwise; the rule is ``agent/observation.py``), runs its controller, and
publishes setpoint, plan, telemetry.
In lockstep, tick k uses the neighbours' plans of tick k-1 and waits for them up to a deadline.
A neighbour counts as cooperative until its controller's liveliness token is seen to go, so the
order in which tokens propagate at start-up cannot change what tick 0 computes.
"""

from __future__ import annotations

import logging
import queue
import threading
import time

import numpy as np
import zenoh

from agent.controller import ControlOutput, Controller, Observation, Plan
from agent.observation import Heard, build_observation, choose_neighbours
from swarm_common.bus import (
    BadMessages, BusConfig, ImpairedLink, Impairment, open_session, subscribe, wait_matched,
)
from swarm_common.wire import Clock, Keys, Message, PlanMsg, Sequencer, Setpoint, State, Telemetry, encode
from swarm_common.wire import Command

log = logging.getLogger("swarm.agent")


def command_messages(drone: str, tick: int, t: float, cmd: ControlOutput, bad_messages: int = 0,
                     stale_neighbours: int = 0, received: int = 0) -> list[Message]:
    """What a controller publishes per drone and step: setpoint, plan (if any), telemetry."""
    out: list[Message] = [Setpoint(drone=drone, tick=tick, t=t, acc=cmd.acc)]
    if cmd.plan is not None:
        out.append(PlanMsg(drone=drone, tick=tick, t0=cmd.plan.t0, dt=cmd.plan.dt, states=cmd.plan.states))
    s = cmd.stats
    out.append(Telemetry(drone=drone, tick=tick, solve_time=s.solve_time, iterations=s.iterations,
                         status=s.status, violation=s.violation, bad_messages=bad_messages,
                         stale_neighbours=stale_neighbours, received=received))
    return out


class AgentProcess:
    def __init__(self, drone: str, drones: list[str], controller: Controller, obstacles: np.ndarray,
                 neighbours: int, plan_timeout: float, bus: BusConfig, swarm_id: str,
                 lockstep: bool = True, plan_wait: float = 1.0, impairment: Impairment | None = None,
                 ready_wait: float = 3.0) -> None:
        if drone not in drones:
            raise ValueError(f"unknown drone {drone!r}; this swarm has {', '.join(drones)}")
        self.drone, self.drones = drone, list(drones)
        self.controller = controller
        self.obstacles = obstacles
        self.k = neighbours
        self.plan_timeout = plan_timeout
        self.lockstep = lockstep
        self.plan_wait = plan_wait
        self.keys = Keys(swarm_id)
        self.cond = threading.Condition()
        self.states: dict[str, State] = {}
        self.plans: dict[str, dict[int, PlanMsg]] = {}  # drone -> tick -> plan (last few ticks)
        self.gone: set[str] = set()  # controllers whose liveliness token went away
        self.ticks: queue.Queue[int | None] = queue.Queue()
        self.stopped = False
        self.bad = BadMessages(f"agent {drone}")
        self.seq = Sequencer()
        self.stale_count = 0
        self.received = 0  # states and plans taken in (the traffic this agent's cost depends on)
        self.last_tick = -1
        known = set(self.drones)
        # Test harness: the neighbours' states and plans cross a lossy link (own state does not).
        lossy = dict(impaired=ImpairedLink(impairment), spared=frozenset({drone})) if impairment else {}
        self.session = open_session(bus)
        self._subs = [
            subscribe(self.session, self.keys.state(), State, self._on_state, self.bad, known, **lossy),
            subscribe(self.session, self.keys.plan(), PlanMsg, self._on_plan, self.bad, known, **lossy),
            subscribe(self.session, self.keys.clock(), Clock, self._on_clock, self.bad),
            subscribe(self.session, self.keys.cmd("**"), Command, self._on_cmd, self.bad),
            self.session.liveliness().declare_subscriber(self.keys.alive("controller"), self._on_alive, history=True),
        ]
        self.publishers = {kind: self.session.declare_publisher(key(drone)) for kind, key in
                           (("setpoint", self.keys.setpoint), ("plan", self.keys.plan),
                            ("telemetry", self.keys.telemetry))}
        self.sent: dict[int, list[tuple[str, bytes]]] = {}  # lockstep: the last two ticks' messages, encoded
        self.stepped = -1  # the newest tick computed
        # Ready once the simulator's and recorder's subscriptions have reached this session (if any
        # run within a few seconds): the first setpoint and telemetry then reach them.
        wait_matched([self.publishers["setpoint"], self.publishers["telemetry"]], ready_wait)
        self.token = self.session.liveliness().declare_token(self.keys.alive("controller", drone))

    # --- bus callbacks ------------------------------------------------------------------
    def _on_state(self, msg: State, key: str) -> None:
        with self.cond:
            self.received += 1
            previous = self.states.get(msg.drone)
            if previous is not None and previous.tick > msg.tick:
                return  # a late (reordered) state never replaces a newer one
            self.states[msg.drone] = msg
            self.cond.notify_all()
        if not self.lockstep and msg.drone == self.drone and msg.tick > self.last_tick:
            self.last_tick = msg.tick  # real time: act once per control step, on its first state
            self.ticks.put(msg.tick)

    def _on_plan(self, msg: PlanMsg, key: str) -> None:
        with self.cond:
            self.received += 1
            history = self.plans.setdefault(msg.drone, {})
            history[msg.tick] = msg
            for old in [t for t in history if t < msg.tick - 3]:
                del history[old]
            self.cond.notify_all()

    def _plan_for(self, drone: str, tick: int) -> PlanMsg | None:
        """Lockstep: the neighbour's plan of tick-1 exactly; real time: its newest plan."""
        history = self.plans.get(drone, {})
        usable = [t for t in history if not self.lockstep or t <= tick - 1]
        return history[max(usable)] if usable else None

    def _on_clock(self, msg: Clock, key: str) -> None:
        if msg.done:
            self.stop()
        elif self.lockstep:
            self.ticks.put(msg.tick)

    def _on_cmd(self, msg: Command, key: str) -> None:
        if msg.target not in ("all", self.drone):
            return  # another drone's command
        if msg.command in ("stop", "emergency"):
            self.stop()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        drone = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.cond:
            (self.gone.discard if sample.kind == zenoh.SampleKind.PUT else self.gone.add)(drone)
            self.cond.notify_all()

    def stop(self) -> None:
        self.stopped = True
        self.ticks.put(None)

    # --- one control step ---------------------------------------------------------------
    def _chosen_neighbours(self, own: State) -> list[str]:
        others = [d for d in self.drones if d != self.drone and d in self.states]
        if not others:
            return []
        nearest = choose_neighbours(own.pos, np.array([self.states[d].pos for d in others]), self.k)
        return [others[j] for j in nearest]

    def observation(self, tick: int) -> Observation | None:
        """Wait for own state of ``tick`` and (lockstep) neighbours' plans of tick-1, then build."""
        end = time.perf_counter() + self.plan_wait
        # Lockstep: every drone's state of this tick (callbacks may deliver them in any order).
        needed = self.drones if self.lockstep else [self.drone]

        def states_in() -> bool:
            return all(d in self.states and self.states[d].tick >= tick for d in needed)

        with self.cond:
            if not self.cond.wait_for(lambda: self.stopped or states_in(), self.plan_wait):
                if not (self.drone in self.states and self.states[self.drone].tick >= tick):
                    return None
            if self.stopped:
                return None
            own = self.states[self.drone]
            chosen = self._chosen_neighbours(own)
            if self.lockstep and tick > 0:
                def plans_in() -> bool:
                    return all(d in self.gone or tick - 1 in self.plans.get(d, {}) for d in chosen)
                self.cond.wait_for(lambda: self.stopped or plans_in(), max(0.0, end - time.perf_counter()))
            heard = []
            for d in chosen:
                st, pm = self.states[d], self._plan_for(d, tick)
                plan = Plan(pm.t0, pm.dt, pm.states) if pm is not None else None
                heard.append(Heard(d, st.t, st.pos, st.vel, plan, alive=d not in self.gone))
        obs, stale = build_observation(own.t, own.pos, own.vel, heard, self.obstacles, self.plan_timeout,
                                       first_step=tick == 0)
        self.stale_count += stale
        return obs

    def step(self, tick: int) -> bool:
        if self.lockstep and tick <= self.stepped:
            # The simulator repeats a tick whose setpoints it still waits for (a message lost while
            # the mesh formed): send this tick's messages, and the plan of the one before, again.
            if tick == self.stepped:
                previous_plan = [(kind, payload) for kind, payload in self.sent.get(tick - 1, []) if kind == "plan"]
                for kind, payload in previous_plan + self.sent.get(tick, []):
                    self.publishers[kind].put(payload)
            return True
        obs = self.observation(tick)
        if obs is None:
            return False
        cmd = self.controller.compute(obs)
        out = [(msg.kind, encode(self.seq.stamp(msg))) for msg in
               command_messages(self.drone, tick, obs.t, cmd, self.bad.total, self.stale_count, self.received)]
        for kind, payload in out:
            self.publishers[kind].put(payload)
        self.stepped = tick
        self.sent = {k: v for k, v in self.sent.items() if k == tick - 1} | {tick: out}
        return True

    def run(self) -> int:
        while not self.stopped:
            tick = self.ticks.get()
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
        return 0

    def close(self) -> None:
        self.token.undeclare()
        self.session.close()
