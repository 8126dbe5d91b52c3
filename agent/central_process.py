"""``swarm central``: the paper's centralized NMPC as one process on the same wire contract.

It consumes every drone's state and publishes every drone's setpoint, plan and telemetry,
declaring a controller token per drone, so it drops in for the per-drone agents.
"""

from __future__ import annotations

import queue
import threading

import numpy as np

from agent.nmpc.central import CentralizedSolver
from agent.process import command_messages
from swarm_common.bus import (
    TRAFFIC, BadMessages, BusConfig, PhysicalBounds, TickOrder, open_session, subscribe, wait_matched,
)
from swarm_common.clock import host_name
from swarm_common.wire import Clock, Command, Keys, Sequencer, State, encode
from swarm_common.world import World


class CentralProcess:
    def __init__(self, world: World, drones: list[str], bus: BusConfig, swarm_id: str, wait: float = 2.0,
                 enforce_deadline: bool = False, ready_wait: float = 3.0) -> None:
        self.drones = drones
        self.solver = CentralizedSolver(world.scenario, world.obstacles, enforce_deadline=enforce_deadline)
        self.keys = Keys(swarm_id)
        self.wait = wait
        self.cond = threading.Condition()
        self.states: dict[str, State] = {}
        self.ticks: queue.Queue[int | None] = queue.Queue()
        self.bad = BadMessages("central")
        self.seq = Sequencer()
        self.host = host_name()
        self.session = open_session(bus)
        order = TickOrder(world.scenario.mission.dt)  # newest first; forged far-future ticks dropped
        self._subs = [
            subscribe(self.session, self.keys.state(), State, self._on_state, self.bad, set(drones), order=order,
                      bounds=PhysicalBounds.of_scenario(world.scenario)),
            subscribe(self.session, self.keys.clock(), Clock, self._on_clock, self.bad, order=order),
            subscribe(self.session, self.keys.cmd("**"), Command, self._on_cmd, self.bad),
        ]
        self.publishers = {(kind, d): self.session.declare_publisher(key(d)) for d in drones for kind, key in
                           (("setpoint", self.keys.setpoint), ("plan", self.keys.plan),
                            ("telemetry", self.keys.telemetry))}
        self.sent: list[tuple[tuple[str, str], bytes]] = []  # the newest tick's messages, encoded
        self.stepped = -1
        wait_matched([self.publishers["setpoint", drones[0]], self.publishers["telemetry", drones[0]]], ready_wait)
        self.tokens = [self.session.liveliness().declare_token(self.keys.alive("controller", d)) for d in drones]

    def _on_state(self, msg: State, key: str) -> None:
        with self.cond:
            self.states[msg.drone] = msg
            self.cond.notify_all()

    def _on_clock(self, msg: Clock, key: str) -> None:
        self.ticks.put(None if msg.done else msg.tick)

    def _on_cmd(self, msg: Command, key: str) -> None:
        if msg.target != "all":
            return  # one drone's command is not the whole swarm's
        if msg.command in ("stop", "emergency"):
            self.ticks.put(None)

    def step(self, tick: int) -> None:
        if tick <= self.stepped:  # the simulator repeats a tick it still waits for: send it again
            if tick == self.stepped:
                for key, payload in self.sent:
                    self.publishers[key].put(payload)
                    TRAFFIC.put_out(len(payload))
            return
        with self.cond:
            ready = self.cond.wait_for(lambda: all(d in self.states and self.states[d].tick >= tick
                                                   for d in self.drones), self.wait)
            if not ready:
                return
            snapshot = [self.states[d] for d in self.drones]
        t = snapshot[0].t
        pos = np.array([s.pos for s in snapshot])
        vel = np.array([s.vel for s in snapshot])
        # One process for every drone: its traffic rides on the first drone's telemetry only, so
        # that per-host sums count it once.
        traffic = TRAFFIC.counters()
        self.sent = [((msg.kind, drone), encode(self.seq.stamp(msg)))
                     for i, (drone, cmd) in enumerate(zip(self.drones, self.solver.solve(t, pos, vel)))
                     for msg in command_messages(drone, tick, t, cmd, bad_messages=self.bad.total, host=self.host,
                                                 **(traffic if i == 0 else {}))]
        for key, payload in self.sent:
            self.publishers[key].put(payload)
            TRAFFIC.put_out(len(payload))
        self.stepped = tick

    def run(self) -> int:
        while (tick := self.ticks.get()) is not None:
            self.step(tick)
        return 0

    def close(self) -> None:
        for token in self.tokens:
            token.undeclare()
        self.session.close()
