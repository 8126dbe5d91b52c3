"""One drone's flight phases and watchdogs, as a plain object: inputs in, decisions out.

``DronePhases`` holds no link, thread or bus. Each call is fed what the drone's thread knows at
that moment (``Inputs``: time, the newest mocap state and agent setpoint with their arrival
times, whether the agent is alive, whether the link is lost) and returns the ``Action``s it
decided, in order: link calls (``CrazyflieLink`` method names) and events for the bus. Given an
``act`` callback (the radio bridge, ``radio_bridge/bridge.py``, passes one) it also carries out
each decision the moment it is made, so a link call that raises stops the decisions after it,
as a failed ``reset_estimator`` must stop the take-off; given a ``clock``, a phase's timer starts
once the calls that began it have returned. Tests feed it inputs directly.

Phases::

    connecting -> ready -> arming -> taking-off -> airborne -> flying <-> braking -> hovering
                                                    -> [to-pad ->] landing -> landed
    (any) --emergency--> stopped          link lost --> lost

Watchdogs: no fresh setpoint (or the agent's liveliness token gone) -> brake, then hover;
hovering longer than ``hover_timeout`` -> land; no mocap for ``mocap_timeout`` -> land; out of
the ``geofence`` -> land.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from swarm_common.setpoints import SetpointIntegrator
from swarm_common.fleet import Flight
from swarm_common.wire import Command, Setpoint, State

PHASES = ("connecting", "ready", "arming", "taking-off", "airborne", "flying", "braking", "hovering", "to-pad",
          "landing", "landed", "stopped", "lost")
AIRBORNE = ("taking-off", "airborne", "flying", "braking", "hovering", "to-pad")
DRIVEN = ("flying", "braking", "hovering")  # the bridge streams low-level setpoints
FINAL = ("ready", "landed", "stopped", "lost")  # nothing left to do for this drone
LANDED_HEIGHT = 0.1  # m above the landing height: on the ground, motors may stop
LANDING_SETTLE = 0.3  # s after the landing duration before the motors stop (the trajectory has ended)
LANDING_GRACE = 2.0  # s after the landing duration: motors stop whatever the mocap says
TAKEOFF_MOCAP_WAIT = 2.0  # s a take-off asked before this bridge has the drone's mocap waits for it, then is refused


@dataclass
class Received:
    """A bus message with the wall-clock time it arrived here."""

    msg: State | Setpoint
    at: float


@dataclass(frozen=True)
class Inputs:
    """What the drone's thread knows at ``now``: the latest messages as received, liveness, link."""

    now: float
    mocap: Received | None = None  # newest State of this drone from the mocap bridge
    setpoint: Received | None = None  # newest Setpoint from its agent
    agent_alive: bool = True  # the agent's liveliness token is present
    link_lost: str | None = None  # why the link was lost, None while it lives


@dataclass(frozen=True)
class Action:
    """One decision: ``event`` (args: the text) or a ``CrazyflieLink`` method with its arguments."""

    name: str
    args: tuple[Any, ...] = field(default=())


class DronePhases:
    """One drone's phase, watchdogs and setpoint reference. Not thread-safe: its owner serialises calls."""

    def __init__(self, drone: str, flight: Flight, now: float = 0.0,
                 act: Callable[[Action], None] | None = None, clock: Callable[[], float] | None = None,
                 obstacles: np.ndarray | None = None, clearance: float = 0.0) -> None:
        """``obstacles`` (x, y, r) and ``clearance`` (m from a cylinder's surface): what a flight
        to a landing pad must keep clear of."""
        self.id = drone
        self.obstacles = np.zeros((0, 3)) if obstacles is None else np.asarray(obstacles, dtype=float).reshape(-1, 3)
        self.clearance = clearance
        self.act = act
        self.clock = clock
        self.flight = flight
        self.phase = "connecting"
        self.since = now
        self.integrator = SetpointIntegrator(flight)
        self.ref_time = 0.0  # the time the integrator's reference stands at
        self.next_setpoint = 0.0
        self.applied_tick = -1
        self.last_position: State | None = None  # the last mocap state sent as extpos
        self.positions_since: float | None = None  # extpos streaming without a gap since then
        self.start_when_airborne = False
        self.takeoff_asked: float | None = None  # a take-off waiting for the first mocap position, since
        self.pad_time = 0.0
        self._out: list[Action] = []

    # --- decisions --------------------------------------------------------------------
    def _do(self, name: str, *args: Any) -> None:
        action = Action(name, args)
        self._out.append(action)
        if self.act is not None:
            self.act(action)

    def _begin(self) -> None:
        self._out = []

    def _decisions(self) -> list[Action]:
        out, self._out = self._out, []
        return out

    def _cancel_takeoff(self, why: str) -> None:
        if self.takeoff_asked is not None:
            self.takeoff_asked, self.start_when_airborne = None, False
            self._do("event", f"takeoff cancelled: {why}")

    def enter(self, phase: str, now: float, why: str = "") -> None:
        """Change phase; the event says ``phase`` or ``phase: why`` (other radio events never start with a phase).

        With a ``clock``, the phase starts when it is entered, after the link calls that began it
        returned (a blocked ``land`` must not eat into the landing's time); without one, at ``now``.
        """
        if phase in ("lost", "stopped"):
            self._cancel_takeoff(phase)
        if phase != self.phase:
            self.phase, self.since = phase, self.clock() if self.clock is not None else now
            self._do("event", phase if not why else f"{phase}: {why}")

    # --- the inputs, judged -----------------------------------------------------------
    def mocap(self, inputs: Inputs) -> State | None:
        """The mocap state if it is younger than ``mocap_timeout``."""
        got = inputs.mocap
        return got.msg if got is not None and inputs.now - got.at <= self.flight.mocap_timeout else None

    def agent_setpoint(self, inputs: Inputs) -> Setpoint | None:
        """The agent's setpoint if it is younger than ``agent_timeout`` and the agent is alive."""
        got = inputs.setpoint
        fresh = got is not None and inputs.now - got.at <= self.flight.agent_timeout
        return got.msg if fresh and inputs.agent_alive else None

    # --- life cycle of the link -------------------------------------------------------
    def connected(self, now: float) -> list[Action]:
        self._begin()
        self.enter("ready", now)
        return self._decisions()

    def connect_failed(self, why: str, now: float) -> list[Action]:
        self._begin()
        self.enter("lost", now, why)
        return self._decisions()

    # --- commands -----------------------------------------------------------------------
    def command(self, cmd: Command, inputs: Inputs) -> list[Action]:
        """takeoff, start, land (optionally to a pad), stop (the end of a flight: land)."""
        self._begin()
        if cmd.command == "takeoff":
            self._takeoff(inputs)
        elif cmd.command == "start":
            self._start(inputs)
        else:
            self._cancel_takeoff(f"{cmd.command} command")
            self._land(f"{cmd.command} command", cmd.pos or None, inputs)
        return self._decisions()

    def after_error(self, now: float) -> list[Action]:
        """An action failed or raised: land in place if airborne (and no take-off waits on)."""
        self._begin()
        self._cancel_takeoff("after an error")
        self._touch_down(now, "after an error")
        return self._decisions()

    def can_emergency_stop(self) -> bool:
        """Whether there is a link to send an emergency stop on."""
        return self.phase not in ("lost", "connecting")

    def emergency_sent(self, now: float) -> list[Action]:
        """The emergency stop went out (from its own thread): the drone is stopped."""
        self._begin()
        self.enter("stopped", now, "emergency stop")
        return self._decisions()

    def _takeoff(self, inputs: Inputs) -> None:
        """Reset the estimator at the mocap position; take off once it has had positions a while."""
        if self.phase != "ready":
            return
        state = self.mocap(inputs)
        if state is None:  # the mocap bridge may see the drone a moment before this bridge does
            if self.takeoff_asked is None:
                self.takeoff_asked = inputs.now
                self._do("event", f"takeoff waits for a mocap position (up to {TAKEOFF_MOCAP_WAIT:g} s)")
            elif inputs.now - self.takeoff_asked >= TAKEOFF_MOCAP_WAIT:
                self.takeoff_asked, self.start_when_airborne = None, False
                self._do("event", f"takeoff refused: no mocap position for {TAKEOFF_MOCAP_WAIT:g} s")
            return
        self.takeoff_asked = None
        self._do("reset_estimator", state.pos)
        self.positions_since = inputs.now
        self.enter("arming", inputs.now, "estimator reset at the mocap position")

    def _start(self, inputs: Inputs) -> None:
        if self.phase in ("arming", "taking-off") or self.takeoff_asked is not None:
            self.start_when_airborne = True
        elif self.phase == "airborne":
            self._hand_over(inputs)

    def _land(self, why: str, pad: list[float] | None, inputs: Inputs) -> None:
        """Land where it is, or (``pad`` [x, y]) fly there at its altitude first (high-level go_to).

        A drone already on its way to a pad keeps going; ``_touch_down`` lands it in place.
        """
        if self.phase == "arming":
            self.enter("ready", inputs.now, why)
            return
        if self.phase not in AIRBORNE or self.phase == "to-pad":
            return
        state = self.mocap(inputs)
        refusal = self.pad_refusal(pad, state.pos) if pad and state is not None else None
        if refusal:
            self._do("event", f"pad {list(pad)} refused: {refusal}")
            self._touch_down(inputs.now, f"{why}; in place")
        elif pad and state is not None:
            self._do("hand_back")
            target = np.array([pad[0], pad[1], state.pos[2]])
            self.pad_time = max(1.0, float(np.linalg.norm(target - state.pos)) / self.flight.pad_speed)
            self._do("go_to", target, self.pad_time)
            self.enter("to-pad", inputs.now, why)
        else:
            self._touch_down(inputs.now, why)

    def pad_refusal(self, pad: list[float], pos: np.ndarray) -> str | None:
        """Why the drone must not fly from ``pos`` to ``pad`` [x, y] at its altitude (outside the
        geofence, or a cylinder in the way), or None. A command's pad is checked, never believed."""
        target = np.asarray(pad[:2], dtype=float)
        if len(pad) != 2 or not np.isfinite(target).all():
            return "not a finite [x, y]"
        if self.flight.outside_geofence(target):
            return "outside the geofence"
        start = np.asarray(pos[:2], dtype=float)
        path = target - start
        length2 = float(path @ path)
        for x, y, r in self.obstacles:
            centre = np.array([x, y])
            along = 0.0 if length2 == 0 else float(np.clip((centre - start) @ path / length2, 0.0, 1.0))
            if np.linalg.norm(start + along * path - centre) < r + self.clearance:
                return f"the way there passes the cylinder at ({x:.2f}, {y:.2f}) closer than {self.clearance:.2f} m"
        return None

    def _touch_down(self, now: float, why: str) -> None:
        """Land in place now (high-level commander)."""
        if self.phase in AIRBORNE:
            self._do("hand_back")
            self._do("land", self.flight.land_height, self.flight.land_duration)
            self.enter("landing", now, why)

    def _hand_over(self, inputs: Inputs) -> None:
        state = self.mocap(inputs)
        if state is None:
            self._touch_down(inputs.now, "no mocap at hand-over")
            return
        self.integrator.anchor(state.pos, state.vel)
        self.integrator.hold()
        self.ref_time = self.next_setpoint = inputs.now
        self.enter("hovering", inputs.now, "waiting for the agent")

    # --- one update at the extpos rate ----------------------------------------------------
    def update(self, inputs: Inputs) -> list[Action]:
        """Watchdogs, phase timing, extpos and setpoint streaming for one tick of the drone's loop."""
        self._begin()
        now = inputs.now
        if self.phase in ("connecting", "lost", "stopped"):
            return self._decisions()
        if inputs.link_lost is not None:
            self.enter("lost", now, inputs.link_lost)
            return self._decisions()
        state = self.mocap(inputs)
        if state is not None:
            if state is not self.last_position:  # a new mocap sample: to the on-board estimator
                self._do("send_position", state.pos)
                self.last_position = state
            if self.phase in AIRBORNE and self.flight.outside_geofence(state.pos):
                self._touch_down(now, "left the geofence")
        else:
            self.positions_since = None
            if self.phase in AIRBORNE:
                self._touch_down(now, "mocap lost")
            elif self.phase == "arming":
                self.enter("ready", now, "mocap lost before take-off")
        if self.takeoff_asked is not None:
            self._takeoff(inputs)
        if self.phase == "arming" and self.positions_since is not None \
                and now - self.positions_since >= self.flight.estimator_settle:
            self._do("takeoff", self.flight.takeoff_height, self.flight.takeoff_duration)
            self.enter("taking-off", now)
        elif self.phase == "taking-off" and now - self.since >= self.flight.takeoff_duration:
            self.enter("airborne", now)
            if self.start_when_airborne:
                self._hand_over(inputs)
        elif self.phase == "to-pad" and now - self.since >= self.pad_time:
            self._touch_down(now, "over the pad")
        elif self.phase == "landing" and now - self.since >= self.flight.land_duration + LANDING_SETTLE:
            down = state is not None and state.pos[2] <= self.flight.land_height + LANDED_HEIGHT
            if down or now - self.since >= self.flight.land_duration + LANDING_GRACE:
                self._do("motors_off")
                self.enter("landed", now, "" if down else "motors off after the grace time")
        if self.phase in DRIVEN:
            self._drive(inputs, state)
        return self._decisions()

    def _drive(self, inputs: Inputs, state: State | None) -> None:
        now = inputs.now
        setpoint = self.agent_setpoint(inputs)
        if setpoint is not None and state is not None:
            self.enter("flying", now)  # (from braking or hovering; no change when flying)
            if setpoint.tick != self.applied_tick:  # a new acceleration: from the reference, unless the drone strayed
                self.applied_tick = setpoint.tick
                if not self.integrator.follow(state.pos, state.vel):  # the reference flies on to now first
                    self.integrator.step(min(now - self.ref_time, 2.0 / self.flight.setpoint_rate))
                self.integrator.command(setpoint.acc)
                self.ref_time = now
        elif self.phase == "flying":
            self.enter("braking", now, "agent silent or setpoints stale")
        step = min(now - self.ref_time, 2.0 / self.flight.setpoint_rate)  # a stall never jumps the reference
        if self.phase == "braking" and self.integrator.brake(max(step, 1e-3)):
            self.enter("hovering", now)
        if self.phase == "hovering":
            self.integrator.hold()
            if now - self.since >= self.flight.hover_timeout:
                self._land("hovered without an agent", None, inputs)
                return
        if now >= self.next_setpoint:
            ref = self.integrator.step(step)
            self.ref_time = now
            self._do("send_full_state", ref.pos, ref.vel, ref.acc)
            self.next_setpoint = max(self.next_setpoint + 1.0 / self.flight.setpoint_rate, now)
