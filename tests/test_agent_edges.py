"""One bus agent at the edges its other tests leave: a drone that comes back into range many ticks
on, a lossy link, a start before any states' source is up, the first ticks of a real-time run, the
traffic counters it publishes. A real Zenoh session in this process, as in tests/test_agent_process.py
(whose helpers these tests use); mutation testing found each rule unchecked."""

from __future__ import annotations

import pytest

from agent.process import AgentProcess
from swarm_common.bus import TRAFFIC, Impairment
from swarm_common.wire import Command, encode
from conftest import wait_until
from test_agent_process import Outbox, agent_on, bus, make_agent, nearby, plan, ranged, state  # noqa: F401 (bus, ranged: fixtures)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(60)]


def test_a_drone_back_in_range_many_ticks_on_is_heard_at_once(ranged, bus):
    """Out of range, a drone is no candidate: when it comes back, 200 ticks later, its state and
    plan are taken at once, neither refused nor mixed with what it sent before it left."""
    agent, key = ranged, bus.keys.nearby("cf1")
    first = nearby(2, "cf2", plans=("cf2",))
    assert bus.put_until(key, encode(first), lambda: 1 in agent.plans.get("cf2", {}))
    for tick in range(3, 204, 10):  # cf2 away; its own drone flies on (each step within the slack)
        alone = nearby(tick)
        assert bus.put_until(key, encode(alone), lambda: agent.states["cf1"].tick == tick)
        assert agent.near == [] and agent._candidates(agent.states["cf1"]) == []
    back = nearby(204, "cf2", plans=("cf2",))
    assert bus.put_until(key, encode(back), lambda: 203 in agent.plans.get("cf2", {}))
    assert agent.near == ["cf2"] and agent.states["cf2"].tick == 204 and list(agent.plans["cf2"]) == [203]
    assert agent.bad.total == 0


def test_with_a_range_the_lossy_link_drops_or_delays_each_relayed_neighbour_never_its_own_state(bus):
    """``--impair`` with a communication range: each neighbour's state and plan in a Nearby message
    cross the lossy link on their own; the drone's own state always arrives, at once."""
    lost = agent_on(bus, False, comm_radius=1.0, impairment=Impairment(drop=1.0))
    late = agent_on(bus, False, comm_radius=1.0, impairment=Impairment(delayed=1.0, delay=0.3))
    try:
        for agent in (lost, late):
            agent._on_nearby(nearby(5, "cf2", "cf3", plans=("cf2",)), "k")
            assert agent.states["cf1"].tick == 5 and agent.near == [] and "cf2" not in agent.states
        late._on_nearby(nearby(6, "cf3"), "k")  # the next step comes before the delayed neighbours of tick 5
        assert wait_until(lambda: late.states.get("cf3") is not None and late.states["cf3"].tick == 6, 5.0)
        assert late.near == ["cf3"]  # tick 6's: a candidate; cf2's state of tick 5 came late, kept, no candidate
        assert late.states["cf2"].tick == 5 and 4 in late.plans["cf2"]
        assert lost.near == [] and lost.plans == {} and lost.received == 1
        assert late.received == 2 + 3 + 1  # own states, neighbours' states, cf2's plan
    finally:
        lost.close()
        late.close()


@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "realtime"])
def test_a_lossy_link_loses_the_neighbours_messages_but_never_the_drones_own_state(bus, lockstep):
    """The test harness's impairment (``--impair``): every neighbour's state and plan dropped at
    ``drop=1``, while the drone's own state, which comes from its own mocap or simulator, arrives."""
    agent = agent_on(bus, lockstep, impairment=Impairment(drop=1.0))
    keys = bus.keys
    try:
        first = state("cf1", 1)
        assert bus.put_until(keys.state_of(first), encode(first), lambda: "cf1" in agent.states)
        for _ in range(20):
            bus.session.put(keys.state_of(state("cf2", 1)), encode(state("cf2", 1)))
            bus.session.put(keys.plan("cf2"), encode(plan("cf2", 1)))
        marker = state("cf1", 2)  # sent after them: once it is in, they have been handled
        assert bus.put_until(keys.state_of(marker), encode(marker), lambda: agent.states["cf1"].tick == 2)
        assert "cf2" not in agent.states and "cf2" not in agent.plans and agent.bad.total == 0
        assert wait_until(lambda: agent.lossy["impaired"].dropped == 40)  # dropped on the way, every one
    finally:
        agent.close()


@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "realtime"])
def test_an_agent_started_before_any_source_is_up_has_not_lost_it(lockstep, monkeypatch):
    """Started with no simulator or mocap bridge up yet: nothing was lost, so it waits and goes on,
    however long (the grace time set to nothing: still not lost)."""
    monkeypatch.setattr("agent.process.SOURCE_GRACE", 0.0)
    agent = make_agent(lockstep)
    try:
        agent._on_cmd(Command(target="all", command="start"), "k")
        assert agent.started and not agent.sources
        assert agent.source_lost() is False
    finally:
        agent.close()


def test_real_time_acts_on_the_first_two_ticks():
    agent = make_agent(False)
    try:
        for tick in (0, 1):
            agent._on_state(state("cf1", tick), "k")
        assert [agent.ticks.get(timeout=1.0) for _ in range(2)] == [0, 1]
    finally:
        agent.close()


def test_the_telemetry_carries_this_processes_traffic_counters():
    """``messages_in``, ``bytes_in``, ``messages_out``, ``bytes_out``: the process's totals just
    before the step (a receiver adds up their differences)."""
    agent: AgentProcess = make_agent(False)
    outbox = Outbox(agent)
    try:
        agent._on_state(state("cf1", 1), "k")
        assert agent.step(1)  # puts its three messages: the counters are not all zero
        outbox.take(3)
        assert wait_until(lambda: 1 in agent.plans.get("cf1", {}))  # its own plan came back to it: counted in
        agent._on_state(state("cf1", 2), "k")
        before = TRAFFIC.counters()
        assert agent.step(2)
        telemetry = next(m for m in outbox.take(3) if m.kind == "telemetry")
        assert before["messages_out"] >= 3 and before["bytes_out"] > 0
        assert {name: getattr(telemetry, name) for name in before} == before
    finally:
        outbox.close()
        agent.close()

