"""A communication range's relay (``swarm_common/nearby.py``): what the states' source sends each
agent, and that an agent hears it and nothing else (real Zenoh sessions, no flight)."""

from dataclasses import replace

import numpy as np
import pytest

from agent.factory import make_controller
from agent.process import AgentProcess
from swarm_common.bus import BadMessages, BusConfig, TickOrder, free_port, open_session
from swarm_common.nearby import NearbyRelay, publish_states, slots
from swarm_common.scenario import load_scenario
from swarm_common.wire import (
    MAX_INT, MAX_PAYLOAD, Keys, Nearby, NearbyPacker, PlanMsg, Sequencer, State, decode, encode, plan_body_bytes,
    state_body_bytes,
)
from conftest import wait_until

pytestmark = pytest.mark.timeout(60)  # a wait that never ends fails its test (mutation testing relies on it)

DRONES = ["cf1", "cf2", "cf3", "cf4"]


def state(drone: str, tick: int, x: float, y: float = 0.0) -> State:
    return State(drone=drone, tick=tick, t=tick * 0.1, pos=np.array([x, y, 1.5]), vel=np.zeros(3), seq=tick + 1)


def plan(drone: str, tick: int, horizon: int = 20) -> PlanMsg:
    return PlanMsg(drone=drone, tick=tick, t0=tick * 0.1, dt=0.1, states=np.zeros((horizon + 1, 6)))


@pytest.fixture
def relay():
    """A relay with a 1 m range on a session of its own (its plans fed through its callback)."""
    session = open_session(BusConfig(hub_port=free_port(), is_hub=True))
    out = NearbyRelay(session, Keys("relay-test"), DRONES, 1.0, 2, BadMessages("test"), TickOrder(0.1, keep_old=True))
    yield out
    out.close()
    session.close()


def test_each_drone_gets_itself_and_the_drones_within_range_in_drone_order(relay):
    states = [state("cf1", 3, 0.0), state("cf2", 3, 1.0), state("cf3", 3, np.nextafter(1.0, 9)), state("cf4", 3, 0.4)]
    msgs = {m.drone: m for m in relay.messages(states)}
    assert {d: m.heard() for d, m in msgs.items()} == {
        "cf1": ["cf1", "cf2", "cf4"], "cf2": ["cf2", "cf1", "cf3", "cf4"], "cf3": ["cf3", "cf2", "cf4"],
        "cf4": ["cf4", "cf1", "cf2", "cf3"]}
    assert all(m.tick == 3 and m.plans == [] for m in msgs.values())  # nobody has planned yet


def test_a_ticks_states_are_stamped_together_and_the_agents_messages_go_before_all_but_the_first_state(relay):
    """The loop's latency counts from the stamps (the sample), so every stamp comes first; each
    agent's Nearby goes out before the recorder's states (at 50 drones, 50 puts held them back),
    except the first state: the recorder reads the sender's clock from the quickest state, and the
    relay's time between stamp and put read as a 10 ms clock offset (at 20 drones)."""
    events = []

    class Publishers:
        def put(self, st, payload):
            assert decode(payload, State).stamp == st.stamp > 0
            events.append(("state", st.drone))

    stamped = []
    relay.publish = lambda states, to=None: (stamped.extend(s.stamp for s in states), events.append(("relay", len(states))))
    states = [state(d, 3, x) for d, x in zip(DRONES, (0.0, 0.5, 2.0, 2.4))]
    publish_states(states, Publishers(), Sequencer(), relay)
    assert events == [("state", "cf1"), ("relay", 4), ("state", "cf2"), ("state", "cf3"), ("state", "cf4")]
    assert all(stamp > 0 for stamp in stamped) and len(set(s.seq for s in states)) == 4
    events.clear()
    publish_states(states, Publishers(), Sequencer())  # without a range: the states alone, in drone order
    assert events == [("state", d) for d in DRONES]


def test_the_relay_picks_each_range_as_an_agent_checks_it_and_packs_each_message_as_encode_does():
    """Thirty drones, some a hair inside or outside another's range: each message names exactly the
    drones whose distance, as the agent works it out (``norm(pos - own, axis=1)``), is within the
    range; and its bytes, with each state and plan packed once for the tick, are ``encode``'s."""
    rng = np.random.default_rng(3)
    drones = [f"cf{i}" for i in range(1, 31)]
    pos = rng.uniform(0, 3, (30, 3))
    pos[1] = pos[0] + np.array([np.nextafter(1.0, 0), 0, 0])  # cf2 a hair inside cf1's 1 m range
    pos[2] = pos[0] + np.array([0, np.nextafter(1.0, 2), 0])  # cf3 a hair outside
    session = open_session(BusConfig(hub_port=free_port(), is_hub=True))
    relay = NearbyRelay(session, Keys("pack"), drones, 1.0, 3, BadMessages("test"), TickOrder(0.1, keep_old=True))
    try:
        for d in drones[::2]:
            relay._on_plan(PlanMsg(drone=d, tick=4, t0=0.4, dt=0.1, states=rng.normal(size=(21, 6))), "k")
        states = [State(drone=d, tick=5, t=0.5, pos=p, vel=rng.normal(size=3), seq=1) for d, p in zip(drones, pos)]
        msgs = relay.messages(states)
        packer, seq = NearbyPacker(), Sequencer()
        for i, msg in enumerate(msgs):
            dist = np.linalg.norm(pos - pos[i], axis=1)
            assert msg.heard()[1:] == [d for j, d in enumerate(drones) if j != i and dist[j] <= 1.0]
            assert packer.encode(seq.stamp(msg)) == encode(msg)
        assert "cf2" in msgs[0].heard() and "cf3" not in msgs[0].heard()
        for k in range(3):  # a packer kept across ticks: each new state is packed, even where a freed one lived
            st = State(drone="cf1", tick=6 + k, t=0.6 + 0.1 * k, pos=np.array([float(k), 0.0, 1.0]), vel=np.zeros(3))
            msg = Nearby(drone="cf1", tick=6 + k, radius=1.0, states=[st])
            assert packer.encode(msg) == encode(msg)
            del st, msg
        assert sum(len(m.plans) for m in msgs) > 20  # plans packed once, relayed in many messages
    finally:
        relay.close()
        session.close()


def test_a_slots_messages_are_the_whole_ticks_messages_of_its_drones():
    """With mission.phases the simulator relays a slot's drones only: their messages, bytes and all, are
    those the whole tick's relay makes for them (every drone's state counted as a neighbour's)."""
    rng = np.random.default_rng(5)
    drones = [f"cf{i}" for i in range(1, 21)]
    session = open_session(BusConfig(hub_port=free_port(), is_hub=True))
    relay = NearbyRelay(session, Keys("slots"), drones, 1.0, 3, BadMessages("test"), TickOrder(0.1, keep_old=True))
    try:
        for d in drones[1::2]:
            relay._on_plan(PlanMsg(drone=d, tick=2, t0=0.2, dt=0.1, states=rng.normal(size=(21, 6))), "k")
        states = [State(drone=d, tick=3, t=0.3, pos=p, vel=rng.normal(size=3), seq=1)
                  for d, p in zip(drones, rng.uniform(0, 2, (20, 3)))]
        whole = {m.drone: encode(m) for m in relay.messages(states)}
        for phases in (2, 3, 7):
            for slot in range(phases):
                to = {d for d, g in slots(drones, phases).items() if g == slot}
                assert {m.drone: encode(m) for m in relay.messages(states, to)} == {d: whole[d] for d in to}
        assert slots(drones, 3)["cf1"] == 0 and slots(drones, 3)["cf2"] == 1 and slots(drones, 3)["cf4"] == 0
    finally:
        relay.close()
        session.close()


def test_plans_relayed_are_each_drones_newest_before_the_tick_nearest_first(relay):
    for p in (plan("cf2", 2), plan("cf2", 3), plan("cf4", 1), plan("cf3", 2)):
        relay._on_plan(p, "k")
    states = [state("cf1", 3, 0.0), state("cf2", 3, 0.6), state("cf3", 3, 5.0), state("cf4", 3, 0.2)]
    own = relay.messages(states)[0]
    assert [(p.drone, p.tick) for p in own.plans] == [("cf4", 1), ("cf2", 2)]  # cf2's of tick 3 is not older
    again = decode(encode(Sequencer().stamp(own)), Nearby, set(DRONES))  # what the agent decodes
    assert again.heard() == ["cf1", "cf2", "cf4"] and [p.tick for p in again.plans] == [1, 2]


def test_a_message_holds_the_plans_that_fit_and_says_once_when_fewer_than_k(relay, caplog):
    long = 1000  # a horizon of 1000 steps: 54 KB a plan, one fits
    for d in ("cf2", "cf3", "cf4"):
        relay._on_plan(plan(d, 0, long), "k")
    states = [state("cf1", 1, 0.0), state("cf2", 1, 0.1), state("cf3", 1, 0.2), state("cf4", 1, 0.3)]
    for _ in range(2):
        own = relay.messages(states)[0]
        assert [p.drone for p in own.plans] == ["cf2"] and len(encode(own)) < 64 * 1024
    assert relay.short == 2 * 4 and caplog.text.count("holds the plans of only 1 drones") == 1  # every drone's, twice
    bare = Nearby(drone="cf1", tick=MAX_INT, states=states[:2], seq=MAX_INT, stamp=1.8e9)
    added = len(encode(replace(bare, plans=[plan("cf2", MAX_INT - 1, long)]))) - len(encode(bare))
    assert added <= plan_body_bytes("cf2", long + 1) <= added + 64  # what a plan adds, estimated: at most, and close


def test_a_message_holds_every_plan_that_fits_in_64_kib():
    """Six drones in range with plans of 200 steps (9.6 KB each): all six fit, and the message too."""
    drones = [f"cf{i}" for i in range(1, 8)]
    session = open_session(BusConfig(hub_port=free_port(), is_hub=True))
    relay = NearbyRelay(session, Keys("fit"), drones, 1.0, 6, BadMessages("test"), TickOrder(0.1, keep_old=True))
    try:
        for d in drones[1:]:
            relay._on_plan(plan(d, 0, 200), "k")
        own = relay.messages([state(d, 1, 0.1 * i) for i, d in enumerate(drones)])[0]
        assert len(own.plans) == 6 and relay.short == 0 and len(encode(own)) <= MAX_PAYLOAD
        last = own.states[-1].drone  # what one more drone in range adds, its plan with it: at most the estimates
        fewer = replace(own, states=own.states[:-1], plans=[p for p in own.plans if p.drone != last])
        assert len(encode(own)) - len(encode(fewer)) <= state_body_bytes(last) + plan_body_bytes(last, 201)
    finally:
        relay.close()
        session.close()


def test_an_agent_hears_its_nearby_message_over_the_bus_and_no_one_elses():
    """A relay's session and cf1's agent: cf1 gets the states and plans of those in its range."""
    scenario = load_scenario("forest-a").with_overrides(swarm={"comm_radius": 1.0})
    port = free_port()
    relay_session = open_session(BusConfig(hub_port=port, is_hub=True))
    relay = NearbyRelay(relay_session, Keys("hearing-test"), DRONES, 1.0, 3, BadMessages("test"),
                        TickOrder(0.1, keep_old=True, ceiling=lambda: MAX_INT))
    agent = AgentProcess("cf1", DRONES, make_controller("pf", scenario), np.zeros((0, 3)), 3, 0.5,
                         BusConfig(hub_port=port), "hearing-test", ready_wait=0.0, comm_radius=1.0)
    try:
        cf2 = open_session(BusConfig(hub_port=port))  # cf2's agent publishes its plan; the relay takes it in
        cf2.put(Keys("hearing-test").plan("cf2"), encode(Sequencer().stamp(plan("cf2", 0))))
        assert wait_until(lambda: "cf2" in relay.plans)
        cf2.close()
        states = [state("cf1", 1, 0.0), state("cf2", 1, 0.5), state("cf3", 1, 3.0), state("cf4", 1, 3.2)]

        def heard() -> bool:
            relay.publish(states)
            return wait_until(lambda: "cf2" in agent.states, 0.05)

        assert wait_until(heard, 5.0)
        assert sorted(agent.states) == ["cf1", "cf2"] and 0 in agent.plans["cf2"] and agent.near == ["cf2"]
        assert agent.overheard == 0 and agent.bad.total == 0
    finally:
        agent.close()
        relay.close()
        relay_session.close()


def test_the_relay_checks_the_plans_it_takes_in_as_every_receiver_does():
    """A plan of a tick the simulator has not published yet is forged (far ahead of its ceiling); a
    garbled one or another drone's on cf2's key is refused too: none is relayed."""
    port, keys = free_port(), Keys("relay-checks")
    session = open_session(BusConfig(hub_port=port, is_hub=True))
    bad = BadMessages("relay")
    relay = NearbyRelay(session, keys, DRONES, 1.0, 3, bad, TickOrder(0.1, keep_old=True, ceiling=lambda: 5))
    sender = open_session(BusConfig(hub_port=port))
    try:
        good = encode(Sequencer().stamp(plan("cf2", 5)))
        assert wait_until(lambda: sender.put(keys.plan("cf2"), good) or "cf2" in relay.plans, 5.0)
        for payload in (encode(plan("cf2", 6)), b"garbage", encode(plan("cf3", 4))):
            sender.put(keys.plan("cf2"), payload)
        assert wait_until(lambda: bad.total == 3), bad.reasons()
        assert set(bad.reasons()[keys.plan("cf2")]) == {"tick far ahead", "malformed", "wrong key"}
        assert list(relay.plans) == ["cf2"] and list(relay.plans["cf2"]) == [5]
    finally:
        sender.close()
        relay.close()
        session.close()
