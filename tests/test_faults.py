"""The pieces behind lost drones and injected faults, fed inputs: the simulator's failsafe and the
orchestrator's fault plan (the flights that use them are in test_distributed.py)."""

import numpy as np
import pytest

from orchestrator.distributed import Fault, FaultPlan
from simulator.failsafe import FLYING, HOVERING, LANDED, LANDING, Failsafe

DT = 0.1


def fly_failsafe(controlled_until: float, back_at: float | None, steps: int, z0: float = 1.5):
    """One drone under the failsafe on a double integrator; its controller goes at ``controlled_until``
    and comes back at ``back_at``. Returns (times, phases, positions, events)."""
    fs = Failsafe(["cf1"], a_max=2.0, dt=DT)
    pos, vel = np.array([[0.0, 0.0, z0]]), np.zeros((1, 3))
    phases, heights, events = [], [], []
    for k in range(steps):
        t = k * DT
        ok = t < controlled_until or (back_at is not None and t >= back_at)
        events += [(round(t, 1), e) for e in fs.update(t, {"cf1": ok}, pos, {"cf1": 0})]
        acc = fs.acceleration("cf1", pos[0], vel[0]) if fs.overrides("cf1") else np.zeros(3)
        pos, vel = pos + DT * vel + 0.5 * DT**2 * acc, vel + DT * acc
        phases.append(fs.phase["cf1"])
        heights.append(float(pos[0, 2]))
    return phases, heights, events, fs


def test_without_a_controller_it_hovers_for_the_hover_timeout_then_lands_and_stays_down():
    phases, heights, events, fs = fly_failsafe(controlled_until=1.0, back_at=None, steps=120)
    assert events[:2] == [(1.0, "hovering:cf1"), (4.0, "landing:cf1")]  # hover_timeout 3 s
    assert events[2][1] == "landed:cf1" and 6.5 <= events[2][0] <= 8.0  # ~land_duration 3 s from 1.5 m
    assert heights[-1] == pytest.approx(0.0, abs=0.01) and min(heights) > -0.01  # on the ground, not under
    assert phases[-1] == LANDED and fs.ever_lost() == ["cf1"]


def test_a_controller_back_while_hovering_flies_on_but_not_once_it_lands():
    phases, _, events, fs = fly_failsafe(controlled_until=1.0, back_at=2.5, steps=40)
    assert (2.5, "controller-recovered:cf1") in events and phases[-1] == FLYING and fs.ever_lost() == []
    phases, _, events, fs = fly_failsafe(controlled_until=1.0, back_at=4.5, steps=60)
    assert (4.0, "landing:cf1") in events and phases[-1] in (LANDING, LANDED)  # too late: it stays down
    assert not any("recovered" in e for _, e in events) and fs.ever_lost() == ["cf1"]
    assert HOVERING in phases


def test_faults_land_on_the_first_tick_at_or_after_their_time_a_thaw_before_new_faults():
    plan = FaultPlan([Fault.parse("freeze:cf2@0.25+1.0"), Fault.parse("kill:cf3@1.3"),
                      Fault.parse("kill:cf1@0.3")], DT, lockstep=True)
    assert plan.hold_ticks() == {3, 13}  # 0.25 -> tick 3 (never earlier), 1.25 -> 13, 1.3 -> 13, 0.3 -> 3
    assert [(s.action, s.drone) for s in plan.due(0.3)] == [("freeze", "cf2"), ("kill", "cf1")]
    assert [(s.action, s.drone) for s in plan.due(1.3)] == [("thaw", "cf2"), ("kill", "cf3")]
    assert plan.due(9.9) == []
    realtime = FaultPlan([Fault.parse("freeze:cf2@0.25+1.0")], DT, lockstep=False)
    assert realtime.hold_ticks() == set() and realtime.due(0.2) == []
    assert [s.action for s in realtime.due(0.25)] == ["freeze"] and [s.action for s in realtime.due(1.3)] == ["thaw"]


def test_the_recorder_files_the_lost_list_once_keeps_only_applied_setpoints_and_waits_for_the_last_states():
    """What the orchestrator's recorder believes at the end of a run (a real session, messages fed
    to its handlers directly)."""
    import threading

    from orchestrator.recorder import Recorder
    from swarm_common.bus import BusConfig, free_port, open_session
    from swarm_common.wire import Clock, Keys, Setpoint, State

    session = open_session(BusConfig(hub_port=free_port(), is_hub=True))
    try:
        rec = Recorder(session, Keys("rec-test"), ["cf1", "cf2"], None, DT)
        for d in ("cf1", "cf2"):
            rec._on_state(State(drone=d, tick=3, t=0.3, pos=np.zeros(3), vel=np.zeros(3)), "k")
            rec._on_setpoint(Setpoint(drone=d, tick=3, t=0.3, acc=np.ones(3)), "k")
        rec._on_clock(Clock(tick=4, t=0.4, unapplied=["cf2"]), "k")  # the simulator braked cf2 at tick 3
        np.testing.assert_array_equal(rec.trajectory(DT).acc_cmd[0], [[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]])
        rec._on_clock(Clock(tick=9, t=0.9, done=True, lost=["cf2"]), "k")
        rec._on_clock(Clock(tick=9, t=0.9, done=True, lost=["cf1", "cf2"]), "k")  # a repeat after the agents left
        assert rec.lost == ["cf2"] and rec.done_tick == 9
        assert not rec.wait_last_states(0.05)

        def late_states():
            for d in ("cf1", "cf2"):
                rec._on_state(State(drone=d, tick=9, t=0.9, pos=np.zeros(3), vel=np.zeros(3)), "k")

        threading.Timer(0.2, late_states).start()
        assert rec.wait_last_states(5.0)
        # Of ticks 0-2 and 4-8 nothing or (tick 5) one drone's state came: the record says which are missing.
        rec._on_state(State(drone="cf1", tick=5, t=0.5, pos=np.zeros(3), vel=np.zeros(3)), "k")
        assert rec.missing_ticks() == [0, 1, 2, 4, 5, 6, 7, 8]
        assert len(rec.trajectory(DT).t) == 2  # ticks 3 and 9: only complete rows
    finally:
        session.close()
