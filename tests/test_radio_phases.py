"""The radio bridge's per-drone phase machine (radio_bridge/phases.py), phase by phase.

No link, thread or bus: a simulated clock at the bridge's loop rate feeds ``DronePhases`` the
inputs a drone's thread would see, and the tests read its decisions (link calls and events),
with their timing.
"""

from __future__ import annotations

import numpy as np
import pytest

from radio_bridge.phases import LANDING_GRACE, LANDING_SETTLE, Action, DronePhases, Inputs, Received
from swarm_common.fleet import Flight
from swarm_common.wire import Command, Setpoint, State

FLIGHT = Flight(geofence=(-1.0, 6.0, -2.0, 2.0))
PERIOD = 1.0 / FLIGHT.extpos_rate


def within_a_tick(seconds: float):
    """A duration as the drone's loop can measure it: to one loop period."""
    return pytest.approx(seconds, abs=PERIOD + 1e-9)


class Pilot:
    """Drives one ``DronePhases`` on a simulated clock, as the radio bridge's drone thread does."""

    def __init__(self, flight: Flight = FLIGHT, act=None, own_clock: bool = False) -> None:
        """``own_clock``: the phases read the time from a clock of their own (this pilot's), not from
        the inputs, as the radio bridge's do (so a link call that blocks moves it on)."""
        self.flight = flight
        self.t = 0.0
        self.clock = (lambda: self.t) if own_clock else None
        self.phases = DronePhases("cf1", flight, 0.0, act=act, clock=self.clock)
        self.pos = np.array([0.0, 0.0, 0.0])
        self.vel = np.zeros(3)
        self.mocap_on = True
        self.mocap: Received | None = None
        self.setpoint: Received | None = None
        self.agent_rate: float | None = None  # Hz: an agent publishing fresh setpoints
        self.agent_alive = True
        self.link_lost: str | None = None
        self.log: list[tuple[float, Action]] = []
        self.phases.connected(0.0)

    def inputs(self) -> Inputs:
        if self.mocap_on:
            self.mocap = Received(State(drone="cf1", tick=int(self.t * 10), t=self.t, pos=self.pos.copy(),
                                        vel=self.vel.copy()), self.t)
        if self.agent_rate and (self.setpoint is None or self.t - self.setpoint.at >= 1.0 / self.agent_rate - 1e-9):
            tick = 0 if self.setpoint is None else self.setpoint.msg.tick + 1
            self.setpoint = Received(Setpoint(drone="cf1", tick=tick, t=self.t, acc=np.array([0.2, 0.0, 0.0])),
                                     self.t)
        return Inputs(self.t, self.mocap, self.setpoint, self.agent_alive, self.link_lost)

    def record(self, actions: list[Action]) -> list[Action]:
        """Log the decisions; a phase entered meanwhile began now (or at the phases' own clock)."""
        self.log += [(self.t, a) for a in actions]
        if any(a.name == "event" and a.args[0].split(":")[0] == self.phases.phase for a in actions):
            assert self.phases.since == (self.clock() if self.clock else self.t), self.phases.phase
        return actions

    def command(self, what: str, pos: list[float] | None = None) -> list[Action]:
        return self.record(self.phases.command(Command(target="cf1", command=what, pos=pos or []), self.inputs()))

    def run(self, seconds: float) -> None:
        """Loop ticks for ``seconds`` of simulated time."""
        for _ in range(int(round(seconds / PERIOD))):
            self.t = round(self.t + PERIOD, 9)
            self.record(self.phases.update(self.inputs()))

    def run_until(self, phase: str, limit: float = 30.0) -> float:
        """Tick until the phase is ``phase``; the simulated time it was entered."""
        end = self.t + limit
        while self.phases.phase != phase:
            assert self.t < end, f"never reached {phase}; events: {self.events()}"
            self.run(PERIOD)
        return self.t

    def events(self) -> list[str]:
        return [a.args[0] for _, a in self.log if a.name == "event"]

    def calls(self, name: str) -> list[tuple[float, tuple]]:
        return [(t, a.args) for t, a in self.log if a.name == name]

    def airborne(self) -> None:
        """Take off and hand over to the agent: the drone hovers at 1 m, waiting for setpoints."""
        self.command("takeoff")
        self.run_until("taking-off")
        self.pos = np.array([0.0, 0.0, self.flight.takeoff_height])
        self.run_until("airborne")
        self.command("start")
        assert self.phases.phase == "hovering"

    def assert_a_new_takeoff_waits_airborne_for_its_own_start(self) -> None:
        """A take-off now flies up and stays airborne: an earlier take-off's start did not carry over."""
        self.command("takeoff")
        self.pos = np.array([0.0, 0.0, self.flight.takeoff_height])
        self.run_until("airborne")
        self.run(1.0)
        assert self.phases.phase == "airborne"

    def flying(self) -> None:
        self.airborne()
        self.agent_rate = 10.0
        self.run_until("flying")


def test_takeoff_resets_the_estimator_then_waits_for_it_to_settle():
    pilot = Pilot()
    pilot.pos = np.array([0.3, -0.2, 0.0])
    actions = pilot.command("takeoff")
    assert [a.name for a in actions] == ["reset_estimator", "event"]
    assert np.allclose(actions[0].args[0], [0.3, -0.2, 0.0])
    assert pilot.phases.phase == "arming"
    started = pilot.run_until("taking-off")
    assert started == within_a_tick(FLIGHT.estimator_settle)
    (t, args), = pilot.calls("takeoff")
    assert args == (FLIGHT.takeoff_height, FLIGHT.takeoff_duration)
    airborne = pilot.run_until("airborne")
    assert airborne - started == within_a_tick(FLIGHT.takeoff_duration)


def test_takeoff_without_mocap_waits_for_it_then_is_refused():
    from radio_bridge.phases import TAKEOFF_MOCAP_WAIT

    pilot = Pilot()
    pilot.mocap_on = False
    assert pilot.command("takeoff") == [
        Action("event", (f"takeoff waits for a mocap position (up to {TAKEOFF_MOCAP_WAIT:g} s)",))]
    asked = pilot.t
    pilot.run(TAKEOFF_MOCAP_WAIT + 1.0)
    refused = [t for t, a in pilot.log if a.name == "event" and a.args[0].startswith("takeoff refused")]
    assert refused == [within_a_tick(asked + TAKEOFF_MOCAP_WAIT)]
    assert pilot.phases.phase == "ready"
    assert pilot.calls("takeoff") == [] and pilot.calls("reset_estimator") == []
    pilot.mocap_on = True  # mocap after the refusal: nothing takes off by itself
    pilot.run(2.0)
    assert pilot.calls("reset_estimator") == [] and pilot.phases.phase == "ready"


def test_a_takeoff_asked_a_moment_before_the_mocap_arrives_goes_ahead():
    """The flight's orchestrator saw every drone's state; this bridge may hear one a little later."""
    pilot = Pilot()
    pilot.mocap_on = False
    pilot.command("takeoff")
    pilot.run(0.5)
    pilot.mocap_on, seen = True, pilot.t + PERIOD
    pilot.run_until("arming")
    (t_reset, (where,)), = pilot.calls("reset_estimator")
    assert t_reset == within_a_tick(seen) and np.allclose(where, pilot.pos)  # at the first position heard
    pilot.run_until("airborne")
    assert pilot.calls("takeoff") and not any(e.startswith("takeoff refused") for e in pilot.events())


def test_a_land_command_cancels_a_takeoff_waiting_for_mocap():
    pilot = Pilot()
    pilot.mocap_on = False
    pilot.command("takeoff")
    pilot.run(0.5)
    pilot.command("land")
    pilot.mocap_on = True
    pilot.run(3.0)
    assert "takeoff cancelled: land command" in pilot.events()
    assert pilot.calls("reset_estimator") == [] and pilot.phases.phase == "ready"


def test_mocap_lost_while_arming_returns_to_ready():
    pilot = Pilot()
    pilot.command("takeoff")
    pilot.mocap_on = False
    pilot.run(FLIGHT.mocap_timeout + 2 * PERIOD)
    assert pilot.phases.phase == "ready"
    assert "ready: mocap lost before take-off" in pilot.events()
    pilot.run(2.0)
    assert pilot.calls("takeoff") == []


def test_land_while_arming_cancels_the_takeoff():
    pilot = Pilot()
    pilot.command("takeoff")
    pilot.command("land")
    assert pilot.phases.phase == "ready"
    pilot.run(2.0)
    assert pilot.calls("takeoff") == []


def test_a_failed_estimator_reset_stops_the_takeoff():
    """Decisions are carried out as they are made: a link call that raises stops the rest."""
    def act(action: Action) -> None:
        if action.name == "reset_estimator":
            raise OSError("radio timeout")

    pilot = Pilot(act=act)
    with pytest.raises(OSError):
        pilot.command("takeoff")
    assert pilot.phases.phase == "ready"
    pilot.run(2.0)
    assert pilot.calls("takeoff") == []


def test_fresh_setpoints_fly_and_stream_full_state_at_the_setpoint_rate():
    pilot = Pilot()
    pilot.flying()
    before = len(pilot.calls("send_full_state"))
    pilot.run(2.0)
    sent = pilot.calls("send_full_state")[before:]
    assert len(sent) == pytest.approx(2.0 * FLIGHT.setpoint_rate, abs=1)
    assert pilot.phases.phase == "flying"
    _, (pos, vel, acc) = sent[-1]
    assert np.allclose(acc, [0.2, 0.0, 0.0])  # the agent's acceleration, integrated from the drone's state
    assert vel[0] > 0.0


def test_silent_agent_brakes_hovers_then_lands_after_the_hover_timeout():
    pilot = Pilot()
    pilot.flying()
    pilot.agent_rate = None
    silent_from = pilot.setpoint.at
    braking = pilot.run_until("braking")
    assert braking - silent_from == within_a_tick(FLIGHT.agent_timeout)
    hovering = pilot.run_until("hovering")
    landing = pilot.run_until("landing")
    assert landing - hovering == within_a_tick(FLIGHT.hover_timeout)
    assert "landing: hovered without an agent" in pilot.events()
    assert [t for t, _ in pilot.calls("hand_back")] == [landing]
    assert pilot.calls("land") == [(landing, (FLIGHT.land_height, FLIGHT.land_duration))]


def test_a_gone_agent_token_brakes_even_with_fresh_setpoints():
    pilot = Pilot()
    pilot.flying()
    pilot.agent_alive = False  # setpoints keep arriving (e.g. replayed), but the agent is gone
    pilot.run(2 * PERIOD)
    assert pilot.phases.phase in ("braking", "hovering")


@pytest.mark.parametrize("waiting", ["braking", "hovering"])
def test_setpoints_resume_a_braking_or_hovering_drone_on_the_first_fresh_one(waiting):
    pilot = Pilot()
    pilot.flying()
    pilot.agent_rate = None
    pilot.run_until(waiting)
    pilot.agent_rate = 10.0
    since = pilot.t
    assert pilot.run_until("flying") == pytest.approx(since + PERIOD, abs=1e-9)
    assert pilot.events()[-1] == "flying" and pilot.events()[-2].startswith(waiting)


def test_lost_mocap_in_flight_lands_within_the_mocap_timeout():
    pilot = Pilot()
    pilot.flying()
    pilot.mocap_on = False
    last_seen = pilot.mocap.at
    landing = pilot.run_until("landing")
    assert landing - last_seen == within_a_tick(FLIGHT.mocap_timeout)
    assert "landing: mocap lost" in pilot.events()


@pytest.mark.parametrize("where", [(6.1, 0.0), (-1.1, 0.0), (3.0, 2.1), (3.0, -2.1)],
                         ids=["x-above", "x-below", "y-above", "y-below"])
def test_leaving_the_geofence_on_any_side_lands(where):
    pilot = Pilot()
    pilot.flying()
    pilot.pos = np.array([where[0], where[1], 1.0])
    pilot.run(PERIOD)
    assert pilot.phases.phase == "landing"
    assert "landing: left the geofence" in pilot.events()


@pytest.mark.parametrize("phase", ["taking-off", "airborne"])
def test_leaving_the_geofence_before_the_agent_flies_it_lands_too(phase):
    """Every airborne phase is fenced, not only those the agent drives (a take-off drifting out)."""
    pilot = Pilot()
    pilot.command("takeoff")
    pilot.run_until("taking-off")
    if phase == "airborne":
        pilot.pos = np.array([0.0, 0.0, FLIGHT.takeoff_height])
        pilot.run_until("airborne")
    pilot.pos = np.array([6.1, 0.0, pilot.pos[2]])
    pilot.run(PERIOD)
    assert pilot.phases.phase == "landing" and "landing: left the geofence" in pilot.events()


def test_a_restarted_agents_setpoints_fly_though_their_ticks_start_again_lower():
    """A new acceleration is one of another tick, lower ones too (the agent restarted, a second run)."""
    pilot = Pilot()
    pilot.flying()
    pilot.run(1.0)
    assert pilot.setpoint.msg.tick > 5
    pilot.agent_rate = None
    pilot.setpoint = Received(Setpoint(drone="cf1", tick=0, t=pilot.t, acc=np.array([0.0, 0.7, 0.0])), pilot.t)
    pilot.run(PERIOD)
    assert pilot.phases.phase == "flying" and pilot.phases.applied_tick == 0
    assert pilot.phases.integrator.ref.acc[1] == pytest.approx(0.7)


def test_inside_the_geofence_keeps_flying():
    pilot = Pilot()
    pilot.flying()
    for x, y in [(5.9, 1.9), (-0.9, -1.9), (3.0, 0.0)]:
        pilot.pos = np.array([x, y, 1.0])
        pilot.run(PERIOD)
    assert pilot.phases.phase == "flying"


def test_land_on_a_pad_flies_there_at_altitude_then_lands_and_stops_the_motors():
    pilot = Pilot()
    pilot.flying()
    pilot.pos = np.array([2.0, 0.0, 1.0])
    actions = pilot.command("land", [2.0, 1.2])
    assert [a.name for a in actions] == ["hand_back", "go_to", "event"]
    target, duration = actions[1].args
    assert np.allclose(target, [2.0, 1.2, 1.0])
    assert duration == pytest.approx(max(1.0, 1.2 / FLIGHT.pad_speed))
    to_pad = pilot.t
    pilot.agent_rate = None
    landing = pilot.run_until("landing")
    assert landing - to_pad == within_a_tick(duration)
    assert "landing: over the pad" in pilot.events()
    pilot.pos = np.array([2.0, 1.2, FLIGHT.land_height])  # touched down
    landed = pilot.run_until("landed")
    assert landed - landing == within_a_tick(FLIGHT.land_duration + LANDING_SETTLE)
    assert pilot.calls("motors_off") == [(landed, ())]


@pytest.mark.parametrize("pad, why", [
    ([7.5, 0.0], "outside the geofence"),  # x beyond 6
    ([2.0, -2.5], "outside the geofence"),  # y below -2
    ([3.0, 0.0], "passes the cylinder at (2.50, 0.10)"),  # the way there crosses a tree
    ([2.5, 0.1], "passes the cylinder at (2.50, 0.10)"),  # a pad in the tree
    ([float("nan"), 0.0], "not a finite [x, y]"),
])
def test_a_pad_that_is_unsafe_to_fly_to_is_refused_and_the_drone_lands_in_place(pad, why):
    pilot = Pilot()
    pilot.phases = DronePhases("cf1", FLIGHT, 0.0, obstacles=np.array([[2.5, 0.1, 0.2], [4.0, 1.5, 0.3]]),
                               clearance=0.2)
    pilot.phases.connected(0.0)
    pilot.flying()
    pilot.pos = np.array([2.0, 0.0, 1.0])
    actions = pilot.command("land", pad)
    assert [a.name for a in actions] == ["event", "hand_back", "land", "event"]
    assert why in actions[0].args[0] and "refused" in actions[0].args[0]
    assert pilot.phases.phase == "landing" and not pilot.calls("go_to")


def test_a_pad_clear_of_every_cylinder_is_flown_to():
    pilot = Pilot()
    pilot.phases = DronePhases("cf1", FLIGHT, 0.0, obstacles=np.array([[2.5, 0.7, 0.2]]), clearance=0.2)
    pilot.phases.connected(0.0)
    pilot.flying()
    pilot.pos = np.array([2.0, 0.0, 1.0])
    actions = pilot.command("land", [3.0, 0.0])  # passes 0.7 - 0.2 = 0.5 m from the surface
    assert [a.name for a in actions] == ["hand_back", "go_to", "event"]


def test_motors_stop_after_the_grace_time_when_the_mocap_never_sees_it_down():
    pilot = Pilot()
    pilot.flying()
    pilot.command("land")
    landing = pilot.t
    landed = pilot.run_until("landed")  # pos stays at 1 m: the mocap never sees the touch-down
    assert landed - landing == within_a_tick(FLIGHT.land_duration + LANDING_GRACE)
    assert "landed: motors off after the grace time" in pilot.events()


def test_stop_command_lands_an_airborne_drone():
    pilot = Pilot()
    pilot.flying()
    pilot.command("stop")
    assert pilot.phases.phase == "landing"
    assert "landing: stop command" in pilot.events()


def test_a_lost_link_ends_every_decision_for_that_drone():
    pilot = Pilot()
    pilot.flying()
    pilot.link_lost = "Too many packets lost"
    pilot.run(PERIOD)
    assert pilot.phases.phase == "lost"
    assert "lost: Too many packets lost" in pilot.events()
    count = len(pilot.log)
    pilot.run(1.0)
    assert len(pilot.log) == count
    pilot.link_lost = None  # the link's error is not repeated: the drone still gets nothing, ever
    pilot.run(1.0)
    assert len(pilot.log) == count and pilot.phases.phase == "lost"


def test_each_new_mocap_sample_goes_to_the_estimator_once_and_a_repeated_one_not():
    pilot = Pilot()
    pilot.pos = np.array([0.5, -0.2, 0.0])
    pilot.run(10 * PERIOD)
    sent = [a.args for _, a in pilot.log if a.name == "send_position"]
    assert len(sent) == 10 and all(np.array_equal(args[0], [0.5, -0.2, 0.0]) for args in sent)
    pilot.mocap_on = False  # the same sample again (no new one from the mocap)
    before = len(pilot.log)
    pilot.t = round(pilot.t + PERIOD, 9)
    pilot.record(pilot.phases.update(pilot.inputs()))
    assert not any(a.name == "send_position" for _, a in pilot.log[before:])


def test_emergency_stop_needs_a_link_and_then_ends_every_decision():
    machine = DronePhases("cf1", FLIGHT)
    assert not machine.can_emergency_stop()  # still connecting: nothing to send it on
    pilot = Pilot()
    pilot.flying()
    assert pilot.phases.can_emergency_stop()
    assert [a.args[0] for a in pilot.phases.emergency_sent(pilot.t)] == ["stopped: emergency stop"]
    count = len(pilot.log)
    pilot.run(1.0)
    assert pilot.phases.phase == "stopped" and len(pilot.log) == count


def test_a_blocked_link_call_does_not_shorten_the_phase_it_starts():
    """cflib can block a send for seconds: the landing's time counts from when ``land`` returned."""
    returned = {}

    def act(action: Action) -> None:
        if action.name in ("takeoff", "land"):
            pilot.t = round(pilot.t + 0.5, 9)  # the call blocks half a second of real time
            returned[action.name] = pilot.t

    pilot = Pilot(act=act, own_clock=True)
    pilot.command("takeoff")
    pilot.run_until("taking-off")
    pilot.pos = np.array([0.0, 0.0, FLIGHT.takeoff_height])
    airborne = pilot.run_until("airborne")
    assert airborne - returned["takeoff"] == within_a_tick(FLIGHT.takeoff_duration)
    pilot.command("start")
    pilot.command("land")
    landed = pilot.run_until("landed")  # the mocap never sees it down: motors off after the grace time
    assert landed - returned["land"] == within_a_tick(FLIGHT.land_duration + LANDING_GRACE)


# --- the setpoint integrator (swarm_common/setpoints.py) ---------------------------------------

def test_a_new_acceleration_after_a_stall_moves_the_reference_on_two_setpoint_periods_at_most():
    """The reference flies on to now before a new acceleration applies, but a stalled loop never
    makes it jump by more than two setpoint periods (as for the stream itself, below)."""
    pilot = Pilot()
    pilot.flying()
    pilot.agent_rate = None
    integrator = pilot.phases.integrator
    integrator.ref.vel, integrator.ref.acc = np.array([0.8, 0.0, 0.0]), np.zeros(3)
    pilot.pos, pilot.vel = integrator.ref.pos.copy(), integrator.ref.vel.copy()  # on its reference: followed
    before = integrator.ref.pos.copy()
    pilot.phases.ref_time = pilot.t
    pilot.t = round(pilot.t + 1.0, 9)  # the loop stalled 1 s; a new acceleration is waiting
    new = Setpoint(drone="cf1", tick=pilot.setpoint.msg.tick + 1, t=pilot.t, acc=np.zeros(3))
    pilot.setpoint = Received(new, pilot.t)
    pilot.record(pilot.phases.update(pilot.inputs()))
    _, (after, _, _) = pilot.calls("send_full_state")[-1]
    assert after[0] - before[0] == pytest.approx(0.8 * 2.0 / FLIGHT.setpoint_rate, abs=1e-9)


def test_an_anchored_reference_holds_still_until_commanded():
    from swarm_common.setpoints import SetpointIntegrator

    integ = SetpointIntegrator(Flight())
    integ.anchor(np.array([1.0, 2.0, 1.0]), np.zeros(3))
    ref = integ.step(0.05)
    np.testing.assert_array_equal(ref.pos, [1.0, 2.0, 1.0])
    np.testing.assert_array_equal(ref.acc, np.zeros(3))
    assert ref.vel.shape == (3,)


def test_a_drone_anchored_faster_than_the_limit_gets_a_reference_at_the_limit_and_no_jump():
    """Anchored on a measured state above ``v_max`` (a gust, a noisy estimate): the reference starts
    at ``v_max`` along the same direction, and the next step asks no acceleration past ``a_max``."""
    from swarm_common.setpoints import SetpointIntegrator

    flight = Flight()
    integ = SetpointIntegrator(flight)
    integ.anchor(np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.5 * flight.v_max, 0.0]))
    np.testing.assert_allclose(integ.ref.vel, [0.0, flight.v_max, 0.0])
    integ.command(np.zeros(3))
    ref = integ.step(1.0 / flight.setpoint_rate)
    assert np.linalg.norm(ref.acc) <= flight.a_max + 1e-9 and np.linalg.norm(ref.vel) <= flight.v_max + 1e-9


def test_at_the_speed_limit_the_streamed_acceleration_is_what_the_limit_leaves():
    from swarm_common.setpoints import SetpointIntegrator

    flight = Flight()
    integ = SetpointIntegrator(flight)
    integ.anchor(np.array([0.0, 0.0, 1.0]), np.array([flight.v_max, 0.0, 0.0]))
    integ.command(np.array([2.0, 0.0, 0.0]))  # along the velocity, already at v_max
    ref = integ.step(0.05)
    assert np.linalg.norm(ref.vel) == pytest.approx(flight.v_max)
    np.testing.assert_allclose(ref.acc, np.zeros(3), atol=1e-12)  # no feed-forward the drone cannot follow


def test_at_an_altitude_bound_nothing_pushes_further():
    from swarm_common.setpoints import SetpointIntegrator

    flight = Flight()
    integ = SetpointIntegrator(flight)
    integ.anchor(np.array([0.0, 0.0, flight.z_max]), np.array([0.0, 0.0, 0.5]))
    integ.command(np.array([0.0, 0.0, 1.0]))
    ref = integ.step(0.05)
    assert ref.pos[2] == flight.z_max and ref.vel[2] == 0.0 and ref.acc[2] == 0.0


def test_a_new_acceleration_goes_on_from_the_reference_unless_the_drone_strayed():
    """The drone's position controller holds a steady offset from its reference (its mass
    parameter leaves out what it carries): re-anchoring at the drone every step would let it sink."""
    from swarm_common.setpoints import REANCHOR_DISTANCE, REANCHOR_SPEED, SetpointIntegrator

    integ = SetpointIntegrator(Flight())
    integ.anchor(np.array([0.0, 0.0, 1.0]), np.zeros(3))
    integ.command(np.array([0.0, 0.0, 0.5]))
    climbing = integ.step(0.1)
    sagged = climbing.pos - np.array([0.0, 0.0, 0.03])  # 3 cm under its reference, as a Mellinger hovers
    assert integ.follow(sagged, climbing.vel - np.array([0.0, 0.0, 0.1])) is False
    np.testing.assert_array_equal(integ.ref.pos, climbing.pos)  # the reference went on, not down to the drone
    np.testing.assert_array_equal(integ.ref.vel, climbing.vel)
    far = climbing.pos + np.array([REANCHOR_DISTANCE + 0.01, 0.0, 0.0])
    assert integ.follow(far, climbing.vel) is True
    np.testing.assert_array_equal(integ.ref.pos, far)
    fast = integ.ref.vel + np.array([0.0, REANCHOR_SPEED + 0.01, 0.0])
    assert integ.follow(integ.ref.pos, fast) is True
    np.testing.assert_array_equal(integ.ref.vel, fast)
    assert integ.follow(integ.ref.pos + 0.19 * np.array([1.0, 0.0, 0.0]), integ.ref.vel) is False  # within 0.2 m


def test_the_reanchor_thresholds_and_the_rest_speed_are_strict_bounds():
    """A drone exactly REANCHOR_DISTANCE (or REANCHOR_SPEED) off its reference is still followed;
    a reference exactly at 1 mm/s is not yet at rest (both are "beyond" / "below" bounds)."""
    from swarm_common.setpoints import REANCHOR_DISTANCE, REANCHOR_SPEED, SetpointIntegrator

    integ = SetpointIntegrator(Flight())
    integ.anchor(np.array([0.0, 0.0, 1.0]), np.zeros(3))
    assert integ.follow(np.array([REANCHOR_DISTANCE, 0.0, 1.0]), np.zeros(3)) is False
    assert integ.follow(np.array([0.0, 0.0, 1.0]), np.array([0.0, REANCHOR_SPEED, 0.0])) is False
    integ.anchor(np.array([0.0, 0.0, 1.0]), np.array([1e-3, 0.0, 0.0]))
    assert integ.brake(0.1) is False
    integ.anchor(np.array([0.0, 0.0, 1.0]), np.array([0.999e-3, 0.0, 0.0]))
    assert integ.brake(0.1) is True


def test_a_drone_that_lags_its_reference_is_not_pulled_back_to_where_it_is_each_step():
    """The drone stays put (mocap at the hover point) while the agent asks for +0.2 m/s^2: the
    reference runs ahead across the agent's steps, and starts again at the drone once 0.2 m away."""
    from swarm_common.setpoints import REANCHOR_DISTANCE

    pilot = Pilot()
    pilot.flying()
    before = len(pilot.calls("send_full_state"))
    pilot.run(2.0)
    xs = [pos[0] - pilot.pos[0] for _, (pos, _, _) in pilot.calls("send_full_state")[before:]]
    assert 0.5 * REANCHOR_DISTANCE < max(xs) <= REANCHOR_DISTANCE + 0.05  # anchored every step: under 1 mm
    assert min(xs[len(xs) // 2:]) < 0.05  # and re-anchored at the drone once it strayed


@pytest.mark.parametrize("offset", [0, 1, 2, 3, 4])
def test_a_drone_that_flies_its_reference_covers_what_the_agent_asked(offset):
    """Constant 0.2 m/s^2 for 3 s, the drone on its reference: the reference integrates every
    instant, whatever the phase of the agent's ticks against the streaming (no time dropped when
    a new acceleration takes over without re-anchoring)."""
    pilot = Pilot()
    pilot.airborne()
    pilot.run(offset * PERIOD)
    pilot.agent_rate = 10.0
    pilot.run_until("flying")
    start, first = pilot.t, len(pilot.calls("send_full_state"))
    while pilot.t < start + 3.0:
        pilot.run(PERIOD)
        _, (pos, vel, _) = pilot.calls("send_full_state")[-1]
        pilot.pos, pilot.vel = np.array(pos), np.array(vel)  # a drone that flies its reference exactly
    sent = pilot.calls("send_full_state")[first:]
    (t0, (p0, v0, _)), (t1, (p1, _, _)) = sent[0], sent[-1]
    span = t1 - t0
    expected = v0[0] * span + 0.5 * 0.2 * span ** 2  # from the first reference on
    assert p1[0] - p0[0] == pytest.approx(expected, rel=0.03)


def test_each_phase_change_tells_the_operator_why_in_words():
    """The radio bridge's log and the run record show these events; each phase, with its reason."""
    pilot = Pilot()
    pilot.flying()
    pilot.agent_rate = None  # the agent goes silent
    pilot.run(FLIGHT.agent_timeout + 1.0 + FLIGHT.hover_timeout + FLIGHT.land_duration + LANDING_GRACE + 0.5)
    assert pilot.events() == [
        "arming: estimator reset at the mocap position", "taking-off", "airborne", "hovering: waiting for the agent",
        "flying", "braking: agent silent or setpoints stale", "hovering", "landing: hovered without an agent",
        "landed: motors off after the grace time"]  # the mocap never saw it come down
    down = Pilot()
    down.flying()
    down.command("land")
    down.pos = np.array([0.0, 0.0, 0.02])
    down.run(FLIGHT.land_duration + LANDING_SETTLE + 0.1)
    assert down.events()[-2:] == ["landing: land command", "landed"]
    cases = {
        "lost": (lambda p: (p.airborne(), setattr(p, "link_lost", "link error: x"), p.run(0.1)), "lost: link error: x"),
        "mocap before take-off": (lambda p: (p.command("takeoff"), p.run(0.1), setattr(p, "mocap_on", False),
                                             setattr(p, "mocap", None), p.run(0.5)), "ready: mocap lost before take-off"),
        "error": (lambda p: (p.flying(), p.record(p.phases.after_error(p.t))), "landing: after an error"),
        "no mocap at hand-over": (lambda p: (p.command("takeoff"), p.run_until("airborne"), setattr(p, "mocap_on", False),
                                             setattr(p, "mocap", None), p.command("start")),
                                  "landing: no mocap at hand-over"),
        "stop": (lambda p: (p.flying(), p.command("stop")), "landing: stop command"),
    }
    for name, (act, last) in cases.items():
        pilot = Pilot()
        act(pilot)
        assert pilot.events()[-1] == last, name


def test_a_stalled_loop_never_jumps_the_reference_more_than_two_setpoint_periods():
    """The drone's thread stalls 1 s (a loaded machine): the next reference moves on by two
    setpoint periods of its velocity, not by the whole stall."""
    pilot = Pilot()
    pilot.flying()
    pilot.agent_rate = None
    held = pilot.setpoint.msg  # no new acceleration: the reference just streams on
    integrator = pilot.phases.integrator
    integrator.ref.vel, integrator.ref.acc = np.array([0.8, 0.0, 0.0]), np.zeros(3)
    before = integrator.ref.pos.copy()
    pilot.phases.ref_time = pilot.t
    pilot.t = round(pilot.t + 1.0, 9)  # the next tick comes 1 s late, the setpoint still fresh
    pilot.setpoint = Received(held, pilot.t)
    pilot.record(pilot.phases.update(pilot.inputs()))
    _, (after, _, _) = pilot.calls("send_full_state")[-1]
    assert after[0] - before[0] == pytest.approx(0.8 * 2.0 / FLIGHT.setpoint_rate, abs=1e-9)


def test_a_takeoff_waiting_for_mocap_ends_with_an_error_a_lost_link_or_an_emergency_stop():
    for end, expected in (("error", "takeoff cancelled: after an error"), ("lost", "takeoff cancelled: lost"),
                          ("stopped", "takeoff cancelled: stopped")):
        pilot = Pilot()
        pilot.mocap_on = False
        pilot.command("takeoff")
        pilot.run(0.5)
        if end == "error":
            pilot.record(pilot.phases.after_error(pilot.t))
        elif end == "lost":
            pilot.link_lost = "link error: x"
            pilot.run(0.1)
        else:
            pilot.record(pilot.phases.emergency_sent(pilot.t))
        pilot.mocap_on = True
        pilot.run(3.0)
        assert expected in pilot.events(), end
        assert pilot.calls("reset_estimator") == [] and pilot.calls("takeoff") == [], end


def test_start_during_the_wait_for_mocap_hands_over_once_airborne():
    pilot = Pilot()
    pilot.mocap_on = False
    pilot.command("takeoff")
    pilot.command("start")  # swarm fly's start may come before the bridge hears the mocap
    pilot.run(0.3)
    pilot.mocap_on = True
    pilot.agent_rate = 10.0
    pilot.run_until("flying")
    assert "airborne" in pilot.events()


# --- each rule at its exact bound, and the words of each decision ------------------------------

EXACT = Flight(geofence=(-1.0, 6.0, -2.0, 2.0), estimator_settle=1.0, takeoff_duration=2.5, land_duration=1.7,
               hover_timeout=3.0, pad_speed=0.4)  # durations whose sums and differences come out exact on the loop's ticks


def test_every_timer_fires_on_the_tick_its_time_is_up_not_one_later():
    """Take-off after exactly ``estimator_settle``, airborne after exactly ``takeoff_duration``,
    setpoints from the first tick of the hand-over, landing after exactly ``hover_timeout``, the
    motors off exactly ``land_duration + LANDING_SETTLE`` after a touch-down at exactly 0.1 m."""
    pilot = Pilot(EXACT)
    pilot.command("takeoff")
    pilot.command("start")
    assert pilot.run_until("taking-off") == 1.0
    pilot.pos = np.array([0.0, 0.0, 1.0])
    assert pilot.run_until("hovering") == 3.5
    assert pilot.calls("send_full_state")[0][0] == 3.5
    assert pilot.run_until("landing") == 6.5
    assert pilot.events()[-1] == "landing: hovered without an agent"
    pilot.pos = np.array([0.0, 0.0, EXACT.land_height + 0.1])
    assert pilot.run_until("landed") == 8.5
    assert pilot.events()[-1] == "landed"


def test_the_grace_time_and_a_pad_flight_end_exactly_on_time():
    flight = Flight(geofence=(-1.0, 6.0, -2.0, 2.0), estimator_settle=1.0, takeoff_duration=2.5, land_duration=2.0,
                    pad_speed=0.4)
    pilot = Pilot(flight)
    pilot.command("takeoff")
    pilot.command("start")
    pilot.pos = np.array([0.0, 0.0, 1.0])
    pilot.run_until("hovering")
    pilot.run(0.5)
    assert pilot.t == 4.0
    actions = pilot.command("land", [0.8, 0.0])  # 0.8 m at 0.4 m/s: 2 s
    assert [a.name for a in actions] == ["hand_back", "go_to", "event"] and actions[1].args[1] == 2.0
    assert pilot.events()[-1] == "to-pad: land command"
    assert pilot.run_until("landing") == 6.0
    assert pilot.run_until("landed") == 10.0  # never seen down: motors off after exactly 2.0 + LANDING_GRACE
    assert pilot.events()[-1] == "landed: motors off after the grace time"


def test_a_pad_ten_centimetres_away_still_takes_a_second():
    pilot = Pilot()
    pilot.flying()
    actions = pilot.command("land", [float(pilot.pos[0]) + 0.1, float(pilot.pos[1])])
    assert actions[1].name == "go_to" and actions[1].args[1] == 1.0


def test_mocap_and_setpoints_are_fresh_up_to_their_timeouts_inclusive():
    phases = DronePhases("cf1", EXACT)
    st = State(drone="cf1", pos=np.zeros(3), vel=np.zeros(3))
    sp = Setpoint(drone="cf1", acc=np.zeros(3))
    assert phases.mocap(Inputs(0.3, mocap=Received(st, 0.0))) is st  # mocap_timeout 0.3
    assert phases.mocap(Inputs(0.3 + 1e-9, mocap=Received(st, 0.0))) is None
    assert phases.agent_setpoint(Inputs(0.5, setpoint=Received(sp, 0.0))) is sp  # agent_timeout 0.5
    assert phases.agent_setpoint(Inputs(0.5 + 1e-9, setpoint=Received(sp, 0.0))) is None
    assert phases.agent_setpoint(Inputs(0.1, setpoint=Received(sp, 0.0), agent_alive=False)) is None


def test_a_takeoff_asked_late_in_the_run_waits_exactly_its_two_seconds_from_then():
    from radio_bridge.phases import TAKEOFF_MOCAP_WAIT

    pilot = Pilot()
    pilot.mocap_on = False
    pilot.run(3.0)
    pilot.command("takeoff")
    pilot.command("start")
    pilot.run(TAKEOFF_MOCAP_WAIT - PERIOD)
    assert not any(e.startswith("takeoff refused") for e in pilot.events())
    pilot.run(PERIOD)
    assert pilot.t == 5.0 and pilot.events()[-1] == "takeoff refused: no mocap position for 2 s"
    pilot.mocap_on = True
    pilot.assert_a_new_takeoff_waits_airborne_for_its_own_start()


def test_a_start_while_arming_or_taking_off_hands_over_once_airborne():
    for phase in ("arming", "taking-off"):
        pilot = Pilot()
        pilot.command("takeoff")
        pilot.run_until(phase)
        pilot.command("start")
        pilot.pos = np.array([0.0, 0.0, 1.0])
        pilot.run_until("hovering")
        assert "airborne" in pilot.events(), phase


def test_a_cancelled_takeoffs_start_does_not_carry_over():
    pilot = Pilot()
    pilot.mocap_on = False
    pilot.command("takeoff")
    pilot.command("start")
    pilot.command("land")
    pilot.mocap_on = True
    pilot.assert_a_new_takeoff_waits_airborne_for_its_own_start()


def test_land_words_while_arming_and_on_a_refused_pad_and_a_stop_on_the_way_to_a_pad():
    pilot = Pilot()
    pilot.command("takeoff")
    pilot.command("land")
    assert pilot.events()[-1] == "ready: land command"
    pilot = Pilot()
    pilot.flying()
    pilot.command("land", [9.0, 0.0])
    assert pilot.events()[-2:] == ["pad [9.0, 0.0] refused: outside the geofence", "landing: land command; in place"]
    pilot = Pilot()
    pilot.flying()
    pilot.command("land", [1.0, 1.0])
    assert pilot.phases.phase == "to-pad"
    assert pilot.command("stop") == [] and pilot.phases.phase == "to-pad"  # it keeps going; lands over the pad


def test_a_non_finite_pad_is_refused_in_words():
    pilot = Pilot()
    pilot.flying()
    pilot.command("land", [float("inf"), 0.0])
    assert pilot.events()[-2] == "pad [inf, 0.0] refused: not a finite [x, y]"


@pytest.mark.parametrize("start, pad, cylinder, refused", [
    ((2.0, 1.0), (3.0, 1.0), (1.0, 1.1, 0.2), False),  # behind the start, on the line drawn backwards
    ((2.0, 1.0), (3.0, 1.0), (4.0, 1.1, 0.2), False),  # past the pad, on the line drawn onwards
    ((2.0, 1.0), (3.0, 1.0), (2.5, 1.1, 0.2), True),  # on the way
    ((2.0, 0.0), (2.0, 2.0), (2.0, 1.0, 0.2), True),  # on the way, flying along y
    ((0.0, 0.0), (2.0, 0.0), (1.0, 0.5, 0.25), False),  # exactly r + clearance from the way: still clear
    ((1.0, 1.0), (1.0, 1.0), (1.0, 1.3, 0.2), True),  # a pad where it is, next to a tree
])
def test_a_pad_is_refused_only_for_a_cylinder_on_the_way_itself(start, pad, cylinder, refused):
    phases = DronePhases("cf1", FLIGHT, obstacles=np.array([cylinder]), clearance=0.25)
    assert (phases.pad_refusal(list(pad), np.array([*start, 1.0])) is not None) is refused


def test_without_obstacles_or_clearance_no_pad_inside_the_geofence_is_refused():
    assert DronePhases("cf1", FLIGHT, clearance=0.5).pad_refusal([2.0, 0.0], np.array([-0.5, 0.0, 1.0])) is None
    trees = np.array([[1.0, 0.3, 0.25]])  # the way passes 5 cm from its surface
    assert DronePhases("cf1", FLIGHT, obstacles=trees).pad_refusal([2.0, 0.0], np.array([0.0, 0.0, 1.0])) is None


def test_a_drone_not_yet_connected_decides_nothing():
    phases = DronePhases("cf1", FLIGHT)
    st = State(drone="cf1", pos=np.zeros(3), vel=np.zeros(3))
    assert phases.update(Inputs(0.1, mocap=Received(st, 0.1))) == [] and phases.phase == "connecting"
    assert not phases.can_emergency_stop()


def test_a_failed_connection_an_emergency_stop_and_an_error_say_why_and_when():
    phases = DronePhases("cf1", FLIGHT)
    assert phases.connect_failed("udp://x: refused", 4.0) == [Action("event", ("lost: udp://x: refused",))]
    assert (phases.phase, phases.since) == ("lost", 4.0) and not phases.can_emergency_stop()
    phases = DronePhases("cf1", FLIGHT)
    assert phases.connected(1.0) == [Action("event", ("ready",))] and phases.since == 1.0
    assert phases.can_emergency_stop()
    assert phases.emergency_sent(2.0) == [Action("event", ("stopped: emergency stop",))] and phases.since == 2.0
    pilot = Pilot()
    pilot.flying()
    actions = pilot.record(pilot.phases.after_error(pilot.t))
    assert [a.name for a in actions] == ["hand_back", "land", "event"]
    assert actions[-1].args == ("landing: after an error",)


def test_the_first_setpoint_is_flown_whatever_its_tick():
    pilot = Pilot()
    pilot.airborne()
    pilot.setpoint = Received(Setpoint(drone="cf1", tick=1, t=pilot.t, acc=np.array([0.0, 0.4, 0.0])), pilot.t)
    pilot.run(0.1)
    assert pilot.phases.phase == "flying" and np.allclose(pilot.calls("send_full_state")[-1][1][2], [0.0, 0.4, 0.0])
