"""One bus agent's own rules, rule by rule: what it counts, files, forgets, resends, refuses and
when it ends. A real Zenoh session in this process (no flight, no other program), fed through
its callbacks or the bus; its outgoing messages read back from the bus.

tests/test_agent_choice.py covers neighbour choice and the lockstep waits, tests/test_agent_hearing.py
a communication range; the flights (tests/test_distributed.py) cover the whole."""

from __future__ import annotations

import queue
import threading
import time

import numpy as np
import pytest

from agent.controller import ControlOutput, Plan, SolveStats
from agent.process import SOURCE_GRACE, AgentProcess, command_messages
from swarm_common.bus import BusConfig, PhysicalBounds, free_port, on_zenoh_thread, open_session
from swarm_common.scenario import load_scenario
from swarm_common.wire import Clock, Command, Event, Keys, Nearby, PlanMsg, State, decode, encode
from conftest import wait_until

# A Zenoh bus of its own per test (a few tenths of a second each): slow, for `make test-fast`. A wait
# that never ends fails its test (mutation testing relies on it: its own limit counts CPU seconds).
pytestmark = [pytest.mark.slow, pytest.mark.timeout(60)]

DRONES = ["cf1", "cf2", "cf3", "cf4"]
X = {"cf1": 0.0, "cf2": 0.5, "cf3": 1.0, "cf4": 1.5}


class CountingController:
    """A plug-in controller (the interface allows any): a fixed acceleration and a straight plan; counts its steps."""

    def __init__(self) -> None:
        self.steps: list[float] = []
        self.resets = 0

    def compute(self, obs) -> ControlOutput:
        self.steps.append(obs.t)
        states = np.tile(np.r_[obs.pos, obs.vel], (5, 1))
        return ControlOutput(acc=np.array([0.1, 0.0, 0.0]), plan=Plan(obs.t, 0.1, states),
                             stats=SolveStats(solve_time=0.002, iterations=4, status=0, violation=0.0))

    def reset(self) -> None:
        self.resets += 1


def make_agent(lockstep: bool, **kwargs) -> AgentProcess:
    """cf1's agent; its session is the hub of a bus of its own (``bus_port``)."""
    port = free_port()
    proc = AgentProcess("cf1", DRONES, kwargs.pop("controller", CountingController()), np.zeros((0, 3)), 3, 0.5,
                        BusConfig(hub_port=port, is_hub=True), "process-test", lockstep=lockstep, plan_wait=0.05,
                        ready_wait=0.0, **kwargs)
    proc.bus_port = port
    return proc


def run_to_end(agent: AgentProcess, timeout: float = 10.0) -> int | None:
    """``agent.run()`` in a thread: its exit code, or None if it has not ended within ``timeout``."""
    ended: list[int] = []
    thread = threading.Thread(target=lambda: ended.append(agent.run()), daemon=True)
    thread.start()
    thread.join(timeout)
    return ended[0] if ended else None


@pytest.fixture(params=[True, False], ids=["lockstep", "realtime"])
def agent(request):
    proc = make_agent(request.param)
    yield proc
    proc.close()


@pytest.fixture
def lockstep_agent():
    proc = make_agent(True)
    yield proc
    proc.close()


@pytest.fixture
def realtime_agent():
    proc = make_agent(False)
    yield proc
    proc.close()


def state(drone: str, tick: int, x: float | None = None, seq: int | None = None, t: float | None = None) -> State:
    return State(drone=drone, tick=tick, t=tick * 0.1 if t is None else t,
                 pos=np.array([X[drone] if x is None else x, 0.0, 1.5]), vel=np.zeros(3),
                 seq=tick + 1 if seq is None else seq, stamp=float(tick))


def plan(drone: str, tick: int) -> PlanMsg:
    return PlanMsg(drone=drone, tick=tick, t0=tick * 0.1, dt=0.1, states=np.tile([X[drone], 0, 1.5, 0, 0, 0], (21, 1)))


def nearby(tick: int, *others: str, plans: tuple[str, ...] = (), to: str = "cf1", radius: float = 1.0,
           **at: float) -> Nearby:
    """``to``'s Nearby message of ``tick`` for a range of ``radius``: its state, those of ``others``
    (x: ``at`` or X) and the plans of tick-1 of ``plans``."""
    return Nearby(drone=to, tick=tick, radius=radius, states=[state(d, tick, at.get(d)) for d in (to, *others)],
                  plans=[plan(d, tick - 1) for d in plans])


def hear_everyone(agent: AgentProcess, tick: int, lost: tuple[str, ...] = ()) -> None:
    """Every drone's state of ``tick``, every other drone's plan of tick-1; lockstep, the clock of
    ``tick`` (naming ``lost`` written off)."""
    for d in DRONES:
        agent._on_state(state(d, tick), "k")
        if d != agent.drone and tick > 0:
            agent._on_plan(plan(d, tick - 1), "k")
    if agent.lockstep:
        agent._on_clock(Clock(tick=tick, t=tick * 0.1, lost=list(lost)), "k")


def seen(messages: list) -> list[tuple[str, int, int]]:
    return [(m.kind, m.tick, m.seq) for m in messages]


class Outbox:
    """What the agent puts on the bus for its drone, decoded, in order of arrival."""

    def __init__(self, agent: AgentProcess) -> None:
        self.messages: queue.Queue = queue.Queue()
        self.subs = [agent.session.declare_subscriber(key(agent.drone), on_zenoh_thread(self._on_sample))
                     for key in (agent.keys.setpoint, agent.keys.plan, agent.keys.telemetry)]

    def _on_sample(self, sample) -> None:
        self.messages.put(decode(bytes(sample.payload.to_bytes())))

    def take(self, count: int, timeout: float = 5.0) -> list:
        return [self.messages.get(timeout=timeout) for _ in range(count)]

    def nothing_more(self, wait: float = 0.3) -> bool:
        try:
            self.messages.get(timeout=wait)
        except queue.Empty:
            return True
        return False

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()


@pytest.fixture
def outbox(lockstep_agent):
    box = Outbox(lockstep_agent)
    yield box
    box.close()


# --- what it publishes --------------------------------------------------------------------------

def test_a_step_publishes_plan_setpoint_and_telemetry_with_its_counters():
    cmd = ControlOutput(acc=np.array([0.1, -0.2, 0.3]), plan=Plan(1.0, 0.05, np.ones((3, 6))),
                        stats=SolveStats(solve_time=0.004, iterations=7, status=1, violation=0.02))
    plan_msg, setpoint, telemetry = command_messages("cf2", 10, 1.0, cmd, received=12, host="lab-1")
    assert (setpoint.drone, setpoint.tick, setpoint.t) == ("cf2", 10, 1.0)
    np.testing.assert_array_equal(setpoint.acc, [0.1, -0.2, 0.3])
    assert (plan_msg.drone, plan_msg.tick, plan_msg.t0, plan_msg.dt) == ("cf2", 10, 1.0, 0.05)
    np.testing.assert_array_equal(plan_msg.states, np.ones((3, 6)))
    assert (telemetry.drone, telemetry.tick, telemetry.solve_time, telemetry.iterations, telemetry.status,
            telemetry.violation, telemetry.received, telemetry.host) == ("cf2", 10, 0.004, 7, 1, 0.02, 12, "lab-1")


def test_a_controller_without_a_plan_publishes_setpoint_and_telemetry_only():
    kinds = [m.kind for m in command_messages("cf2", 3, 0.3, ControlOutput(acc=np.zeros(3)))]
    assert kinds == ["setpoint", "telemetry"]


def test_an_agent_for_a_drone_not_in_the_swarm_is_refused_at_once():
    with pytest.raises(ValueError, match="unknown drone 'cf9'; this swarm has cf1, cf2, cf3, cf4"):
        AgentProcess("cf9", DRONES, CountingController(), np.zeros((0, 3)), 3, 0.5, BusConfig(), "x")


def test_the_published_step_carries_the_counters_of_what_it_heard(lockstep_agent, outbox):
    agent = lockstep_agent
    hear_everyone(agent, 0)
    agent._on_state(state("cf2", 0, seq=50), "k")  # the same tick again (a repeat): the same state, not new
    hear_everyone(agent, 1)
    assert agent.step(1)
    plan_msg, setpoint, telemetry = sorted(outbox.take(3), key=lambda m: m.seq)
    assert (setpoint.kind, setpoint.tick, plan_msg.kind, plan_msg.tick) == ("setpoint", 1, "plan", 1)
    np.testing.assert_array_equal(setpoint.acc, [0.1, 0.0, 0.0])
    assert telemetry.kind == "telemetry"
    # 4 states of tick 0, 4 states and 3 plans of tick 1; the repeated state of tick 0 not counted
    assert (telemetry.received, telemetry.neighbours, telemetry.stale_neighbours, telemetry.bad_messages,
            telemetry.host) == (11, 3, 0, 0, agent.host)
    assert (telemetry.solve_time, telemetry.iterations) == (0.002, 4)
    assert plan_msg.seq < setpoint.seq < telemetry.seq  # the plan first: the simulator relays it (a range)


# --- what it files and forgets ------------------------------------------------------------------

def test_an_older_state_is_counted_but_never_replaces_a_newer_one(agent):
    agent._on_state(state("cf2", 5), "k")
    agent._on_state(state("cf2", 3), "k")
    assert agent.states["cf2"].tick == 5 and agent.received == 2


def test_the_same_state_twice_counts_once(agent):
    agent._on_state(state("cf2", 5), "k")
    agent._on_state(state("cf2", 5), "k")
    assert agent.received == 1


def test_a_state_of_the_same_tick_again_replaces_it_and_counts_only_in_real_time(agent):
    agent._on_state(state("cf2", 5, x=0.5), "k")
    agent._on_state(state("cf2", 5, x=0.6, seq=99), "k")
    assert agent.states["cf2"].pos[0] == 0.6
    assert agent.received == (1 if agent.lockstep else 2)


def test_real_time_steps_once_per_own_state_tick(realtime_agent):
    agent = realtime_agent
    for msg in (state("cf2", 4), state("cf1", 4), state("cf1", 4, seq=77), state("cf1", 3), state("cf1", 5)):
        agent._on_state(msg, "k")
    ticks = []
    while not agent.ticks.empty():
        ticks.append(agent.ticks.get())
    assert ticks == [4, 5]


def test_real_time_steps_on_its_own_states_only(realtime_agent):
    """A neighbour's state (or a forged one) of a newer tick never moves the agent's own ticks on."""
    agent = realtime_agent
    for msg in (state("cf2", 5), state("cf3", 9), state("cf1", 4), state("cf4", 12), state("cf1", 5)):
        agent._on_state(msg, "k")
    ticks = []
    while not agent.ticks.empty():
        ticks.append(agent.ticks.get())
    assert ticks == [4, 5] and agent.last_tick == 5


def test_plans_are_filed_by_tick_and_only_the_last_four_ticks_kept(agent):
    for tick in (3, 4, 5, 6, 7, 8):
        agent._on_plan(plan("cf2", tick), "k")
    assert sorted(agent.plans["cf2"]) == [5, 6, 7, 8]
    agent._on_plan(plan("cf2", 8), "k")  # a resend of the same plan
    assert agent.received == (6 if agent.lockstep else 7)


def test_lockstep_uses_the_plan_of_the_tick_before_and_real_time_the_newest(agent):
    for tick in (7, 8, 9, 10):
        agent._on_plan(plan("cf2", tick), "k")
    assert agent._plan_for("cf2", 10).tick == (9 if agent.lockstep else 10)
    assert agent._plan_for("cf3", 10) is None


def test_lockstep_skips_a_plan_made_while_its_drone_was_written_off(lockstep_agent):
    agent = lockstep_agent
    for tick in (7, 8, 9):
        agent._on_plan(plan("cf2", tick), "k")
    agent._on_clock(Clock(tick=9, t=0.9, lost=["cf2"]), "k")
    assert agent._plan_for("cf2", 10).tick == 8
    agent._on_clock(Clock(tick=10, t=1.0, lost=["cf2"]), "k")
    agent._on_plan(plan("cf2", 10), "k")
    assert agent._plan_for("cf2", 11).tick == 8


def test_the_clock_keeps_the_last_four_ticks_of_lost_and_unapplied(lockstep_agent):
    agent = lockstep_agent
    for tick in range(3, 9):
        agent._on_clock(Clock(tick=tick, t=tick * 0.1, lost=["cf3"], unapplied=["cf4"]), "k")
    assert sorted(agent.lost_at) == sorted(agent.unapplied_at) == [5, 6, 7, 8]
    assert agent.lost_at[8] == {"cf3"} and agent.unapplied_at[8] == {"cf4"}
    assert agent.written_off_now == {"cf3"} and agent.clock_tick == 8
    agent._on_clock(Clock(tick=6, t=0.6), "k")  # a late clock never moves the newest tick back
    assert agent.clock_tick == 8


def test_the_clock_naming_itself_lost_does_not_make_it_its_own_obstacle(lockstep_agent):
    agent = lockstep_agent
    agent._on_clock(Clock(tick=4, t=0.4, lost=["cf1", "cf2"]), "k")
    assert agent.written_off_now == {"cf2"} and agent.written_off and agent._gone("cf2") and not agent._gone("cf3")


def test_each_lockstep_tick_of_the_clock_is_queued_and_real_time_ignores_it(agent):
    agent._on_clock(Clock(tick=2, t=0.2), "k")
    agent._on_clock(Clock(tick=3, t=0.3), "k")
    queued = []
    while not agent.ticks.empty():
        queued.append(agent.ticks.get())
    assert queued == ([2, 3] if agent.lockstep else [])
    agent._on_state(state("cf1", 4), "k")  # lockstep steps on the clock, never on its own state
    assert (agent.ticks.get_nowait() if not agent.ticks.empty() else None) == (None if agent.lockstep else 4)


def test_a_controller_token_that_goes_makes_its_drone_gone_and_one_that_comes_back_not(agent):
    other = open_session(BusConfig(hub_port=agent.bus_port))
    try:
        token = other.liveliness().declare_token(agent.keys.alive("controller", "cf2"))
        token.undeclare()
        assert wait_until(lambda: "cf2" in agent.gone)
        assert agent._gone("cf2") and not agent._gone("cf3")
        token = other.liveliness().declare_token(agent.keys.alive("controller", "cf2"))
        assert wait_until(lambda: "cf2" not in agent.gone)
        token.undeclare()
    finally:
        other.close()


def test_a_source_token_makes_the_source_known_and_its_loss_is_timed(agent):
    other = open_session(BusConfig(hub_port=agent.bus_port))
    try:
        token = other.liveliness().declare_token(agent.keys.alive("sim", "lockstep"))
        assert wait_until(lambda: agent.sources == {"sim/lockstep"})
        assert agent.sources_gone_since is None
        before = time.monotonic()
        token.undeclare()
        assert wait_until(lambda: not agent.sources)
        assert before <= agent.sources_gone_since <= time.monotonic()
    finally:
        other.close()


def test_a_source_gone_ends_the_run_only_once_started_and_after_the_grace(agent):
    agent.sources_gone_since = time.monotonic() - SOURCE_GRACE - 0.5
    assert not agent.source_lost()  # not started: a source coming late is not lost
    agent.started = True
    assert agent.source_lost()
    agent.sources_gone_since = time.monotonic() - SOURCE_GRACE + 3.0
    assert not agent.source_lost()
    agent.sources_gone_since = None
    assert not agent.source_lost()


def test_run_ends_with_code_1_once_the_source_is_lost(agent, caplog):
    agent.started, agent.sources_gone_since = True, time.monotonic() - SOURCE_GRACE - 0.5
    with caplog.at_level("ERROR", logger="swarm.agent"):
        assert run_to_end(agent) == 1
    assert [r.getMessage() for r in caplog.records] == [
        "agent cf1: the states' source (simulator or mocap bridge) has been gone for 10 s: ending"]


def test_run_waits_for_ticks_however_long_they_take_and_ends_with_0_on_a_stop(agent):
    ended = []
    thread = threading.Thread(target=lambda: ended.append(agent.run()), daemon=True)
    thread.start()
    thread.join(1.5)  # longer than its 1 s poll of the queue
    assert thread.is_alive()
    agent.stop()
    thread.join(5.0)
    assert ended == [0]


# --- commands -----------------------------------------------------------------------------------

def test_another_drones_command_is_ignored_and_its_own_stop_stops_it(agent):
    agent._on_cmd(Command(target="cf2", command="stop"), "k")
    agent._on_cmd(Command(target="cf2", command="emergency"), "k")
    assert not agent.stopped
    agent._on_cmd(Command(target="cf1", command="land"), "k")
    assert not agent.stopped  # landing is the radio bridge's; the agent flies on until stopped
    agent._on_cmd(Command(target="cf1", command="stop"), "k")
    assert agent.stopped and agent.ticks.get_nowait() is None


@pytest.mark.parametrize("target", ["cf1", "all"])
def test_an_emergency_stops_it(agent, target):
    agent._on_cmd(Command(target=target, command="emergency"), "k")
    assert agent.stopped


def test_only_a_start_to_all_starts_it(agent):
    agent._on_cmd(Command(target="cf1", command="start"), "k")
    assert not agent.started
    agent._on_cmd(Command(target="all", command="start", clock="lockstep" if agent.lockstep else "realtime"), "k")
    assert agent.started and not agent.stopped and agent.refused is None


def test_a_start_for_another_world_is_refused_and_the_agent_ends_with_code_2():
    agent = make_agent(True, world_id="abc123")
    try:
        agent._on_cmd(Command(target="all", command="start", world="def456"), "k")
        assert not agent.started and agent.stopped
        assert agent.refused == ("the run flies world def456, this agent abc123 (another scenario file or seed: "
                                 "give every process the same world.toml, docs/multi-machine.md)")
        assert run_to_end(agent) == 2
        agent._on_cmd(Command(target="all", command="start", world="abc123"), "k")  # too late: it refused
        assert run_to_end(agent) == 2
    finally:
        agent.close()


def test_a_start_for_the_same_world_or_naming_none_is_taken():
    for world in ("abc123", ""):
        agent = make_agent(True, world_id="abc123")
        try:
            agent._on_cmd(Command(target="all", command="start", world=world, clock="lockstep"), "k")
            assert agent.started and agent.refused is None
        finally:
            agent.close()


def test_a_start_on_the_other_clock_is_refused(agent, caplog):
    other = "realtime" if agent.lockstep else "lockstep"
    with caplog.at_level("ERROR", logger="swarm.agent"):
        agent._on_cmd(Command(target="all", command="start", clock=other), "k")
    assert [r.getMessage() for r in caplog.records] == [f"agent cf1: refusing the start: {agent.refused}"]
    assert not agent.started and agent.stopped
    mine = "lockstep" if agent.lockstep else "realtime"
    assert agent.refused == f"the run's clock is {other}, this agent's {mine} (--realtime on both, or neither)"


def test_a_second_start_is_not_judged_again(lockstep_agent):
    agent = lockstep_agent
    agent._on_cmd(Command(target="all", command="start", clock="lockstep"), "k")
    agent._on_cmd(Command(target="all", command="start", clock="realtime"), "k")  # a replay, edited: too late
    assert agent.started and not agent.stopped and agent.refused is None


def test_the_last_clock_ends_a_lockstep_agent_and_the_stop_a_real_time_one(agent):
    """Over the bus, after the start: the end-of-run clock ends a lockstep agent. A real-time agent
    takes in no clock (one message less per step for every agent): it passes it by, and the
    orchestrator's stop, which answers that clock, ends it."""
    other = open_session(BusConfig(hub_port=agent.bus_port))
    try:
        keys = Keys("process-test")
        assert wait_until(lambda: (other.put(keys.cmd("all"), encode(Command(target="all", command="start"))),
                                   agent.started)[1])
        for _ in range(5):
            other.put(keys.clock(), encode(Clock(tick=0, t=0.0, done=True)))
        other.put(keys.cmd("cf1"), b"garbage")  # behind the clocks on the same link: once it is counted, they passed
        assert wait_until(lambda: agent.bad.total == 1)
        assert agent.stopped == agent.lockstep
        if not agent.lockstep:
            other.put(keys.cmd("all"), encode(Command(target="all", command="stop")))
            assert wait_until(lambda: agent.stopped)
        assert run_to_end(agent) == 0
    finally:
        other.close()


def test_in_real_time_a_step_long_after_the_previous_one_starts_the_controller_cold(realtime_agent):
    """Frozen or starved for more than RESTART_AFTER (1 s: ten ticks), the agent's next solve starts
    cold, as a lockstep agent's does when the simulator takes its drone back; a skipped tick or two not."""
    agent = realtime_agent
    for tick in (3, 5, 15, 26, 27):
        agent._on_state(state("cf1", tick), "k")
        assert agent.step(tick)
    assert agent.controller.steps == pytest.approx([0.3, 0.5, 1.5, 2.6, 2.7]) and agent.controller.resets == 1


def test_in_real_time_the_failsafe_giving_the_drone_back_starts_the_controller_cold_once(realtime_agent):
    """The simulator's controller-recovered event for this drone (its failsafe took the drone back
    from braking): the next step starts cold, once; the same event for another drone, or another
    event for this one, not."""
    agent = realtime_agent
    agent._on_state(state("cf1", 3), "k")
    assert agent.step(3)
    for event in (Event(source="sim", what="controller-recovered", drone="cf2"),
                  Event(source="sim", what="hovering", drone="cf1")):
        agent._on_sim_event(event, "k")
    agent._on_state(state("cf1", 4), "k")
    assert agent.step(4) and agent.controller.resets == 0
    agent._on_sim_event(Event(source="sim", what="controller-recovered", drone="cf1"), "k")
    for tick in (5, 6):
        agent._on_state(state("cf1", tick), "k")
        assert agent.step(tick)
    assert agent.controller.resets == 1


def test_an_agent_that_joined_after_the_start_still_ends_once_the_source_is_gone(realtime_agent):
    """No start command heard (it joined late), but it flew: once the states' source has been gone
    for SOURCE_GRACE s its run is over (real time hears no end-of-run clock; no stop may come)."""
    agent = realtime_agent
    agent._on_state(state("cf1", 3), "k")
    assert agent.step(3) and not agent.started
    agent.sources_gone_since = time.monotonic() - SOURCE_GRACE - 0.5
    assert agent.source_lost()
    assert run_to_end(agent) == 1


# --- resending a repeated tick ------------------------------------------------------------------

def test_a_repeated_tick_resends_the_plan_before_and_its_own_step_at_most_once_per_gap(lockstep_agent, outbox,
                                                                                       monkeypatch):
    monkeypatch.setattr("agent.process.RESEND_GAP", 60.0)  # (so that the second repeat is within it, however slow)
    agent = lockstep_agent
    hear_everyone(agent, 0)
    assert agent.step(0)
    first = outbox.take(3)
    hear_everyone(agent, 1)
    assert agent.step(1)
    second = outbox.take(3)
    agent._on_clock(Clock(tick=1, t=0.1), "k")  # tick 1 again: its answers went missing
    again = outbox.take(4)  # (the same bytes again; Zenoh may deliver different keys in any order)
    plan_0 = next(m for m in first if m.kind == "plan")
    assert sorted(seen(again)) == sorted(seen([plan_0, *second]))
    agent._on_clock(Clock(tick=1, t=0.1), "k")  # again at once: within the gap, nothing more
    assert outbox.nothing_more()
    assert agent.step(1)  # the step loop's copy of the repeated tick: answered already, not computed
    assert len(agent.controller.steps) == 2 and outbox.nothing_more()


def test_a_repeat_of_a_tick_not_yet_stepped_resends_only_the_plan_before(lockstep_agent, outbox):
    agent = lockstep_agent
    hear_everyone(agent, 0)
    assert agent.step(0)
    outbox.take(3)
    agent._on_clock(Clock(tick=1, t=0.1), "k")  # a new tick: nothing to resend
    agent._on_clock(Clock(tick=1, t=0.1), "k")  # its repeat
    assert [(m.kind, m.tick) for m in outbox.take(1)] == [("plan", 0)] and outbox.nothing_more()
    assert agent.stepped == 0 and agent.controller.steps == [0.0]


def test_a_stopped_agent_resends_nothing(lockstep_agent, outbox):
    agent = lockstep_agent
    hear_everyone(agent, 0)
    assert agent.step(0)
    outbox.take(3)
    agent._on_clock(Clock(tick=0, t=0.0), "k")  # a repeat: answered
    outbox.take(3)
    agent.stop()
    agent.resent_at = -np.inf  # (as if the gap had passed)
    agent._on_clock(Clock(tick=0, t=0.0), "k")
    assert outbox.nothing_more()


def test_only_the_last_two_ticks_are_kept_for_resending(lockstep_agent, outbox):
    agent = lockstep_agent
    for tick in range(4):
        hear_everyone(agent, tick)
        assert agent.step(tick)
    assert sorted(agent.sent) == [2, 3] and agent.stepped == 3


# --- the step loop ------------------------------------------------------------------------------

def test_run_skips_to_the_newest_tick_when_behind(realtime_agent):
    agent = realtime_agent
    for d in DRONES:
        agent._on_state(state(d, 1), "k")
    for d in DRONES:
        agent._on_state(state(d, 2), "k")
    agent.ticks.put(None)
    ended = []
    threading.Thread(target=lambda: ended.append(agent.run()), daemon=True).start()
    assert wait_until(lambda: ended == [0])
    assert agent.controller.steps == []  # the stop came after its ticks: nothing stepped

    agent2 = make_agent(False)
    outbox = Outbox(agent2)
    try:
        for tick in (1, 2, 3):
            agent2._on_state(state("cf1", tick), "k")
        done = []
        thread = threading.Thread(target=lambda: done.append(agent2.run()), daemon=True)
        thread.start()
        assert wait_until(lambda: agent2.controller.steps == [pytest.approx(0.3)])
        assert {m.tick for m in outbox.take(3)} == {3} and outbox.nothing_more()  # ticks 1 and 2 skipped
        agent2.stop()
        thread.join(5.0)
        assert done == [0] and agent2.controller.steps == [pytest.approx(0.3)]
    finally:
        outbox.close()
        agent2.close()


def test_real_time_gives_up_a_step_whose_own_state_does_not_come(realtime_agent):
    agent = realtime_agent
    agent._on_state(state("cf2", 5), "k")
    assert agent.observation(5) is None  # after plan_wait (0.05 s)
    assert not agent.step(5) and agent.controller.steps == []


def test_real_time_needs_only_its_own_state_and_lockstep_every_drones(agent):
    assert agent._needed(3) == (DRONES if agent.lockstep else ["cf1"])


def test_real_time_steps_on_its_own_state_with_whichever_neighbours_it_heard(realtime_agent):
    agent = realtime_agent
    agent._on_state(state("cf1", 5), "k")
    agent._on_state(state("cf3", 4), "k")
    obs = agent.observation(5)
    assert [n.drone for n in obs.neighbours] == ["cf3"] and agent.neighbours_used == 1


def test_lockstep_gives_up_the_wait_once_the_source_is_lost(lockstep_agent):
    agent = lockstep_agent
    agent._on_state(state("cf1", 5), "k")  # the others' states of tick 5 never come
    agent.started, agent.sources_gone_since = True, time.monotonic() - SOURCE_GRACE - 0.5
    thread, out = observe_in_background(agent, 5)
    thread.join(10.0)
    assert out == [None] and not agent.stopped


def test_a_step_drawn_from_a_plan_older_than_the_timeout_is_counted_stale(realtime_agent):
    agent = realtime_agent
    agent._on_plan(plan("cf2", 0), "k")
    agent._on_state(state("cf2", 9), "k")
    agent._on_state(state("cf1", 9), "k")
    obs = agent.observation(9)
    assert obs.neighbours[0].plan is None and agent.stale_count == 1


def test_a_drone_taken_back_resets_its_controller_once(lockstep_agent):
    agent = lockstep_agent
    hear_everyone(agent, 3, lost=("cf1",))  # written off: it steps on (catching up), unheeded
    assert agent.step(3) and agent.controller.resets == 0
    hear_everyone(agent, 4)  # taken back
    assert agent.step(4) and agent.controller.resets == 1
    hear_everyone(agent, 5)
    assert agent.step(5) and agent.controller.resets == 1


# --- what its subscriptions let through ---------------------------------------------------------

class Bus:
    """The hub of a bus of its own (the test's session, as a simulator's), and what it puts."""

    def __init__(self) -> None:
        self.port = free_port()
        self.session = open_session(BusConfig(hub_port=self.port, is_hub=True))
        self.keys = Keys("process-test")

    def put_until(self, key: str, payload: bytes, arrived, timeout: float = 5.0) -> bool:
        """Put ``payload`` again every 50 ms until ``arrived()`` (the agent's subscriptions reach
        this session a moment after it opens)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.session.put(key, payload)
            if wait_until(arrived, 0.05):
                return True
        return False


@pytest.fixture
def bus():
    hub = Bus()
    yield hub
    hub.session.close()


def agent_on(bus: Bus, lockstep: bool, **kwargs) -> AgentProcess:
    scenario = load_scenario("forest-a")
    return AgentProcess("cf1", DRONES, CountingController(), np.zeros((0, 3)), 3, 0.5, BusConfig(hub_port=bus.port),
                        "process-test", lockstep=lockstep, plan_wait=0.05, ready_wait=0.0,
                        bounds=PhysicalBounds.of_scenario(scenario), dt=0.1, **kwargs)


@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "realtime"])
def test_states_plans_clock_and_commands_arrive_and_bad_ones_are_counted_by_key(bus, lockstep):
    keys = bus.keys
    sim_token = bus.session.liveliness().declare_token(keys.alive("sim", "lockstep"))  # before the agent: history
    agent = agent_on(bus, lockstep)
    try:
        assert wait_until(lambda: agent.sources == {"sim/lockstep"})
        good = state("cf2", 3)
        assert bus.put_until(keys.state_of(good), encode(good), lambda: "cf2" in agent.states)
        assert bus.put_until(keys.plan("cf2"), encode(plan("cf2", 3)), lambda: 3 in agent.plans.get("cf2", {}))
        if lockstep:  # (in real time the agent hears no clock)
            assert bus.put_until(keys.clock(), encode(Clock(tick=3, t=0.3)), lambda: agent.clock_tick == 3)
        assert agent.bad.total == 0
        bad_cases = {  # key -> payloads each refused there
            keys.state_of(state("cf3", 3)): [
                b"garbage", encode(plan("cf3", 3)),  # not a state
                encode(State(drone="cf3", tick=3, t=0.3, pos=np.array([1.0, 0, 1.5]), vel=np.array([99.0, 0, 0]))),
                encode(state("cf3", 3 + 10_000))],  # forged far ahead
            keys.state_of(state("cf9", 3, x=1.0)): [encode(state("cf9", 3, x=1.0))],  # not of this swarm
            keys.plan("cf3"): [b"garbage", encode(plan("cf3", 3 + 10_000))],
            keys.clock(): [b"garbage", encode(Clock(tick=3 + 10_000, t=1000.3))],
            keys.cmd("cf1"): [b"garbage"],
        }
        for key, payloads in bad_cases.items():
            for payload in payloads:
                bus.session.put(key, payload)
        expected = {key: len(payloads) for key, payloads in bad_cases.items() if lockstep or key != keys.clock()}
        assert wait_until(lambda: dict(agent.bad.counts) == expected), dict(agent.bad.counts)
        assert "cf3" not in agent.states and "cf3" not in agent.plans and "cf9" not in agent.states
        assert agent.clock_tick == (3 if lockstep else -1) and not agent.stopped
        assert bus.put_until(keys.cmd("cf1"), encode(Command(target="cf1", command="stop")), lambda: agent.stopped)
        sim_token.undeclare()
        assert wait_until(lambda: not agent.sources)
    finally:
        agent.close()


def test_with_a_range_only_its_own_nearby_messages_arrive_and_bad_ones_are_counted(bus):
    keys = bus.keys
    agent = agent_on(bus, True, comm_radius=1.0)
    try:
        good = nearby(2, "cf2", plans=("cf2",))
        assert bus.put_until(keys.nearby("cf1"), encode(good), lambda: "cf2" in agent.states)
        assert agent.states["cf1"].tick == 2 and 1 in agent.plans["cf2"] and agent.near == ["cf2"]
        bus.session.put(keys.nearby("cf3"), encode(nearby(2, "cf4", to="cf3")))  # another agent's
        bus.session.put(keys.state_of(state("cf4", 2)), encode(state("cf4", 2)))  # states' keys: not heard
        fast = nearby(3, "cf2")
        fast.states[1].vel = np.array([99.0, 0, 0])
        bad = [b"garbage", encode(nearby(3, to="cf2")),  # cf2's message on cf1's key
               encode(fast), encode(nearby(3 + 10_000)), encode(state("cf1", 3))]  # implausible, far ahead, a state
        for payload in bad:
            bus.session.put(keys.nearby("cf1"), payload)
        assert wait_until(lambda: dict(agent.bad.counts) == {keys.nearby("cf1"): len(bad)}), dict(agent.bad.counts)
        # the implausible one lost only its cf2: its own state of tick 3 was taken
        assert agent.states["cf1"].tick == 3 and agent.states["cf2"].tick == 2 and agent.near == []
        assert "cf3" not in agent.states and "cf4" not in agent.states
        wild = nearby(4, "cf2")
        wild.states[0].vel = np.array([99.0, 0, 0])  # its own state implausible: nothing of it is taken
        bus.session.put(keys.nearby("cf1"), encode(wild))
        assert wait_until(lambda: agent.bad.total == len(bad) + 1) and agent.states["cf1"].tick == 3
    finally:
        agent.close()


# --- the rules of one step ----------------------------------------------------------------------

def test_the_first_step_trusts_neighbours_without_plans_and_waits_for_none(lockstep_agent):
    agent = lockstep_agent
    for d in DRONES:
        agent._on_state(state(d, 0), "k")
    agent._on_clock(Clock(tick=0, t=0.0), "k")
    thread, out = observe_in_background(agent, 0)
    thread.join(5.0)
    assert not thread.is_alive()
    assert all(n.cooperative and n.plan is None for n in out[0].neighbours) and agent.stale_count == 0


def test_neighbours_plans_reach_the_controller_as_sent(realtime_agent):
    agent = realtime_agent
    sent = PlanMsg(drone="cf2", tick=8, t0=0.8, dt=0.05, states=np.tile([0.5, 0, 1.5, 0.1, 0, 0], (21, 1)))
    sent.states[3, 0] = 0.7
    agent._on_plan(sent, "k")
    agent._on_state(state("cf2", 8, t=0.79), "k")
    agent._on_state(state("cf1", 8), "k")
    (neighbour,) = agent.observation(8).neighbours
    assert (neighbour.t, neighbour.plan.t0, neighbour.plan.dt) == (0.79, 0.8, 0.05)
    np.testing.assert_array_equal(neighbour.plan.states, sent.states)


def test_stale_neighbours_add_up_over_steps(realtime_agent):
    agent = realtime_agent
    agent._on_plan(plan("cf2", 0), "k")
    for tick in (9, 10):
        agent._on_state(state("cf2", tick), "k")
        agent._on_state(state("cf1", tick), "k")
        agent.observation(tick)
    assert agent.stale_count == 2


def observe_in_background(agent, tick: int) -> tuple[threading.Thread, list]:
    out = []
    thread = threading.Thread(target=lambda: out.append(agent.observation(tick)), daemon=True)
    thread.start()
    return thread, out


def test_lockstep_waits_for_the_plans_of_the_tick_before_except_from_the_lost_and_gone(lockstep_agent, caplog):
    agent = lockstep_agent
    for d in DRONES:
        agent._on_state(state(d, 5), "k")
    agent._on_plan(plan("cf2", 4), "k")
    agent.gone.add("cf4")  # its token went: nobody waits for it
    agent._on_clock(Clock(tick=4, t=0.4, lost=["cf3"]), "k")  # cf3 written off at tick 4: its plan of 4 is worth nothing
    agent._on_clock(Clock(tick=5, t=0.5), "k")
    thread, out = observe_in_background(agent, 5)
    thread.join(5.0)
    assert not thread.is_alive() and [n.drone for n in out[0].neighbours] == ["cf2", "cf3", "cf4"]
    agent._on_clock(Clock(tick=6, t=0.6), "k")
    for d in DRONES:
        agent._on_state(state(d, 6), "k")
    with caplog.at_level("WARNING", logger="swarm.agent"):
        thread, out = observe_in_background(agent, 6)  # no plan of tick 5 from cf2, nor cf3 (back in)
        assert wait_until(lambda: caplog.records, 10.0) and thread.is_alive()
        assert [r.getMessage() for r in caplog.records] == [
            "agent cf1, tick 6: still waiting for the plans of tick 5 of cf2,cf3"]
        agent._on_plan(plan("cf2", 5), "k")
        agent._on_plan(plan("cf3", 5), "k")
        thread.join(5.0)
    assert out[0] is not None and len(caplog.records) == 1


def test_lockstep_says_once_which_states_it_still_waits_for(lockstep_agent, caplog):
    agent = lockstep_agent
    agent._on_state(state("cf1", 2), "k")
    agent._on_state(state("cf3", 2), "k")
    agent.plans_expected = False  # (its last step made no plan: it waits for none)
    with caplog.at_level("WARNING", logger="swarm.agent"):
        thread, out = observe_in_background(agent, 2)
        assert wait_until(lambda: caplog.records, 10.0)
        thread.join(1.2)  # (another poll: still said once)
        assert [r.getMessage() for r in caplog.records] == [
            "agent cf1, tick 2: still waiting for the states of cf2,cf4"]
        agent._on_state(state("cf2", 2), "k")
        agent._on_state(state("cf4", 2), "k")
        thread.join(5.0)
    assert out[0] is not None


def test_real_time_takes_its_state_as_soon_as_it_comes_and_no_sooner():
    agent = make_agent(False)
    try:
        agent.plan_wait = 30.0
        thread, out = observe_in_background(agent, 4)
        thread.join(0.3)
        assert thread.is_alive()
        agent._on_state(state("cf1", 4), "k")
        thread.join(10.0)  # far less than the 30 s it may wait
        assert not thread.is_alive() and out[0] is not None and out[0].t == pytest.approx(0.4)
    finally:
        agent.close()


def test_a_step_passed_or_stopped_is_not_taken(lockstep_agent):
    agent = lockstep_agent
    assert not agent._passed(3)
    agent._on_clock(Clock(tick=4, t=0.4), "k")
    assert agent._passed(3) and not agent._passed(4)
    agent.stop()
    assert agent._passed(4)


def test_with_a_range_lockstep_waits_for_its_own_nearby_message_only(bus):
    agent = agent_on(bus, True, comm_radius=1.0)
    try:
        assert agent._needed(7) == ["cf1"]  # the states of those in range come in the same message
        agent._on_nearby(nearby(6, "cf2"), "k")
        assert agent._needed(7) == ["cf1"] and agent._needed(6) == ["cf1"]
    finally:
        agent.close()


@pytest.fixture
def ranged(bus):
    """cf1's real-time agent with a range of 1 m (cf2 at x = 0.5, cf3 at 1.0, cf4 at 1.5)."""
    agent = agent_on(bus, False, comm_radius=1.0)
    yield agent
    agent.close()


def test_a_drone_relayed_exactly_at_the_range_is_heard_and_one_just_past_it_dropped_and_counted(ranged):
    agent = ranged
    msg = nearby(1, "cf2", "cf3", "cf4", plans=("cf2", "cf4"), cf2=1.0, cf3=-np.nextafter(1.0, 9), cf4=2.0)
    agent._on_nearby(msg, "k")
    assert sorted(agent.states) == ["cf1", "cf2"] and agent.near == ["cf2"] and agent.overheard == 2
    assert list(agent.plans) == ["cf2"]  # cf4's plan came with it, and went with it
    assert agent.received == 3  # own state, cf2's, cf2's plan


def test_a_repeated_lockstep_tick_counts_only_what_it_brings_anew(bus):
    agent = agent_on(bus, True, comm_radius=1.0)
    try:
        agent._on_nearby(nearby(4, "cf2", "cf3"), "k")
        assert agent.received == 3
        agent._on_nearby(nearby(4, "cf2", "cf3"), "k")  # the simulator repeats tick 4
        assert agent.received == 3
        agent._on_nearby(nearby(4, "cf2", "cf3", plans=("cf3",)), "k")  # its repeat brings a plan that was late
        assert agent.received == 4 and 3 in agent.plans["cf3"]
    finally:
        agent.close()


def test_with_a_range_it_chooses_among_the_drones_of_its_newest_nearby_message(ranged):
    agent = ranged
    agent._on_nearby(nearby(5, "cf2", "cf3", "cf4", cf4=0.9), "k")
    own = agent.states["cf1"]
    assert agent._candidates(own) == ["cf2", "cf3", "cf4"] and agent._chosen_neighbours(own) == ["cf2", "cf4", "cf3"]
    agent._on_nearby(nearby(6, "cf3"), "k")  # cf2 and cf4 no longer in range: their old states do not count
    own = agent.states["cf1"]
    assert agent._candidates(own) == ["cf3"] and agent.states["cf2"].tick == 5


def test_a_source_relaying_another_range_than_its_own_is_said_once(ranged, caplog):
    agent = ranged
    for tick in (1, 2):
        agent._on_nearby(nearby(tick, "cf2", radius=2.5), "k")
    assert caplog.text.count("relays the drones within 2.5 m, this agent's scenario says 1 m") == 1
    assert agent.near == ["cf2"]  # the message itself is taken (the source's range is the wider one)


def test_real_time_steps_once_per_tick_on_its_nearby_message(ranged):
    agent = ranged
    for msg in (nearby(5, "cf2"), nearby(5, "cf2"), nearby(4), nearby(6)):
        agent._on_nearby(msg, "k")
    assert [agent.ticks.get_nowait() for _ in range(agent.ticks.qsize())] == [5, 6]


def test_the_published_counters_are_the_agents_own(ranged, bus):
    agent = ranged
    outbox = Outbox(agent)
    try:
        agent.bad.add("k", "a test's bad message")
        stale = nearby(9, "cf2", "cf4", plans=("cf2",), cf2=0.3, cf4=5.0)  # cf4 relayed from 5 m: overheard
        stale.plans[0] = plan("cf2", 0)  # 0.9 s old at the step: stale
        agent._on_nearby(stale, "k")
        assert agent.step(9)
        telemetry = next(m for m in outbox.take(3) if m.kind == "telemetry")
        assert (telemetry.bad_messages, telemetry.stale_neighbours, telemetry.overheard, telemetry.neighbours,
                telemetry.received) == (1, 1, 1, 1, 3)
    finally:
        outbox.close()


def test_lockstep_waits_at_tick_1_for_the_plans_of_tick_0(lockstep_agent):
    agent = lockstep_agent
    for d in DRONES:
        agent._on_state(state(d, 1), "k")
    for d in ("cf2", "cf3"):
        agent._on_plan(plan(d, 0), "k")
    agent._on_clock(Clock(tick=1, t=0.1), "k")
    thread, out = observe_in_background(agent, 1)
    thread.join(0.5)
    assert thread.is_alive()  # cf4's plan of tick 0 is still on its way
    agent._on_plan(plan("cf4", 0), "k")
    thread.join(5.0)
    assert out[0] is not None and all(n.plan is not None for n in out[0].neighbours)


def test_with_a_range_an_agent_says_once_when_no_nearby_message_comes_after_the_start(bus, caplog, monkeypatch):
    """A mocap bridge started without --comm-radius relays nothing: the agent says what is missing."""
    import agent.process as process

    monkeypatch.setattr(process, "UNRELAYED_AFTER", 0.0)
    agent = agent_on(bus, False, comm_radius=1.0)
    try:
        agent._say_if_unrelayed()
        assert "no Nearby message" not in caplog.text  # not started yet: nothing is due
        agent._on_cmd(Command(target="all", command="start"), "k")
        agent._say_if_unrelayed()
        agent._say_if_unrelayed()
        assert caplog.text.count("no Nearby message on swarm/process-test/nearby/cf1") == 1
        assert "swarm mocap --comm-radius 1" in caplog.text
    finally:
        agent.close()


def test_a_relayed_plan_beyond_the_bounds_is_dropped_alone(ranged):
    """A states' source that relays a bad plan (the mocap bridge does not check plans against a
    scenario) costs the agent that plan, not its step."""
    agent = ranged
    msg = nearby(3, "cf2", "cf3", plans=("cf2", "cf3"))
    msg.plans[0].states[:, 3] = 50.0  # cf2's plan flies at 50 m/s
    agent._on_nearby(msg, "nearby/cf1")
    assert agent.near == ["cf2", "cf3"] and "cf2" not in agent.plans and 2 in agent.plans["cf3"]
    assert agent.bad.reasons() == {"nearby/cf1": {"implausible": 1}} and agent.states["cf1"].tick == 3


def test_an_implausible_own_state_ahead_in_ticks_does_not_move_the_order_past_the_real_ones(bus):
    """Its own state is checked before its tick is believed: a garbled message of tick 15 must not
    make the real ticks 6, 7, ... look old."""
    keys = bus.keys
    agent = agent_on(bus, False, comm_radius=1.0)
    try:
        assert bus.put_until(keys.nearby("cf1"), encode(nearby(5, "cf2")), lambda: "cf1" in agent.states)
        wild = nearby(15, "cf2")
        wild.states[0].vel = np.array([100.0, 0, 0])
        bus.session.put(keys.nearby("cf1"), encode(wild))
        assert wait_until(lambda: agent.bad.total == 1)
        assert bus.put_until(keys.nearby("cf1"), encode(nearby(6, "cf2")), lambda: agent.states["cf1"].tick == 6)
    finally:
        agent.close()


def test_with_a_range_the_k_nearest_plausible_are_taken_and_an_implausible_one_gives_way_to_the_next(bus):
    """cf1 with K = 2 and five drones in range: it takes the two nearest whose states are plausible,
    in drone order; an implausible near one is counted and the next nearest takes its place, and a bad
    plan goes alone. What it passes over still counts as taken in (``received``)."""
    drones = ["cf1", "cf2", "cf3", "cf4", "cf5", "cf6"]
    agent = AgentProcess("cf1", drones, CountingController(), np.zeros((0, 3)), 2, 0.5, BusConfig(hub_port=bus.port),
                         "process-test", lockstep=False, plan_wait=0.05, ready_wait=0.0, comm_radius=2.0,
                         bounds=PhysicalBounds.of_scenario(load_scenario("forest-a")), dt=0.1)
    try:
        at = {"cf2": 1.5, "cf3": 0.4, "cf4": 0.2, "cf5": 0.9, "cf6": 0.9}
        msg = Nearby(drone="cf1", tick=5, radius=2.0,
                     states=[state(d, 5, at.get(d, 0.0)) for d in drones],
                     plans=[PlanMsg(drone=d, tick=4, t0=0.4, dt=0.1, states=np.tile([at[d], 0, 1.5, 0, 0, 0], (21, 1)))
                            for d in ("cf3", "cf4", "cf5")])
        msg.states[3].vel = np.array([99.0, 0, 0])  # cf4, the nearest: implausible
        msg.plans[0].states[:, 3] = 50.0  # cf3's plan: implausible
        agent._on_nearby(msg, "nearby/cf1")
        assert agent.near == ["cf3", "cf5"]  # cf4 gave way to cf5 (cf6, as near, comes after it in drone order)
        assert "cf3" not in agent.plans and 4 in agent.plans["cf5"] and "cf4" not in agent.states
        assert agent.bad.reasons() == {"nearby/cf1": {"implausible": 2}}
        assert agent.received == 1 + 2 + 1 + 2  # own, cf3 and cf5 with cf5's plan, cf2 and cf6 passed over
        assert agent._chosen_neighbours(agent.states["cf1"]) == ["cf3", "cf5"]
    finally:
        agent.close()
