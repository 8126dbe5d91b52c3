"""What one bus agent says and refuses on the bus, beyond tests/test_agent_process.py: its own
liveliness token, the sources it trusts, each subscription's refusals by their reason, plans
filed by tick, and what its first steps leave as they were. A real Zenoh session in this process;
mutation testing found each rule unchecked."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import zenoh

from swarm_common.bus import MALFORMED, BadMessages, BusConfig, open_session, subscribe, watch_liveliness
from swarm_common.wire import Clock, PlanMsg, State, encode
from conftest import wait_until
from test_agent_process import (  # noqa: F401 (bus, lockstep_agent, realtime_agent: fixtures)
    DRONES, agent_on, bus, hear_everyone, lockstep_agent, plan, realtime_agent, state)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(60)]


def test_its_token_is_up_on_its_drones_key_while_it_runs_and_gone_once_closed(bus):
    """The radio bridge and the other agents trust this token alone to know that cf1's controller
    is alive."""
    seen: list[tuple[str, str]] = []
    watch = watch_liveliness(bus.session, bus.keys.alive("controller"),
                             lambda s: seen.append((str(s.key_expr), "PUT" if s.kind == zenoh.SampleKind.PUT else "DELETE")),
                             history=True)
    agent = agent_on(bus, True)
    try:
        assert wait_until(lambda: (bus.keys.alive("controller", "cf1"), "PUT") in seen), seen
    finally:
        agent.close()
    assert wait_until(lambda: (bus.keys.alive("controller", "cf1"), "DELETE") in seen), seen
    assert {key for key, _ in seen} == {bus.keys.alive("controller", "cf1")}
    watch.undeclare()


def test_a_mocap_bridge_is_a_states_source_as_the_simulator_is(bus):
    token = bus.session.liveliness().declare_token(bus.keys.alive("mocap", "lab"))
    agent = agent_on(bus, False)
    try:
        assert wait_until(lambda: agent.sources == {"mocap/lab"})
        token.undeclare()
        assert wait_until(lambda: not agent.sources and agent.sources_gone_since is not None)
    finally:
        agent.close()


def test_each_subscription_refuses_another_kind_and_unknown_drones_as_malformed(bus):
    """Refused by the decoder, for what the key says must come there; not let through to fail later."""
    keys = bus.keys
    agent = agent_on(bus, True)
    try:
        own = state("cf1", 1)
        assert bus.put_until(keys.state_of(own), encode(own), lambda: "cf1" in agent.states)
        cases = {keys.clock(): encode(state("cf2", 1)), keys.cmd("cf1"): encode(plan("cf2", 1)),
                 keys.plan("cf2"): encode(state("cf2", 1)),
                 keys.plan("cf9"): encode(PlanMsg(drone="cf9", tick=1, t0=0.1, dt=0.1,
                                                  states=np.tile([0.3, 0, 1.5, 0, 0, 0], (21, 1))))}  # not of this swarm
        for key, payload in cases.items():
            bus.session.put(key, payload)
        assert wait_until(lambda: agent.bad.total == len(cases)), agent.bad.reasons()
        assert agent.bad.reasons() == {key: {MALFORMED: 1} for key in cases}
        assert "cf9" not in agent.plans and "cf2" not in agent.plans and agent.clock_tick == -1
    finally:
        agent.close()


def test_plans_are_filed_by_tick_so_a_late_older_one_is_kept_too(bus):
    """A plan resent for a repeated lockstep tick may arrive after a newer one: it is the plan of
    its tick, and a neighbour of that tick needs it."""
    keys = bus.keys
    agent = agent_on(bus, True)
    try:
        assert bus.put_until(keys.plan("cf2"), encode(plan("cf2", 5)), lambda: 5 in agent.plans.get("cf2", {}))
        assert bus.put_until(keys.plan("cf2"), encode(plan("cf2", 4)), lambda: 4 in agent.plans["cf2"])
        assert sorted(agent.plans["cf2"]) == [4, 5] and agent.bad.total == 0
    finally:
        agent.close()


def test_the_first_steps_leave_the_controller_as_it_is(lockstep_agent):
    """Only a drone the simulator wrote off and took back has its controller reset; a new one not."""
    agent = lockstep_agent
    for tick in (0, 1, 2):
        hear_everyone(agent, tick)
        assert agent.step(tick)
    assert agent.controller.resets == 0 and len(agent.controller.steps) == 3


def test_after_a_step_that_made_a_plan_lockstep_waits_for_the_neighbours_plans(lockstep_agent):
    """Every drone flies the same controller: one whose last step made a plan expects its
    neighbours' plans of that tick before the next step (tick 0 is not the only one that waits)."""
    agent = lockstep_agent
    hear_everyone(agent, 0)
    assert agent.step(0) and agent.plans_expected is True
    for d in DRONES:
        agent._on_state(state(d, 1), "k")
    agent._on_clock(Clock(tick=1, t=0.1), "k")
    stepped: list[bool] = []
    thread = threading.Thread(target=lambda: stepped.append(agent.step(1)), daemon=True)
    thread.start()
    thread.join(0.5)
    assert thread.is_alive() and not stepped  # the plans of tick 0 are still on their way
    for d in DRONES[1:]:
        agent._on_plan(plan(d, 0), "k")
    thread.join(5.0)
    assert stepped == [True] and len(agent.controller.steps) == 2



def test_only_tick_0_counts_a_neighbour_without_a_plan_as_a_flockmate(realtime_agent):
    """At tick 0 nobody has planned yet; from tick 1 on, a neighbour without a plan is stale and
    only an obstacle."""
    agent = realtime_agent
    for tick in (0, 1):
        agent._on_state(state("cf1", tick), "k")
        agent._on_state(state("cf2", tick), "k")
        obs = agent.observation(tick)
        (cf2,) = [n for n in obs.neighbours if n.drone == "cf2"]
        assert (tick, cf2.cooperative, agent.stale_count) == (tick, tick == 0, tick)


def test_a_zenoh_thread_keeps_its_python_thread_state_from_one_message_to_the_next(bus):
    """pyo3 would build and tear down a Python thread state for every callback on a Zenoh thread
    (its frame stack mapped and unmapped each time); ``subscribe`` keeps it. Seen from Python: a
    thread-local value set in one callback is still there in the next one on that thread."""
    local, counts, arrived = threading.local(), {}, []

    def handler(msg: State, key: str) -> None:
        local.count = getattr(local, "count", 0) + 1
        counts[threading.get_ident()] = local.count
        arrived.append(msg.tick)

    session = open_session(BusConfig(hub_port=bus.port))
    try:
        sub = subscribe(session, bus.keys.state(), State, handler, BadMessages("test"), set(DRONES))
        first = state("cf2", 0)
        assert bus.put_until(bus.keys.state_of(first), encode(first), lambda: counts)
        for tick in range(1, 30):
            msg = state("cf2", tick)
            bus.session.put(bus.keys.state_of(msg), encode(msg))
        assert wait_until(lambda: len(arrived) >= 30)
        assert max(counts.values()) >= 10, counts  # (a fresh thread state per callback: 1 on every thread)
        sub.undeclare()
    finally:
        session.close()
