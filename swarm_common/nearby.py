"""A communication range's traffic, relayed by the states' source (docs/wire.md, "Nearby").

With ``swarm.comm_radius`` set, an agent hears only the drones within that range. The states'
source (the simulator's bridge, the mocap bridge) knows where every drone is, so each control
step it sends each agent one ``Nearby`` message on ``nearby/<drone>``: that drone's state, the
states of the drones within range, and the newest plans of the nearest of them, which it takes
in from ``plan/*`` as their agents publish them. An agent's traffic per step is then one
message whatever the swarm's size, and nobody declares or drops subscriptions as drones move
(each declaration costs every Zenoh peer CPU: docs/nmpc.md).
"""

from __future__ import annotations

import logging
import threading

import numpy as np
import zenoh

from swarm_common.bus import TRAFFIC, BadMessages, PhysicalBounds, StatePublishers, TickOrder, subscribe
from swarm_common.wire import (
    MAX_PAYLOAD, Keys, Nearby, NearbyPacker, PlanMsg, Sequencer, State, encode, plan_body_bytes,
    nearby_header_bytes, state_body_bytes,
)

log = logging.getLogger("swarm.nearby")


class NearbyRelay:
    """Per control step, one ``Nearby`` per drone: within ``radius`` (m), by the states it is given.

    States come in drone order, so a receiver that breaks distance ties by listing order (as
    ``agent/observation.py`` does) sees the drones in their id order. Plans go nearest first, as
    many as a message holds (``MAX_PAYLOAD``): the K nearest a controller chooses are always among them
    unless K plans of its horizon do not fit, which is logged once.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, drones: list[str], radius: float, neighbours: int,
                 bad: BadMessages, order: TickOrder, bounds: PhysicalBounds | None = None) -> None:
        """``neighbours``: the K a controller chooses (the plans a message must hold); ``order``:
        which plan ticks to believe (the simulator's ceiling: none newer than the states out)."""
        self.radius, self.neighbours = radius, neighbours
        self.lock = threading.Lock()
        self.plans: dict[str, dict[int, PlanMsg]] = {}  # drone -> tick -> plan (the last few ticks)
        self.publishers = {d: session.declare_publisher(keys.nearby(d)) for d in drones}
        self.sub = subscribe(session, keys.plan(), PlanMsg, self._on_plan, bad, set(drones), order=order,
                             bounds=bounds)
        self.sent = 0  # Nearby messages put
        self.short = 0  # messages that could not hold the plans of the K nearest
        self.seq = Sequencer()

    def _on_plan(self, msg: PlanMsg, key: str) -> None:
        with self.lock:
            history = self.plans.setdefault(msg.drone, {})
            history[msg.tick] = msg  # (a plan resent for a repeated lockstep tick files where it was)
            for old in [t for t in history if t < msg.tick - 3]:
                del history[old]

    def _plan_before(self, drone: str, tick: int) -> PlanMsg | None:
        """``drone``'s newest plan of a tick before ``tick``: what a step of ``tick`` uses (in
        lockstep the plan of tick-1, also when the simulator repeats a tick after some drones
        have made their plans of it). The caller holds the lock."""
        ticks = [t for t in self.plans.get(drone, ()) if t < tick]
        return self.plans[drone][max(ticks)] if ticks else None

    def messages(self, states: list[State], to: set[str] | None = None) -> list[Nearby]:
        """The Nearby message of each drone in ``states`` (one tick's, in drone order), or of those
        in ``to`` (a slot's, ``mission.phases``): every drone's state counts as a neighbour's."""
        if not states:
            return []
        pos = np.array([s.pos for s in states])
        tick = states[0].tick
        owners = list(range(len(states))) if to is None else [i for i, s in enumerate(states) if s.drone in to]
        # Row r: the distances from drone owners[r], as agent/observation.py's choose_neighbours works them
        # out (``norm(pos - pos[i], axis=1)``: the same differences and sums, so the same bits), all at once.
        dist = np.linalg.norm(pos[None, :, :] - pos[owners, None, :], axis=2)
        rows, cols = np.nonzero(dist <= self.radius)
        within: list[list[int]] = [[] for _ in owners]
        for r, j in zip(rows.tolist(), cols.tolist()):  # (row by row, each in drone order)
            if owners[r] != j:
                within[r].append(j)
        heard = sorted({j for near in within for j in near})
        with self.lock:
            plans = {j: self._plan_before(states[j].drone, tick) for j in heard}
        sizes = [state_body_bytes(s.drone) for s in states]
        out = []
        for r, i in enumerate(owners):
            own = states[i]
            near, row = within[r], dist[r].tolist()
            budget = MAX_PAYLOAD - nearby_header_bytes(own.drone) - sizes[i] - sum(sizes[j] for j in near)
            relayed = []
            for j in sorted(near, key=row.__getitem__):  # (stable: ties in drone order)
                plan = plans[j]
                if plan is None:
                    continue
                budget -= plan_body_bytes(plan.drone, len(plan.states))
                if budget < 0:
                    if len(relayed) < self.neighbours:
                        self.short += 1
                        if self.short == 1:
                            log.warning("a Nearby message holds the plans of only %d drones, fewer than the %d "
                                        "neighbours a controller chooses: shorten the horizon or the range", len(relayed),
                                        self.neighbours)
                    break
                relayed.append(plan)
            out.append(Nearby(drone=own.drone, tick=own.tick, radius=self.radius,
                              states=[own, *(states[j] for j in near)], plans=relayed))
        return out

    def publish(self, states: list[State], to: set[str] | None = None) -> None:
        """Put each drone's Nearby message, or those of the drones ``to`` (``states``: one tick's,
        stamped, in drone order)."""
        packer = NearbyPacker()  # (each state and plan packed once, whatever the messages it is in)
        for msg in self.messages(states, to):
            payload = packer.encode(self.seq.stamp(msg))
            self.publishers[msg.drone].put(payload)
            TRAFFIC.put_out(len(payload))
            self.sent += 1

    def close(self) -> None:
        self.sub.undeclare()
        for pub in self.publishers.values():
            pub.undeclare()


def slots(drones: list[str], phases: int) -> dict[str, int]:
    """Each drone's slot of the control period (``mission.phases``): the i-th drone's (in the given order, the 0th first) is i mod phases."""
    return {d: i % phases for i, d in enumerate(drones)}


def publish_states(states: list[State], publishers: StatePublishers, seq: Sequencer,
                   relay: NearbyRelay | None = None, relay_to: set[str] | None = None) -> None:
    """One tick's states from a states' source (in drone order), stamped together, as the one sample
    they are; then, with a range, each agent's Nearby message (``relay``: its step waits on it), and
    only then the drones' own State messages on their cells' keys (the recorder's and the view's:
    at 50 drones the 50 puts before them held back every agent's input by milliseconds). The loop's
    latency counts from the states' stamps. The first state goes out at once, before the relay: the
    recorder reads the sender's clock from the quickest states (``state_sender_ahead_ms``), and the
    relay's milliseconds between stamp and put would read as a clock offset. ``relay_to``: only
    these drones' Nearby messages (the first slot's of a period, ``mission.phases``)."""
    for state in states:
        seq.stamp(state)
    if states:
        publishers.put(states[0], encode(states[0]))
    if relay is not None:
        relay.publish(states, relay_to)
    for state in states[1:]:
        publishers.put(state, encode(state))
