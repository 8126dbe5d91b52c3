"""What one bus agent (no communication range) puts in its controller's observation: the K nearest
of more drones than K + 1, fresh plans used and stale ones not, drones the simulator wrote off
treated as gone, a cold start when it comes back. A real Zenoh session, no flight."""

import numpy as np
import pytest

from agent.factory import make_controller
from agent.process import AgentProcess
from swarm_common.bus import BusConfig, free_port
from swarm_common.scenario import load_scenario
from swarm_common.wire import Clock, PlanMsg, State

DRONES = ["cf1", "cf2", "cf3", "cf4", "cf5", "cf6"]
X = {"cf1": 0.0, "cf2": 2.0, "cf3": 0.5, "cf4": 3.0, "cf5": 1.0, "cf6": 1.5}  # nearest to cf1: cf3, cf5, cf6


@pytest.fixture(params=[False, True], ids=["realtime", "lockstep"])
def agent(request):
    scenario = load_scenario("forest-a")
    proc = AgentProcess("cf1", DRONES, make_controller("pf", scenario), np.zeros((0, 3)), 3, 0.5,
                        BusConfig(hub_port=free_port(), is_hub=True), "choice-test", lockstep=request.param,
                        plan_wait=0.05, ready_wait=0.0)
    yield proc
    proc.close()


def hear_all(agent, tick: int, plan_age_ticks: dict[str, int] | None = None) -> None:
    """Every drone's state of ``tick``; a plan from each other drone made ``plan_age_ticks`` ticks ago (1: fresh)."""
    for d, x in X.items():
        agent._on_state(State(drone=d, tick=tick, t=tick * 0.1, pos=np.array([x, 0.0, 1.5]), vel=np.zeros(3),
                              seq=tick + 1, stamp=float(tick)), "k")
    for d, age in (plan_age_ticks or {}).items():
        t0 = (tick - age) * 0.1
        agent._on_plan(PlanMsg(drone=d, tick=tick - age, t0=t0, dt=0.1,
                               states=np.tile([X[d], 0.0, 1.5, 0.0, 0.0, 0.0], (21, 1))), "k")


def test_the_k_nearest_of_many_are_chosen_nearest_first(agent):
    hear_all(agent, 10)
    assert agent._chosen_neighbours(agent.states["cf1"]) == ["cf3", "cf5", "cf6"]
    obs = agent.observation(10)
    assert [n.drone for n in obs.neighbours] == ["cf3", "cf5", "cf6"]


def test_fresh_plans_are_used_and_stale_ones_are_not(agent):
    hear_all(agent, 10, {"cf3": 1, "cf5": 1, "cf6": 7})  # cf6's plan is 0.7 s old: past plan_timeout 0.5 s
    before = agent.stale_count
    obs = agent.observation(10)
    by_drone = {n.drone: n for n in obs.neighbours}
    assert by_drone["cf3"].plan is not None and by_drone["cf5"].plan is not None
    assert by_drone["cf6"].plan is None and by_drone["cf6"].cooperative is False
    assert agent.stale_count - before == 1


def test_a_drone_the_simulators_clock_writes_off_is_gone_in_lockstep(agent):
    hear_all(agent, 10, {"cf3": 1, "cf5": 1, "cf6": 1})
    agent._on_clock(Clock(tick=10, t=1.0, lost=["cf5"]), "k")
    by_drone = {n.drone: n for n in agent.observation(10).neighbours}
    if agent.lockstep:  # frozen: its token still there, but nobody waits for it; an obstacle
        assert by_drone["cf5"].plan is None and by_drone["cf5"].cooperative is False
    else:  # real time judges by its own clock: the plan is fresh
        assert by_drone["cf5"].plan is not None and by_drone["cf5"].cooperative is True
    assert by_drone["cf3"].cooperative is True


def test_it_starts_cold_once_when_taken_back(agent):
    resets = []
    agent.controller.reset = lambda: resets.append(True)
    agent._on_clock(Clock(tick=5, t=0.5, lost=["cf1"]), "k")
    assert not agent._comes_back(5) and not agent._comes_back(6)  # still written off
    agent._on_clock(Clock(tick=7, t=0.7, lost=[]), "k")
    assert not agent._comes_back(6) and agent._comes_back(7) and not agent._comes_back(8)
