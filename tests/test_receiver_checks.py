"""What receivers check beyond decoding (swarm_common/bus.py): the order of ticks (TickOrder)
and what a drone can physically do (PhysicalBounds)."""

import numpy as np

from swarm_common.bus import PhysicalBounds, TickOrder
from swarm_common.scenario import load_scenario
from swarm_common.wire import PlanMsg, Setpoint, State


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_in_order_ticks_repeats_and_late_ones():
    order = TickOrder(0.1, clock=Clock())
    assert [order.admit("state/cf1", k) for k in (0, 1, 1, 2, 1)] == ["new", "new", "same", "new", "old"]
    assert order.old == 1 and order.far == 0


def test_a_far_future_tick_is_refused_and_the_real_stream_goes_on():
    clock = Clock()
    order = TickOrder(0.1, clock=clock)
    for k in range(5):
        clock.now = 0.1 * k
        assert order.admit("state/cf1", k) == "new"
    assert order.admit("state/cf1", 10**6) == "far"
    assert order.admit("state/cf2", 10**6) == "far"  # a stream seen first is bounded by the others
    assert order.admit("state/cf1", 5) == "new"
    assert order.far == 2 and order.newest_tick("state/cf1") == 5


def test_the_bound_grows_with_the_time_since_the_newest_tick():
    clock = Clock()
    order = TickOrder(0.1, slack=20, clock=clock)
    assert order.admit("state/cf1", 0) == "new"
    assert order.admit("state/cf1", 21) == "far"  # more than the slack at once
    clock.now = 3.0  # 3 s without news: a real stream may be 20 + 60 ticks on
    assert order.admit("state/cf1", 80) == "new"
    assert order.admit("state/cf1", 180) == "far"


def test_an_order_that_follows_another_is_bounded_by_the_newest_tick_of_either():
    """Plans follow states: a plan as new as the newest state is plausible, however long no plan
    came (time does not pass here, as in a lockstep run faster than real time); one far past both
    is not."""
    clock = Clock()
    states = TickOrder(0.1, clock=clock)
    plans = TickOrder(0.1, keep_old=True, clock=clock, follows=states)
    alone = TickOrder(0.1, keep_old=True, clock=clock)
    for order in (plans, alone):
        assert order.admit("plan/cf2", 2) == "new"
    for k in range(3, 204, 10):
        assert states.admit("state/cf1", k) == "new"
    assert alone.admit("plan/cf2", 203) == "far"
    assert plans.admit("plan/cf2", 203) == "new"
    assert plans.admit("plan/cf3", 203 + 21) == "far"  # past the slack of the newest state too
    assert states.newest_tick("plan/cf2") is None  # the order followed is not changed


def test_a_lower_tick_on_another_stream_does_not_pull_the_bound_back():
    clock = Clock()
    order = TickOrder(0.1, slack=20, clock=clock)
    assert all(order.admit("state/cf1", k) == "new" for k in range(10, 101, 10))
    assert order.admit("state/cf2", 50) == "new"  # a drone behind the others (a late joiner)
    assert order.admit("state/cf1", 101) == "new" and order.far == 0
    assert order.admit("state/cf3", 121) == "new" and order.admit("state/cf3", 142) == "far"


def test_a_forgery_that_got_in_first_loses_to_the_real_stream():
    """One forged tick adopted (within the slack of a fresh receiver), then the real stream from 0,
    with refused far-future forgeries between its messages: adopted after ``confirm`` advances."""
    clock = Clock()
    order = TickOrder(0.1, confirm=5, clock=clock)
    assert order.admit("state/cf1", 15) == "new"
    verdicts = []
    for k in range(8):
        clock.now = 0.1 * k
        verdicts.append(order.admit("state/cf1", k))
        assert order.admit("state/cf1", 10**6) == "far"  # the same forgery, replayed
    assert verdicts == ["old"] * 5 + ["new"] * 3
    assert order.newest_tick("state/cf1") == 7


def test_a_late_joiner_locks_on_to_a_running_stream():
    clock = Clock()
    order = TickOrder(0.1, confirm=5, clock=clock)
    clock.now = 0.5  # joined 0.5 s after the sender's tick 0: 20 + 10 ticks allowed
    verdicts = [order.admit("state/cf1", 400 + k // 5) for k in range(30)]  # 50 Hz mocap, tick = int(t/dt)
    assert verdicts[0] == "far" and "new" in verdicts and verdicts[-1] in ("new", "same")


def test_keep_old_still_reports_old():
    clock = Clock()
    order = TickOrder(0.1, keep_old=True, clock=clock)
    for k in (0, 1, 2):
        order.admit("plan/cf2", k)
    assert order.admit("plan/cf2", 1) == "old"  # the subscriber still delivers it (keep_old)


def test_physical_bounds_of_a_scenario():
    sc = load_scenario("forest-b")
    bounds = PhysicalBounds.of_scenario(sc)
    v, a = sc.limits.v_max, sc.limits.a_max
    assert bounds.violation(State(drone="cf1", pos=np.array([1.0, 2.0, 1.5]), vel=np.array([v, 0, 0]))) is None
    fall = np.sqrt(2 * 9.81 * (sc.region.z_max + 1))  # a drone whose motors stopped may fall this fast
    assert bounds.speed == max(3 * v, fall) + 1
    assert bounds.violation(State(drone="cf1", pos=np.zeros(3), vel=np.array([0, 0, -fall]))) is None
    assert "speed" in bounds.violation(State(drone="cf1", pos=np.zeros(3), vel=np.array([0, 0, -(bounds.speed + 0.5)])))
    reach = v * sc.mission.duration + 5.0
    assert "outside" in bounds.violation(State(drone="cf1", pos=np.array([0.0, sc.region.width + reach + 1, 1.0])))
    assert "outside" in bounds.violation(State(drone="cf1", pos=np.array([0.0, 0.0, -1.5])))  # under the ground
    plan = np.zeros((21, 6))
    plan[:, 0] = np.linspace(0, 2, 21)
    assert bounds.violation(PlanMsg(drone="cf1", states=plan)) is None
    plan[5, 4] = bounds.speed + 0.5
    assert "plan speed" in bounds.violation(PlanMsg(drone="cf1", states=plan))
    plan[5, 4] = 0.0
    plan[-1, 1] = sc.region.width + reach + 1  # its last position: outside
    assert "plan position" in bounds.violation(PlanMsg(drone="cf1", states=plan))
    plan[-1, 1], plan[0, 2] = 0.0, -1.5  # its first: under the ground
    assert "plan position" in bounds.violation(PlanMsg(drone="cf1", states=plan))
    plan[0, 2] = 1.0
    for speed in (bounds.speed * (1 - 1e-9), bounds.speed * (1 + 1e-9)):  # any row, any axis, either side of the bound
        for row, axis in ((0, 3), (10, 5), (20, 4)):
            plan[row, axis] = speed
            assert (bounds.violation(PlanMsg(drone="cf1", states=plan)) is not None) == (speed > bounds.speed)
            plan[row, axis] = 0.0
    assert bounds.violation(Setpoint(drone="cf1", acc=np.array([a, 0, 0]))) is None
    assert "acceleration" in bounds.violation(Setpoint(drone="cf1", acc=np.array([0, 0, 3 * a + 1.5])))


def test_the_simulator_refuses_setpoints_for_ticks_it_has_not_published():
    """A setpoint answers a published state: one for a later tick is forged, even five in a row,
    and never shuts out the real stream (the simulator's TickOrder has a ceiling)."""
    published = {"tick": 5}
    order = TickOrder(0.1, clock=Clock(), ceiling=lambda: published["tick"])
    assert [order.admit("setpoint/cf1", k) for k in (3, 4, 5)] == ["new", "new", "new"]
    assert [order.admit("setpoint/cf1", 6 + k) for k in range(6)] == ["far"] * 6
    assert order.far == 6 and order.newest_tick("setpoint/cf1") == 5
    published["tick"] = 6
    assert order.admit("setpoint/cf1", 6) == "new"


def test_a_state_whose_time_is_not_its_ticks_is_refused():
    bounds = PhysicalBounds.of_scenario(load_scenario("forest-b"))  # dt 0.1 s
    here = dict(drone="cf1", pos=np.array([1.0, 2.0, 1.5]), vel=np.zeros(3))
    assert bounds.violation(State(tick=20, t=2.0, **here)) is None
    assert bounds.violation(State(tick=20, t=2.07, **here)) is None  # a mocap bridge's t lies within its tick's period
    assert "is not tick 20" in bounds.violation(State(tick=20, t=1e12, **here))
    assert "is not tick 20" in bounds.violation(State(tick=20, t=1.85, **here))
