"""The emulated firmware's commander: setpoint priorities, watchdogs, high-level commander, emergency stop.

One ``DroneModel`` per drone decides what the drone tracks (``ControlTarget``) from the packets
cflib sent, as the firmware's commander would; ``flight_model.py`` flies it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np

from simulator.emulator import crtp
from simulator.emulator.crtp import Decoded
from simulator.emulator.config import DroneSpec
from simulator.emulator.flight_model import G, tracking_acceleration

WDT_LEVEL = 0.5  # s without a low-level setpoint: level out (firmware COMMANDER_WDT_TIMEOUT_STABILIZE)
WDT_SHUTDOWN = 2.0  # s: motors off (COMMANDER_WDT_TIMEOUT_SHUTDOWN)
NOTIFY_GRACE = 0.1  # s added after notify_setpoint_stop so the HL command that follows is not raced
ESTOP_WATCHDOG_TIMEOUT = 1.0  # s between emergency-stop-watchdog keepalives
AIRBORNE = 0.01  # m above ground
HARD_TOUCHDOWN = 2.0  # m/s down at the ground (a free fall from 0.2 m): a crash, not a landing
HOVER_THRUST = 38000.0  # RPYT thrust that holds height


@dataclass
class ControlTarget:
    """What the emulated controller tracks. ``xy``/``z``: pos, vel, acc (direct) or level (none)."""

    xy: str = "pos"
    z: str = "pos"
    pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    vel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    acc: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw: float | None = None  # rad; None: integrate yawrate
    yawrate: float = 0.0  # rad/s
    motors: bool = True

    def levelled(self) -> "ControlTarget":
        """The firmware's watchdog level-out: no horizontal control, z kept as it was."""
        return replace(self, xy="level", yaw=None, yawrate=0.0)


def _smooth(tau: float) -> tuple[float, float, float]:
    """7th-order rest-to-rest profile (zero velocity, acceleration and jerk at both ends)."""
    tau = min(1.0, max(0.0, tau))
    s = tau ** 4 * (35 - 84 * tau + 70 * tau ** 2 - 20 * tau ** 3)
    ds = 140 * tau ** 3 * (1 - tau) ** 3
    dds = 420 * tau ** 2 * (1 - tau) ** 2 * (1 - 2 * tau)
    return s, ds, dds


@dataclass
class HighLevelSegment:
    """A high-level commander segment from ``start`` to ``goal`` over ``duration`` s."""

    kind: str  # takeoff, land, go_to
    start: np.ndarray
    goal: np.ndarray
    yaw0: float
    yaw1: float
    t0: float
    duration: float
    linear: bool = False

    def evaluate(self, t: float) -> tuple[ControlTarget, bool]:
        duration = max(self.duration, 1e-3)
        tau = (t - self.t0) / duration
        if self.linear:
            s, ds, dds = min(1.0, max(0.0, tau)), (1.0 if 0.0 <= tau < 1.0 else 0.0), 0.0
        else:
            s, ds, dds = _smooth(tau)
        delta = self.goal - self.start
        ref = ControlTarget(pos=self.start + s * delta, vel=delta * ds / duration, acc=delta * dds / duration ** 2,
                        yaw=self.yaw0 + s * (self.yaw1 - self.yaw0))
        return ref, tau >= 1.0


class DroneModel:
    """One drone: a point mass under the emulated firmware's commander.

    Sources, as in the firmware: a low-level setpoint (generic commander / RPYT) takes priority
    and disables the high-level planner; ``notify_setpoint_stop`` relaxes the priority so the
    high-level commander can take over; without low-level setpoints for 0.5 s the drone levels
    out (no horizontal control, z kept), after 2 s the motors stop (crashed if airborne). After
    ``notify_setpoint_stop`` the last setpoint is aged the same way (mode ``released``: levelled,
    cut after remain_valid_milliseconds + 0.1 s unless a high-level command takes over). The
    high-level commander flies smooth segments (takeoff, go_to, land; land ends motors off).
    Emergency stop: motors off at once, latched until the emulator restarts.
    """

    def __init__(self, spec: DroneSpec, emit: Callable[..., None]) -> None:
        self.spec = spec
        self.emit = emit  # emit(what, **details): a phase change
        self.pos = np.array([spec.start[0], spec.start[1], 0.0])
        self.vel = np.zeros(3)
        self.acc = np.zeros(3)
        self.yaw = 0.0
        self.tilt = 0.0  # rad from level: flown by a plant with an attitude (crazyflow), 0 for the point mass
        self.mode = "off"
        self.motors = False
        self.ll_ref: ControlTarget | None = None
        self.ll_stamp: float | None = None
        self.ll_released = False  # notify_setpoint_stop aged the last setpoint (a hand-over, not a fault)
        self.crtp_priority = False
        self.hl_state = "idle"  # idle, flying, landing, disabled
        self.trajectory: HighLevelSegment | None = None
        self.hl_hold: ControlTarget | None = None
        self.hl_finished = False
        self.hl_enabled = True
        self.group_mask = 0
        self.stabilizer_stop = False
        self.armed = True
        self.locked = False
        self.crashed = False
        self.estop_watchdog: float | None = None
        self.took_off_at: float | None = None
        self.extpos = np.zeros(3)  # last external position received (the firmware's locSrv.x/y/z)
        self.flight_time = 0.0

    @property
    def airborne(self) -> bool:
        return bool(self.pos[2] > AIRBORNE)

    # --- commands ------------------------------------------------------------------------
    def command(self, cmd: Decoded, t: float) -> str | None:
        """Apply a decoded command at time t; returns why it was ignored, or None."""
        kind, v = cmd.kind, cmd.values
        if kind in ("extpos", "extpose"):
            self.extpos = np.array([v["x"], v["y"], v["z"]])
            return None
        if kind == "emergency_stop":
            self._emergency(t, f"emergency stop ({v.get('via')})")
            return None
        if kind == "emergency_stop_watchdog":
            if self.estop_watchdog is None:
                self.emit("emergency-watchdog-armed")
            self.estop_watchdog = t
            return None
        if kind == "arm":
            if self.locked:
                return "locked by emergency stop"
            self.armed = v["do_arm"]
            self.emit("armed" if self.armed else "disarmed")
            self.update(t)
            return None
        if kind == "crash_recovery":
            if not self.crashed:
                return "not crashed"
            if self.airborne:
                return "still falling"
            self.crashed = False
            self.ll_ref, self.ll_stamp, self.crtp_priority = None, None, False
            self._hl_reset("idle")
            self.emit("recovered")
            self.update(t)
            return None
        if kind == "notify_setpoint_stop":
            if self.ll_stamp is not None:
                remain = v["remain_valid_milliseconds"] / 1000.0
                self.ll_stamp = min(self.ll_stamp, t - max(0.0, WDT_SHUTDOWN - remain) + NOTIFY_GRACE)
                self.ll_released = True
            self.crtp_priority = False
            self.update(t)
            return None
        if kind.startswith("hl_"):
            return self._high_level(cmd, t)
        reference = self._low_level_reference(cmd)
        if reference is None:
            return "not emulated"
        self.ll_ref, self.ll_stamp, self.crtp_priority, self.ll_released = reference, t, True, False
        if self.hl_state in ("flying", "landing"):
            self._hl_reset("disabled")
        self.update(t)
        return None

    def _low_level_reference(self, cmd: Decoded) -> ControlTarget | None:
        kind, v = cmd.kind, cmd.values
        if kind == "stop_setpoint":
            return ControlTarget(motors=False)
        if kind == "full_state":
            q = v["orientation"]
            return ControlTarget(pos=np.array(v["pos"]), vel=np.array(v["vel"]), acc=np.array(v["acc"]),
                             yaw=crtp.quaternion_yaw(q))
        if kind == "position":
            return ControlTarget(pos=np.array([v["x"], v["y"], v["z"]]), yaw=math.radians(v["yaw"]))
        if kind in ("velocity_world", "velocity_world_legacy"):
            return ControlTarget(xy="vel", z="vel", vel=np.array([v["vx"], v["vy"], v["vz"]]),
                             yawrate=math.radians(v["yawrate"]))
        if kind in ("hover", "hover_legacy"):
            c, s = math.cos(self.yaw), math.sin(self.yaw)
            vel = np.array([c * v["vx"] - s * v["vy"], s * v["vx"] + c * v["vy"], 0.0])
            return ControlTarget(xy="vel", z="pos", vel=vel, pos=np.array([0.0, 0.0, v["zdistance"]]),
                             yawrate=math.radians(v["yawrate"]))
        if kind in ("zdistance", "zdistance_legacy"):
            return ControlTarget(xy="acc", z="pos", acc=self._tilt_acc(v["roll"], v["pitch"]),
                             pos=np.array([0.0, 0.0, v["zdistance"]]), yawrate=math.radians(v["yawrate"]))
        if kind in ("rpyt", "manual"):  # attitude is not simulated: tilt maps straight to acceleration
            if kind == "rpyt":
                thrust, tilt = v["thrust"], (v["roll"], v["pitch"])
            else:
                thrust = 0.0 if v["thrust_percentage"] <= 0 else 10001 + 0.01 * v["thrust_percentage"] * (60000 - 10001)
                tilt = (0.0, 0.0) if v["rate"] else (v["roll"], v["pitch"])
            if thrust <= 0:
                return ControlTarget(motors=False)
            acc = self._tilt_acc(*tilt)
            acc[2] = G * (thrust / HOVER_THRUST - 1.0)
            return ControlTarget(xy="acc", z="acc", acc=acc, yawrate=math.radians(v["yawrate"]))
        return None

    def _tilt_acc(self, roll_deg: float, pitch_deg: float) -> np.ndarray:
        """Horizontal acceleration of a level-thrust quad tilted by roll/pitch (cflib's sign conventions)."""
        roll, pitch = (math.radians(min(60.0, max(-60.0, a))) for a in (roll_deg, pitch_deg))
        body = np.array([G * math.tan(pitch), -G * math.tan(roll)])
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([c * body[0] - s * body[1], s * body[0] + c * body[1], 0.0])

    def _high_level(self, cmd: Decoded, t: float) -> str | None:
        kind, v = cmd.kind, cmd.values
        if v.get("unsupported"):
            return "not emulated"
        if kind == "hl_set_group_mask":
            self.group_mask = v["group_mask"]
            return None
        mask = v["group_mask"]
        if mask != 0 and not mask & self.group_mask:
            return f"not in group mask {mask}"
        if kind == "hl_stop":
            self._hl_reset("idle")
            self.emit("hl-stop")
            self.update(t)
            return None
        if not self.hl_enabled:
            return "commander.enHighLevel is 0"
        if self.locked or self.crashed:
            return "locked by emergency stop" if self.locked else "crashed; send a crash recovery request"
        start, yaw0 = self._hl_start(t)
        if kind == "hl_takeoff":
            if self.hl_state not in ("idle", "disabled"):
                return f"high-level commander is {self.hl_state}"
            goal = np.array([start[0], start[1], v["height"]])
            yaw1 = yaw0 if v["use_current_yaw"] else v["yaw"]
            self._hl_begin(HighLevelSegment("takeoff", start, goal, yaw0, yaw1, t, v["duration"]), "flying")
            if self.took_off_at is None:
                self.took_off_at = t
            self.emit("takeoff", height=v["height"], duration=v["duration"])
        elif kind == "hl_land":
            if self.hl_state == "idle":
                return "high-level commander is idle (not flying)"
            goal = np.array([start[0], start[1], v["height"]])
            yaw1 = yaw0 if v["use_current_yaw"] else v["yaw"]
            self._hl_begin(HighLevelSegment("land", start, goal, yaw0, yaw1, t, v["duration"]), "landing")
            self.emit("landing", height=v["height"], duration=v["duration"])
        else:  # hl_go_to
            goal = np.array([v["x"], v["y"], v["z"]]) + (start if v["relative"] else 0.0)
            yaw1 = yaw0 + v["yaw"] if v["relative"] else v["yaw"]
            self._hl_begin(HighLevelSegment("go_to", start, goal, yaw0, yaw1, t, v["duration"], v["linear"]), "flying")
            if self.took_off_at is None:
                self.took_off_at = t
            self.emit("go-to", goal=goal.tolist(), duration=v["duration"])
        self.update(t)
        return None

    def _hl_start(self, t: float) -> tuple[np.ndarray, float]:
        """Where a new segment starts: the planner's current goal, else the drone's state (TellState)."""
        if self.hl_state in ("flying", "landing"):
            ref = self._hl_reference(t, advance=False)
            if ref is not None:
                return ref.pos.copy(), ref.yaw if ref.yaw is not None else self.yaw
        return self.pos.copy(), self.yaw

    def _hl_begin(self, trajectory: HighLevelSegment, state: str) -> None:
        self.trajectory, self.hl_state, self.hl_hold, self.hl_finished = trajectory, state, None, False

    def _hl_reset(self, state: str) -> None:
        self.trajectory, self.hl_hold, self.hl_state, self.hl_finished = None, None, state, False

    def _hl_reference(self, t: float, advance: bool = True) -> ControlTarget | None:
        if self.trajectory is None:
            return self.hl_hold
        ref, finished = self.trajectory.evaluate(t)
        if finished and advance:
            done = self.trajectory.kind
            self.trajectory, self.hl_finished = None, True
            if done == "land":
                self.hl_state, self.hl_hold = "idle", None
                self.emit("landing-done")
                return None
            self.hl_hold = replace(ref, vel=np.zeros(3), acc=np.zeros(3))
            self.emit(f"{done.replace('_', '-')}-done")
        return ref

    def _emergency(self, t: float, reason: str) -> None:
        if not self.locked:
            self.locked = True
            self.emit("emergency-stop", reason=reason)
        self._hl_reset("idle")
        self.update(t)

    # --- selection and stepping ------------------------------------------------------------
    def _select(self, t: float) -> tuple[str, ControlTarget | None]:
        """The source of the setpoint at t, as the firmware's commander picks it."""
        if self.locked:
            return "emergency", None
        if self.crashed:
            return "crashed", None
        if not self.armed:
            return "disarmed", None
        if self.stabilizer_stop:
            return "stabilizer-stop", None
        age = t - self.ll_stamp if self.ll_stamp is not None else math.inf
        if self.crtp_priority and age > WDT_LEVEL:
            self.crtp_priority = False
        if self.crtp_priority:
            return "low-level", self.ll_ref
        if self.hl_enabled and self.hl_state in ("flying", "landing"):
            ref = self._hl_reference(t)
            if ref is not None:
                return "high-level", ref
        if age <= WDT_LEVEL:
            return "low-level", self.ll_ref
        if age <= WDT_SHUTDOWN:
            return ("released" if self.ll_released else "watchdog-level"), self.ll_ref.levelled()
        if self.mode in ("low-level", "watchdog-level", "released"):
            return "watchdog-cut", None
        return ("watchdog-cut" if self.mode == "watchdog-cut" else "off"), None

    def update(self, t: float) -> ControlTarget | None:
        """Re-select the setpoint source at t and emit the phase changes; returns the reference."""
        if self.estop_watchdog is not None and not self.locked and t - self.estop_watchdog > ESTOP_WATCHDOG_TIMEOUT:
            self.locked = True
            self.emit("emergency-stop", reason="emergency-stop watchdog expired")
        mode, ref = self._select(t)
        if mode != self.mode:
            previous, self.mode = self.mode, mode
            if mode in ("low-level", "high-level", "watchdog-level", "released", "watchdog-cut"):
                self.emit(mode, previous=previous)
            if mode == "watchdog-cut" and self.airborne:
                self.crashed = True
                self.emit("crashed", reason="commander watchdog cut the motors in flight")
        motors = ref is not None and ref.motors
        if motors != self.motors:
            self.motors = motors
            self.emit("motors-on" if motors else "motors-off", mode=mode)
            if motors and self.took_off_at is None:
                self.took_off_at = t
        return ref

    def step(self, t: float, dt: float) -> None:
        """Advance the point mass by dt under the setpoint selected at t; clamp at the ground."""
        ref = self.update(t)
        was_airborne = self.airborne
        if self.motors and ref is not None:
            acc = tracking_acceleration(ref, self.pos, self.vel)
            self.yaw = ref.yaw if ref.yaw is not None else self.yaw + ref.yawrate * dt
            self.flight_time += dt
        else:
            acc = np.array([0.0, 0.0, -G])
        vel = self.vel + acc * dt
        self.settle(self.pos + vel * dt, vel, acc, was_airborne)

    def settle(self, pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, was_airborne: bool) -> None:
        """Take the state a plant flew to: clamped at the ground, where it rests unless it climbs.
        A drone that hits the ground faster than ``HARD_TOUCHDOWN`` has crashed (motors off until
        a crash recovery request), as a real one tumbles and its supervisor locks it."""
        self.acc, self.vel, self.pos = acc, vel, pos
        if self.pos[2] <= 0.0:
            impact = -float(self.vel[2])
            self.pos[2] = 0.0
            self.vel[2] = max(0.0, self.vel[2])
            if acc[2] <= 0.0:
                self.vel[:] = 0.0
            if was_airborne:
                self.emit("touchdown", speed=round(impact, 3))
                if impact > HARD_TOUCHDOWN and not self.crashed:
                    self.crashed = True
                    self.emit("crashed", reason=f"hit the ground at {impact:.1f} m/s")

    def supervisor_bitfield(self) -> int:
        """The supervisor state bits cflib decodes (Supervisor.STATES order)."""
        flying = self.motors and self.airborne
        bits = [not self.locked, self.armed, True, self.armed and not (self.locked or self.crashed), flying,
                False, self.locked, self.crashed, self.mode == "high-level", self.hl_finished,
                self.hl_state == "disabled"]
        return sum(1 << i for i, bit in enumerate(bits) if bit)

    def battery(self) -> float:
        return max(3.0, 4.15 - 0.9 * self.flight_time / 420.0)

    def snapshot(self) -> dict[str, Any]:
        return {"pos": [round(float(p), 5) for p in self.pos], "vel": [round(float(v), 5) for v in self.vel],
                "yaw": round(math.degrees(self.yaw), 3), "tilt": round(math.degrees(self.tilt), 3),
                "motors": self.motors, "mode": self.mode,
                "hl": self.hl_state, "crashed": self.crashed, "locked": self.locked}
