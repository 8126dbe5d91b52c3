"""What one agent with a communication range keeps of what it hears (a real Zenoh session, no flight)."""

import numpy as np
import pytest

from agent.factory import make_controller
from agent.process import AgentProcess, Hearing
from swarm_common.bus import BusConfig, free_port
from swarm_common.scenario import load_scenario
from swarm_common.wire import PlanMsg, State, cells_within

pytestmark = pytest.mark.timeout(60)  # a wait that never ends fails its test (mutation testing relies on it)


@pytest.fixture
def agent(request):
    """cf1's agent, range 1.0 m (lockstep margin 1.26 m), on a bus of its own."""
    lockstep = getattr(request, "param", True)
    scenario = load_scenario("forest-a").with_overrides(swarm={"comm_radius": 1.0})
    drones = ["cf1", "cf2", "cf3", "cf4"]
    proc = AgentProcess("cf1", drones, make_controller("pf", scenario), np.zeros((0, 3)), 3, 0.5,
                        BusConfig(hub_port=free_port(), is_hub=True), "hearing-test", lockstep=lockstep,
                        ready_wait=0.0, hearing=Hearing.from_scenario(scenario, lockstep),
                        starts={"cf1": np.array([0.0, 0.0, 1.5]), "cf2": np.array([0.5, 0.0, 1.5]),
                                "cf3": np.array([9.0, 0.0, 1.5]), "cf4": np.array([0.0, 0.8, 1.5])})
    yield proc
    proc.close()


def state(drone, tick, x, y=0.0, seq=None, in_range=()):
    return State(drone=drone, tick=tick, t=tick * 0.1, pos=np.array([x, y, 1.5]), vel=np.zeros(3),
                 in_range=list(in_range), seq=seq if seq is not None else tick + 1, stamp=float(tick))


def test_it_subscribes_to_the_cells_and_plans_near_its_start(agent):
    assert set(agent.cell_subs) == cells_within([0.0, 0.0], agent.hearing.heard + 0.25)
    assert set(agent.plan_subs) == {"cf2", "cf4"}  # cf3 starts 9 m away


def test_a_drone_heard_beyond_range_is_forgotten_and_counted(agent):
    agent._on_state(state("cf1", 3, 0.0), "k")
    agent._on_state(state("cf2", 3, 0.6), "k")
    agent._on_plan(PlanMsg(drone="cf2", tick=3, t0=0.3, states=np.tile([0.6, 0, 1.5, 0, 0, 0], (21, 1))), "k")
    assert "cf2" in agent.states and 3 in agent.plans["cf2"] and agent.received == 3
    agent._on_state(state("cf2", 4, 2.5), "k")  # beyond 1.0 + 1.26 m
    assert "cf2" not in agent.states and "cf2" not in agent.plans and agent.overheard == 1
    agent._follow(np.array([0.0, 0.0, 1.5]))
    assert "cf2" in agent.plan_subs  # 2.5 m: within the kept radius (1.0 + 2 x 1.26), so still subscribed


def test_a_late_state_from_beyond_range_does_not_erase_a_newer_one(agent):
    agent._on_state(state("cf1", 5, 0.0), "k")
    agent._on_state(state("cf2", 5, 0.6), "k")
    agent._on_state(state("cf2", 2, 3.0), "k")  # an old state, reordered, from far away
    assert agent.states["cf2"].tick == 5 and agent.overheard == 0


def test_its_own_state_counts_once_though_it_comes_on_two_keys(agent):
    own = state("cf1", 1, 0.0)
    agent._on_state(own, "own key")
    agent._on_state(own, "cell key")
    assert agent.received == 1


def test_lockstep_chooses_among_the_drones_the_state_names_in_range(agent):
    agent._on_state(state("cf2", 7, 0.5), "k")
    agent._on_state(state("cf4", 7, 0.0, 0.8), "k")
    agent._on_state(state("cf3", 6, 0.3), "k")  # near, but of an older tick
    own = state("cf1", 7, 0.0, in_range=["cf2", "cf3"])
    agent._on_state(own, "k")
    assert agent._candidates(own) == ["cf2"]  # cf4 not named; cf3 not of this tick
    assert agent._needed(7) == ["cf1", "cf2", "cf3"]


@pytest.mark.parametrize("agent", [False], indirect=True)
def test_real_time_chooses_the_drones_heard_lately_in_drone_order(agent):
    agent._on_state(state("cf4", 10, 0.0, 0.8), "k")
    agent._on_state(state("cf2", 10, 0.5), "k")
    agent._on_state(state("cf3", 2, 0.3), "k")  # 0.8 s old: past plan_timeout
    own = state("cf1", 10, 0.0)
    agent._on_state(own, "k")
    assert agent._candidates(own) == ["cf2", "cf4"]
    assert agent._chosen_neighbours(own) == ["cf2", "cf4"]
    agent._on_state(state("cf4", 11, 0.0, 1.1), "k")  # still heard, but now beyond 1.0 m
    assert agent._chosen_neighbours(own) == ["cf2"]


def test_a_chosen_drone_whose_plans_it_did_not_hear_yet_is_subscribed_to_before_the_wait(agent):
    """cf3 started 9 m away and came near while cf1 was not stepping (frozen, or written off): cf1
    subscribes to its plans before it waits for them, so the simulator's repeats can reach it."""
    assert "cf3" not in agent.plan_subs
    agent._on_state(state("cf3", 4, 0.4), "k")
    agent._on_state(state("cf1", 4, 0.0, in_range=["cf3"]), "k")
    agent.plans_expected = False  # (no plan of tick 3 is coming in this test: do not wait for it)
    obs = agent.observation(4)
    assert [n.drone for n in obs.neighbours] == ["cf3"] and "cf3" in agent.plan_subs
