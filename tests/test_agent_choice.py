"""What one bus agent (no communication range) puts in its controller's observation: the K nearest
of more drones than K + 1, fresh plans used and stale ones not, drones the simulator wrote off
treated as gone, a cold start when it comes back. A real Zenoh session, no flight."""

import threading

import numpy as np
import pytest

from agent.controller import ControlOutput
from agent.factory import make_controller
from agent.process import AgentProcess
from swarm_common.bus import BusConfig, free_port, on_zenoh_thread
from swarm_common.scenario import load_scenario
from swarm_common.wire import Clock, PlanMsg, State
from conftest import wait_until

pytestmark = pytest.mark.timeout(60)  # a wait that never ends fails its test (mutation testing relies on it)

DRONES = ["cf1", "cf2", "cf3", "cf4", "cf5", "cf6"]
X = {"cf1": 0.0, "cf2": 2.0, "cf3": 0.5, "cf4": 3.0, "cf5": 1.0, "cf6": 1.5}  # nearest to cf1: cf3, cf5, cf6


def make_agent(lockstep: bool) -> AgentProcess:
    scenario = load_scenario("forest-a")
    return AgentProcess("cf1", DRONES, make_controller("pf", scenario), np.zeros((0, 3)), 3, 0.5,
                        BusConfig(hub_port=free_port(), is_hub=True), "choice-test", lockstep=lockstep,
                        plan_wait=0.05, ready_wait=0.0)


@pytest.fixture(params=[False, True], ids=["realtime", "lockstep"])
def agent(request):
    proc = make_agent(request.param)
    yield proc
    proc.close()


def plan_of(drone: str, tick: int) -> PlanMsg:
    return PlanMsg(drone=drone, tick=tick, t0=tick * 0.1, dt=0.1,
                   states=np.tile([X[drone], 0.0, 1.5, 0.0, 0.0, 0.0], (21, 1)))


def hear_all(agent, tick: int, plan_age_ticks: dict[str, int] | None = None, clock: bool = True) -> None:
    """Every drone's state of ``tick``; a plan from each other drone made ``plan_age_ticks`` ticks ago (1: fresh).

    Lockstep (``clock``): then the simulator's clock of ``tick``, naming as unapplied the drones
    without a plan of tick-1 (their setpoint did not fly, so nobody waits for their plan)."""
    for d, x in X.items():
        agent._on_state(State(drone=d, tick=tick, t=tick * 0.1, pos=np.array([x, 0.0, 1.5]), vel=np.zeros(3),
                              seq=tick + 1, stamp=float(tick)), "k")
    ages = plan_age_ticks or {}
    for d, age in ages.items():
        agent._on_plan(plan_of(d, tick - age), "k")
    if agent.lockstep and clock:
        agent._on_clock(Clock(tick=tick, t=tick * 0.1, unapplied=[d for d in X if d != "cf1" and ages.get(d) != 1]), "k")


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


def test_it_starts_cold_once_when_taken_back(lockstep_agent):
    """Lockstep: by the simulator's clock (real time, which hears no clock, starts cold after a gap:
    test_agent_process.py)."""
    agent = lockstep_agent
    resets = []
    agent.controller.reset = lambda: resets.append(True)
    agent._on_clock(Clock(tick=5, t=0.5, lost=["cf1"]), "k")
    assert not agent._comes_back(5) and not agent._comes_back(6)  # still written off
    agent._on_clock(Clock(tick=7, t=0.7, lost=[]), "k")
    assert not agent._comes_back(6) and agent._comes_back(7) and not agent._comes_back(8)


@pytest.fixture
def lockstep_agent():
    proc = make_agent(lockstep=True)
    yield proc
    proc.close()


def observe_in_background(agent, tick: int) -> tuple[threading.Thread, list]:
    out = []
    thread = threading.Thread(target=lambda: out.append(agent.observation(tick)), daemon=True)
    thread.start()
    return thread, out


def test_lockstep_waits_for_a_late_plan_however_long_it_takes(lockstep_agent):
    """A plan lost on the way comes again with the simulator's repeat, maybe seconds later: the step
    waits for it rather than flying without it (which would make the run depend on the scheduling)."""
    agent = lockstep_agent
    hear_all(agent, 10, {"cf3": 1, "cf5": 1}, clock=False)
    agent._on_clock(Clock(tick=10, t=1.0), "k")  # cf6's setpoint of tick 9 flew: its plan of tick 9 exists
    thread, out = observe_in_background(agent, 10)
    thread.join(1.5)  # longer than the agent's plan_wait (0.05 s) and than any limit it had of its own
    assert thread.is_alive()
    agent._on_plan(plan_of("cf6", 9), "k")
    thread.join(5.0)
    by_drone = {n.drone: n for n in out[0].neighbours}
    assert by_drone["cf6"].plan is not None and by_drone["cf6"].cooperative


def test_lockstep_wait_ends_when_the_simulator_steps_on(lockstep_agent):
    """Past its deadline the simulator braked this drone and named the next tick: the step for the
    old one is dropped, not computed from what it has."""
    agent = lockstep_agent
    hear_all(agent, 10, {"cf3": 1, "cf5": 1}, clock=False)
    agent._on_clock(Clock(tick=10, t=1.0), "k")
    thread, out = observe_in_background(agent, 10)
    agent._on_clock(Clock(tick=11, t=1.1, unapplied=["cf1"]), "k")
    thread.join(5.0)
    assert not thread.is_alive() and out == [None]


def test_a_repeated_tick_resends_the_plan_of_the_one_before_at_once(lockstep_agent):
    """The simulator repeats tick 10 (a setpoint is missing): the agent sends its plan of tick 9 again
    from the clock's callback, even while its own step of tick 10 still waits (for cf6's plan), so
    two agents that each wait for the other's lost plan never hold each other up."""
    agent = lockstep_agent
    plans = []
    sub = agent.session.declare_subscriber(agent.keys.plan("cf1"), on_zenoh_thread(
        lambda sample: plans.append(bytes(sample.payload.to_bytes()))))
    hear_all(agent, 9, {"cf3": 1, "cf5": 1, "cf6": 1})
    assert agent.step(9)
    assert wait_until(lambda: len(plans) == 1)
    hear_all(agent, 10, {"cf3": 1, "cf5": 1}, clock=False)
    agent._on_clock(Clock(tick=10, t=1.0), "k")
    thread, out = observe_in_background(agent, 10)  # waits for cf6's plan of tick 9
    agent._on_clock(Clock(tick=10, t=1.0), "k")  # the repeat
    assert wait_until(lambda: len(plans) == 2) and plans[1] == plans[0]
    assert thread.is_alive()
    agent._on_plan(plan_of("cf6", 9), "k")
    thread.join(5.0)
    assert out[0] is not None
    sub.undeclare()


class PlanlessController:
    """A plug-in controller that makes no plans (the interface allows it): it hovers."""

    def compute(self, obs) -> ControlOutput:
        return ControlOutput(acc=np.zeros(3))


def test_a_swarm_whose_controller_makes_no_plans_does_not_wait_for_them(lockstep_agent):
    """Every drone of a lockstep swarm runs the same controller: once this one's step made no plan,
    the next step does not wait for the neighbours' plans, which would never come."""
    agent = lockstep_agent
    agent.controller = PlanlessController()
    hear_all(agent, 9, {"cf3": 1, "cf5": 1, "cf6": 1})
    assert agent.step(9)
    hear_all(agent, 10, {}, clock=False)
    agent._on_clock(Clock(tick=10, t=1.0), "k")  # every setpoint of tick 9 flew, and no plan came
    thread, out = observe_in_background(agent, 10)
    thread.join(5.0)
    assert not thread.is_alive() and [n.drone for n in out[0].neighbours] == ["cf3", "cf5", "cf6"]
