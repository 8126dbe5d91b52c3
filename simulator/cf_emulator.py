"""``swarm emulator``: emulated Crazyflies that the real cflib connects to over ``udp://``.

One process emulates every drone of a ``crazyflies.toml`` whose URI is ``udp://host:port``.
Each drone answers CRTP on its port as the firmware would for what cflib 0.1.34 and the radio
bridge use (link control, platform, param and log TOCs, log blocks, memory count, commander,
generic commander, high-level commander, localization, supervisor), flies a simple model of
the firmware's commander (priorities, watchdog, emergency stop) at ~100 Hz on the wall clock,
publishes its true position as a mocap ``Pose`` on the bus, and writes every decoded packet,
phase change and 10 Hz state to a JSON-lines record (``--record``). See docs/emulator.md.
"""

from __future__ import annotations

import argparse
import errno
import json
import logging
import math
import selectors
import signal
import socket
import struct
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from simulator import crtp
from simulator.crtp import CrtpError, Decoded, Packet, Port
from swarm_common.bus import BusConfig, open_session
from swarm_common.runrecord import json_default
from swarm_common.schema import ConfigError
from swarm_common.wire import Event, Keys, Message, Pose, Sequencer, encode
from swarm_common.cli import add_bus_args, add_scenario_args, bus_from_args, load_from_args, setup_logging

log = logging.getLogger("swarm.emulator")

G = 9.81
WDT_LEVEL = 0.5  # s without a low-level setpoint: level out (firmware COMMANDER_WDT_TIMEOUT_STABILIZE)
WDT_SHUTDOWN = 2.0  # s: motors off (COMMANDER_WDT_TIMEOUT_SHUTDOWN)
NOTIFY_GRACE = 0.1  # s added after notify_setpoint_stop so the HL command that follows is not raced
ESTOP_WATCHDOG_TIMEOUT = 1.0  # s between emergency-stop-watchdog keepalives
AIRBORNE = 0.01  # m above ground
HOVER_THRUST = 38000.0  # RPYT thrust that holds height
OMEGA = 3.0  # rad/s, natural frequency of the critically damped position loop
KP, KD, KV = OMEGA ** 2, 2.0 * OMEGA, 4.0
A_MAX = 5.0  # m/s^2, acceleration limit of the emulated controller
DEFAULT_PROTOCOL = 12
PROTOCOL_RANGE = (4, 12)
LINK_SOURCE_REPLY = b"Bitcraze Crazyflie".ljust(crtp.MAX_DATA, b"\0")
LOG_MAX_BLOCKS, LOG_MAX_OPS, LOG_MAX_PAYLOAD = 16, 128, 26
BAD_RECORD_FIRST = 20  # bad packets recorded one by one, then every 100th


# --- configuration -------------------------------------------------------------------------

@dataclass(frozen=True)
class DroneSpec:
    """One emulated drone: bus id, rigid-body name, UDP endpoint, ground start and firmware protocol."""

    id: str
    body: str
    host: str
    port: int
    start: tuple[float, float]
    protocol_version: int = DEFAULT_PROTOCOL


@dataclass(frozen=True)
class EmulatorConfig:
    drones: tuple[DroneSpec, ...]
    swarm_id: str = "default"
    bus: BusConfig = field(default_factory=BusConfig)
    record: Path | None = None
    hide_mocap: dict[str, float] = field(default_factory=dict)  # drone id -> s after its take-off
    mocap_rate: float = 100.0
    physics_rate: float = 100.0
    state_rate: float = 10.0
    mocap_frame: str = "world"


def parse_hide_mocap(items: list[str], bodies: dict[str, str]) -> dict[str, float]:
    """``cf2@3.0`` -> {"cf2": 3.0}; DRONE may be a drone id or its rigid-body name (``bodies``: id -> body)."""
    by_body = {body: drone for drone, body in bodies.items()}
    out = {}
    for item in items:
        name, sep, seconds = item.rpartition("@")
        try:
            value = float(seconds)
        except ValueError:
            value = float("nan")
        if not sep or not math.isfinite(value) or value < 0:
            raise ConfigError(f"--hide-mocap {item!r}: expected DRONE@SECONDS, e.g. cf2@3.0")
        drone = name if name in bodies else by_body.get(name)
        if drone is None:
            raise ConfigError(f"--hide-mocap {item!r}: no drone or rigid body {name!r} "
                              f"(drones: {', '.join(bodies)})")
        out[drone] = value
    return out


def parse_protocol_versions(items: list[str], drones: list[str]) -> dict[str, int]:
    """``12`` for every drone, ``cf3=10`` for one; later items win."""
    out: dict[str, int] = {}
    for item in items:
        target, sep, number = item.rpartition("=")
        try:
            version = int(number)
        except ValueError:
            raise ConfigError(f"--protocol-version {item!r}: expected N or DRONE=N") from None
        if not PROTOCOL_RANGE[0] <= version <= PROTOCOL_RANGE[1]:
            raise ConfigError(f"--protocol-version {item!r}: supported versions are "
                              f"{PROTOCOL_RANGE[0]}..{PROTOCOL_RANGE[1]}")
        if sep and target not in drones:
            raise ConfigError(f"--protocol-version {item!r}: no drone {target!r}")
        for d in ([target] if sep else drones):
            out[d] = version
    return out


def _udp_host(uri: str) -> str:
    return uri[len("udp://"):].rsplit(":", 1)[0]


def build_config(crazyflies_path: str | Path, starts: list[tuple[float, float]] | None = None,
                 **options: Any) -> EmulatorConfig:
    """An EmulatorConfig from a crazyflies file; starts default to a line along x, 0.5 m apart."""
    from swarm_common.fleet import load_crazyflies

    fleet = load_crazyflies(crazyflies_path)
    not_udp = [d.id for d in fleet.drone if d.udp_port is None]
    if not_udp:
        raise ConfigError(f"{crazyflies_path}: the emulator answers udp:// URIs only; "
                          f"{', '.join(not_udp)} use other links")
    starts = list(starts) if starts else [(0.5 * i, 0.0) for i in range(len(fleet.drone))]
    if len(starts) < len(fleet.drone):
        raise ConfigError(f"{len(starts)} start positions for {len(fleet.drone)} drones")
    versions = options.pop("protocol_versions", {})
    drones = tuple(DroneSpec(d.id, d.rigid_body, _udp_host(d.uri), d.udp_port, (float(s[0]), float(s[1])),
                             versions.get(d.id, DEFAULT_PROTOCOL))
                   for d, s in zip(fleet.drone, starts))
    return EmulatorConfig(drones=drones, **options)


# --- the flight record ---------------------------------------------------------------------

class FlightRecord:
    """JSON lines, one per entry, flushed as written (survives SIGTERM and SIGKILL)."""

    def __init__(self, path: Path | None) -> None:
        self.lock = threading.Lock()
        self.file = None
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            self.file = open(path, "a", encoding="utf-8")

    def write(self, entry: dict[str, Any]) -> None:
        if self.file is None:
            return
        line = json.dumps(entry, separators=(",", ":"), allow_nan=False, default=json_default) + "\n"
        with self.lock:
            if self.file is not None:
                self.file.write(line)
                self.file.flush()

    def close(self) -> None:
        with self.lock:
            if self.file is not None:
                self.file.close()
                self.file = None


def load_record(path: str | Path) -> list[dict[str, Any]]:
    """Entries of an emulator record, in order; a torn last line (process killed mid-write) is skipped.

    Every entry has ``t`` (s since emulator start), ``event`` and, except ``start``/``stop``,
    ``drone``. Events: ``packet`` (``kind``, ``values``, optional ``ignored``), ``phase``
    (``what``), ``state`` (``pos``, ``vel``, ``yaw``, ``motors``, ``mode``, ``hl``, ``crashed``,
    ``locked``), ``param`` (``name``, ``value``), ``bad-packet`` (``reason``, ``count``).
    """
    entries = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        try:
            entries.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return entries


# --- the flight model ----------------------------------------------------------------------

@dataclass
class Reference:
    """What the emulated controller tracks. ``xy``/``z``: pos, vel, acc (direct) or level (none)."""

    xy: str = "pos"
    z: str = "pos"
    pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    vel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    acc: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw: float | None = None  # rad; None: integrate yawrate
    yawrate: float = 0.0  # rad/s
    motors: bool = True

    def levelled(self) -> "Reference":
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
class Trajectory:
    """A high-level commander segment from ``start`` to ``goal`` over ``duration`` s."""

    kind: str  # takeoff, land, go_to
    start: np.ndarray
    goal: np.ndarray
    yaw0: float
    yaw1: float
    t0: float
    duration: float
    linear: bool = False

    def evaluate(self, t: float) -> tuple[Reference, bool]:
        duration = max(self.duration, 1e-3)
        tau = (t - self.t0) / duration
        if self.linear:
            s, ds, dds = min(1.0, max(0.0, tau)), (1.0 if 0.0 <= tau < 1.0 else 0.0), 0.0
        else:
            s, ds, dds = _smooth(tau)
        delta = self.goal - self.start
        ref = Reference(pos=self.start + s * delta, vel=delta * ds / duration, acc=delta * dds / duration ** 2,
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
        self.mode = "off"
        self.motors = False
        self.ll_ref: Reference | None = None
        self.ll_stamp: float | None = None
        self.ll_released = False  # notify_setpoint_stop aged the last setpoint (a hand-over, not a fault)
        self.crtp_priority = False
        self.hl_state = "idle"  # idle, flying, landing, disabled
        self.trajectory: Trajectory | None = None
        self.hl_hold: Reference | None = None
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

    def _low_level_reference(self, cmd: Decoded) -> Reference | None:
        kind, v = cmd.kind, cmd.values
        if kind == "stop_setpoint":
            return Reference(motors=False)
        if kind == "full_state":
            q = v["orientation"]
            return Reference(pos=np.array(v["pos"]), vel=np.array(v["vel"]), acc=np.array(v["acc"]),
                             yaw=crtp.quaternion_yaw(q))
        if kind == "position":
            return Reference(pos=np.array([v["x"], v["y"], v["z"]]), yaw=math.radians(v["yaw"]))
        if kind in ("velocity_world", "velocity_world_legacy"):
            return Reference(xy="vel", z="vel", vel=np.array([v["vx"], v["vy"], v["vz"]]),
                             yawrate=math.radians(v["yawrate"]))
        if kind in ("hover", "hover_legacy"):
            c, s = math.cos(self.yaw), math.sin(self.yaw)
            vel = np.array([c * v["vx"] - s * v["vy"], s * v["vx"] + c * v["vy"], 0.0])
            return Reference(xy="vel", z="pos", vel=vel, pos=np.array([0.0, 0.0, v["zdistance"]]),
                             yawrate=math.radians(v["yawrate"]))
        if kind in ("zdistance", "zdistance_legacy"):
            return Reference(xy="acc", z="pos", acc=self._tilt_acc(v["roll"], v["pitch"]),
                             pos=np.array([0.0, 0.0, v["zdistance"]]), yawrate=math.radians(v["yawrate"]))
        if kind in ("rpyt", "manual"):  # attitude is not simulated: tilt maps straight to acceleration
            if kind == "rpyt":
                thrust, tilt = v["thrust"], (v["roll"], v["pitch"])
            else:
                thrust = 0.0 if v["thrust_percentage"] <= 0 else 10001 + 0.01 * v["thrust_percentage"] * (60000 - 10001)
                tilt = (0.0, 0.0) if v["rate"] else (v["roll"], v["pitch"])
            if thrust <= 0:
                return Reference(motors=False)
            acc = self._tilt_acc(*tilt)
            acc[2] = G * (thrust / HOVER_THRUST - 1.0)
            return Reference(xy="acc", z="acc", acc=acc, yawrate=math.radians(v["yawrate"]))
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
            self._hl_begin(Trajectory("takeoff", start, goal, yaw0, yaw1, t, v["duration"]), "flying")
            if self.took_off_at is None:
                self.took_off_at = t
            self.emit("takeoff", height=v["height"], duration=v["duration"])
        elif kind == "hl_land":
            if self.hl_state == "idle":
                return "high-level commander is idle (not flying)"
            goal = np.array([start[0], start[1], v["height"]])
            yaw1 = yaw0 if v["use_current_yaw"] else v["yaw"]
            self._hl_begin(Trajectory("land", start, goal, yaw0, yaw1, t, v["duration"]), "landing")
            self.emit("landing", height=v["height"], duration=v["duration"])
        else:  # hl_go_to
            goal = np.array([v["x"], v["y"], v["z"]]) + (start if v["relative"] else 0.0)
            yaw1 = yaw0 + v["yaw"] if v["relative"] else v["yaw"]
            self._hl_begin(Trajectory("go_to", start, goal, yaw0, yaw1, t, v["duration"], v["linear"]), "flying")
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

    def _hl_begin(self, trajectory: Trajectory, state: str) -> None:
        self.trajectory, self.hl_state, self.hl_hold, self.hl_finished = trajectory, state, None, False

    def _hl_reset(self, state: str) -> None:
        self.trajectory, self.hl_hold, self.hl_state, self.hl_finished = None, None, state, False

    def _hl_reference(self, t: float, advance: bool = True) -> Reference | None:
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
    def _select(self, t: float) -> tuple[str, Reference | None]:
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

    def update(self, t: float) -> Reference | None:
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
            acc = self._control(ref)
            if ref.yaw is not None:
                self.yaw = ref.yaw
            else:
                self.yaw += ref.yawrate * dt
            self.flight_time += dt
        else:
            acc = np.array([0.0, 0.0, -G])
        self.acc = acc
        self.vel = self.vel + acc * dt
        self.pos = self.pos + self.vel * dt
        if self.pos[2] <= 0.0:
            self.pos[2] = 0.0
            self.vel[2] = max(0.0, self.vel[2])
            if acc[2] <= 0.0:
                self.vel[:] = 0.0
            if was_airborne:
                self.emit("touchdown")

    def _control(self, ref: Reference) -> np.ndarray:
        acc = np.zeros(3)
        for axes, mode in ((slice(0, 2), ref.xy), (slice(2, 3), ref.z)):
            if mode == "pos":
                error_p, error_v = ref.pos[axes] - self.pos[axes], ref.vel[axes] - self.vel[axes]
                acc[axes] = ref.acc[axes] + KP * error_p + KD * error_v
            elif mode == "vel":
                acc[axes] = ref.acc[axes] + KV * (ref.vel[axes] - self.vel[axes])
            elif mode == "acc":
                acc[axes] = ref.acc[axes]
        norm = float(np.linalg.norm(acc))
        return acc * (A_MAX / norm) if norm > A_MAX else acc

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
                "yaw": round(math.degrees(self.yaw), 3), "motors": self.motors, "mode": self.mode,
                "hl": self.hl_state, "crashed": self.crashed, "locked": self.locked}


# --- the CRTP services of one Crazyflie ----------------------------------------------------

@dataclass
class ParamSpec:
    group: str
    name: str
    type: str
    default: float
    read_only: bool = False

    @property
    def full_name(self) -> str:
        return f"{self.group}.{self.name}"

    @property
    def fmt(self) -> str:
        return crtp.PARAM_TYPES[self.type][1]


PARAMS = (
    ParamSpec("stabilizer", "estimator", "uint8", 1),
    ParamSpec("stabilizer", "controller", "uint8", 1),
    ParamSpec("stabilizer", "stop", "uint8", 0),
    ParamSpec("commander", "enHighLevel", "uint8", 1),
    ParamSpec("kalman", "resetEstimation", "uint8", 0),
    ParamSpec("kalman", "initialX", "float", 0.0),
    ParamSpec("kalman", "initialY", "float", 0.0),
    ParamSpec("kalman", "initialZ", "float", 0.0),
    ParamSpec("locSrv", "extPosStdDev", "float", 0.01),
    ParamSpec("locSrv", "extQuatStdDev", "float", 4.5e-3),
    ParamSpec("firmware", "revision0", "uint32", 0x454D554C, read_only=True),
    ParamSpec("firmware", "modified", "uint8", 0, read_only=True),
)

LOG_VARIABLES: tuple[tuple[str, str, str, Callable[[DroneModel], float]], ...] = (
    ("stateEstimate", "x", "float", lambda m: m.pos[0]),
    ("stateEstimate", "y", "float", lambda m: m.pos[1]),
    ("stateEstimate", "z", "float", lambda m: m.pos[2]),
    ("stateEstimate", "vx", "float", lambda m: m.vel[0]),
    ("stateEstimate", "vy", "float", lambda m: m.vel[1]),
    ("stateEstimate", "vz", "float", lambda m: m.vel[2]),
    ("stateEstimate", "yaw", "float", lambda m: math.degrees(m.yaw)),
    ("locSrv", "x", "float", lambda m: m.extpos[0]),
    ("locSrv", "y", "float", lambda m: m.extpos[1]),
    ("locSrv", "z", "float", lambda m: m.extpos[2]),
    ("pm", "vbat", "float", lambda m: m.battery()),
    ("pm", "state", "int8", lambda m: 0),
    ("supervisor", "info", "uint16", lambda m: m.supervisor_bitfield()),
)

PARAM_READ_CH, PARAM_WRITE_CH, PARAM_MISC_CH = 1, 2, 3
MISC_SETBYNAME, MISC_VALUE_UPDATED, MISC_GET_EXTENDED_TYPE = 0, 1, 2
MISC_PERSISTENT = (3, 4, 5)
MISC_GET_DEFAULT_VALUE, MISC_GET_EXTENDED_TYPE_V2, MISC_GET_DEFAULT_VALUE_V2 = 6, 7, 8
TOC_ITEM_V2, TOC_INFO_V2 = 2, 3
LOG_CREATE, LOG_APPEND, LOG_DELETE, LOG_START, LOG_STOP, LOG_RESET, LOG_CREATE_V2, LOG_APPEND_V2 = range(8)


@dataclass
class LogBlock:
    variables: list[tuple[int, int]]  # (log variable index, fetch type id)
    period: float = 0.0  # s; 0: not started
    next_due: float = 0.0

    def size(self) -> int:
        return sum(struct.calcsize(crtp.LOG_TYPES[fetch]) for _, fetch in self.variables)


def _toc_entries(items: list[tuple[int, str, str]]) -> list[bytes]:
    return [bytes([meta]) + crtp.toc_name(group, name) for meta, group, name in items]


PARAM_TOC = _toc_entries([(crtp.PARAM_TYPES[p.type][0] | (crtp.PARAM_READ_ONLY if p.read_only else 0), p.group, p.name)
                          for p in PARAMS])
LOG_TOC = _toc_entries([(crtp.LOG_TYPE_IDS[kind], group, name) for group, name, kind, _ in LOG_VARIABLES])


class EmulatedCrazyflie:
    """The CRTP side of one drone: answers cflib, feeds decoded commands to its DroneModel."""

    def __init__(self, spec: DroneSpec, sock: socket.socket, model: DroneModel,
                 record: Callable[[dict[str, Any]], None]) -> None:
        self.spec = spec
        self.sock = sock
        self.model = model
        self.record = record
        self.client: tuple[str, int] | None = None
        self.params = {p.full_name: self._roundtrip(p, p.default) for p in PARAMS}
        self.log_blocks: dict[int, LogBlock] = {}
        self.bad_packets = 0
        self.packets = 0
        self.handlers: dict[int, Callable[[Packet, float], None]] = {
            Port.LINKCTRL: self._link, Port.PLATFORM: self._platform, Port.PARAM: self._param,
            Port.LOGGING: self._log, Port.MEM: self._mem, Port.COMMANDER: self._commander,
            Port.COMMANDER_GENERIC: self._generic, Port.SETPOINT_HL: self._high_level,
            Port.LOCALIZATION: self._localization, Port.SUPERVISOR: self._supervisor,
        }

    @staticmethod
    def _roundtrip(p: ParamSpec, value: float) -> float:
        return struct.unpack(p.fmt, crtp.pack_value(p.fmt, value))[0]

    # --- plumbing --------------------------------------------------------------------------
    def handle(self, datagram: bytes, addr: tuple[str, int], t: float) -> None:
        """One datagram from cflib; malformed or unexpected ones are counted, never fatal."""
        self.packets += 1
        try:
            packet = Packet.from_datagram(datagram)
        except CrtpError as exc:
            self.bad(str(exc), datagram)
            return
        # Replies go to the sender; only a sender of valid packets becomes the client that log
        # data streams to (a stray datagram or a scan probe must not steal the link).
        previous, self.client = self.client, addr
        if packet.is_null:
            self._send_raw(b"\xff")
            self.client = previous or addr
            return
        handler = self.handlers.get(packet.port)
        try:
            if handler is None:
                raise CrtpError(f"nothing listens on port {packet.port}")
            handler(packet, t)
        except (CrtpError, struct.error, IndexError, KeyError, ValueError) as exc:
            self.client = previous
            self.bad(f"port {packet.port} channel {packet.channel}: {exc}", datagram)
        except Exception as exc:  # an emulator bug must not take the drone down; it is counted
            self.client = previous
            log.exception("%s: handler error", self.spec.id)
            self.bad(f"handler error {type(exc).__name__}: {exc}", datagram)

    def bad(self, reason: str, datagram: bytes) -> None:
        self.bad_packets += 1
        n = self.bad_packets
        if n <= 3 or n % 100 == 0:
            log.warning("%s: bad packet #%d: %s", self.spec.id, n, reason)
        if n <= BAD_RECORD_FIRST or n % 100 == 0:
            self.record({"event": "bad-packet", "drone": self.spec.id, "reason": reason, "count": n,
                         "raw": datagram[:40].hex()})

    def send(self, port: int, channel: int, data: bytes) -> None:
        self._send_raw(Packet(port, channel, bytes(data)).to_datagram())

    def _send_raw(self, datagram: bytes) -> None:
        if self.client is None:
            return
        try:
            self.sock.sendto(datagram, self.client)
        except OSError as exc:
            log.debug("%s: send to %s failed: %s", self.spec.id, self.client, exc)

    def _command(self, cmd: Decoded, t: float) -> None:
        """Apply a command to the model; its record entry is written before the phases it caused."""
        entry: dict[str, Any] = {"event": "packet", "drone": self.spec.id, "kind": cmd.kind, "values": cmd.values}
        if cmd.kind == "extpos":
            entry["true_pos"] = [round(float(p), 5) for p in self.model.pos]
        emit, caused = self.model.emit, []
        self.model.emit = lambda what, **details: caused.append((what, details))
        try:
            ignored = self.model.command(cmd, t)
        finally:
            self.model.emit = emit
        if ignored:
            entry["ignored"] = ignored
        self.record(entry)
        for what, details in caused:
            emit(what, **details)

    # --- link control, platform, memory ---------------------------------------------------------
    def _link(self, packet: Packet, t: float) -> None:
        if packet.channel == 0:  # echo: cflib's latency pings
            self.send(Port.LINKCTRL, 0, packet.data)
        elif packet.channel == 1:  # source: cflib's protocol-versioning probe
            self.send(Port.LINKCTRL, 1, LINK_SOURCE_REPLY)
        elif packet.channel != 2:  # 2 is the sink: dropped
            raise CrtpError(f"link control channel {packet.channel}")

    def _platform(self, packet: Packet, t: float) -> None:
        data = packet.data
        if packet.channel == 1:  # version commands
            if data[0] == 0:
                self.send(Port.PLATFORM, 1, bytes([0, self.spec.protocol_version]))
            elif data[0] == 1:
                self.send(Port.PLATFORM, 1, b"\x01" + b"2026.01-emulator")
            elif data[0] == 2:
                self.send(Port.PLATFORM, 1, b"\x02" + b"Crazyflie emulator")
            else:
                raise CrtpError(f"platform version command {data[0]}")
        elif packet.channel == 0:
            if data[0] == 0:
                self._command(Decoded("continuous_wave", {"enabled": bool(data[1])}), t)
            elif data[0] == 1:
                self._command(Decoded("arm", {"do_arm": bool(data[1]), "via": "platform"}), t)
            elif data[0] == 2:
                self._command(Decoded("crash_recovery", {"via": "platform"}), t)
            elif data[0] == 3:
                self._command(Decoded("user_notification", {"success": bool(data[1])}), t)
            else:
                raise CrtpError(f"platform command {data[0]}")
        elif packet.channel == 2:
            self._command(Decoded("app_channel", {"raw": data.hex()}), t)
        else:
            raise CrtpError(f"platform channel {packet.channel}")

    def _mem(self, packet: Packet, t: float) -> None:
        data = packet.data
        if packet.channel == 0:
            if data[0] == 0:  # protocol version of the memory subsystem
                self.send(Port.MEM, 0, bytes([0, 1]))
            elif data[0] == 1:  # number of memories: none emulated
                self.send(Port.MEM, 0, bytes([1, 0]))
            elif data[0] == 2:  # details of memory n: no such memory
                self.send(Port.MEM, 0, bytes([2, data[1]]))
            else:
                raise CrtpError(f"memory info command {data[0]}")
        elif packet.channel in (1, 2):  # read / write: id, address, ...: no such memory
            if len(data) < 5:
                raise CrtpError("memory read/write: short packet")
            self.send(Port.MEM, packet.channel, data[:5] + bytes([errno.ENOENT]))
        else:
            raise CrtpError(f"memory channel {packet.channel}")

    # --- parameters ------------------------------------------------------------------------------
    def _param(self, packet: Packet, t: float) -> None:
        data, ch = packet.data, packet.channel
        if ch == 0:
            self._toc(Port.PARAM, PARAM_TOC, data, b"")
        elif ch == PARAM_READ_CH:
            (ident,) = struct.unpack("<H", data)
            if ident >= len(PARAMS):
                self.send(Port.PARAM, ch, data[:2] + bytes([errno.ENOENT]))
                return
            p = PARAMS[ident]
            self.send(Port.PARAM, ch, data[:2] + b"\0" + crtp.pack_value(p.fmt, self.params[p.full_name]))
        elif ch == PARAM_WRITE_CH:
            (ident,) = struct.unpack("<H", data[:2])
            if ident >= len(PARAMS) or PARAMS[ident].read_only:
                raise CrtpError(f"param write to {'read-only' if ident < len(PARAMS) else 'unknown'} id {ident}")
            p = PARAMS[ident]
            (value,) = struct.unpack(p.fmt, data[2:])
            self.send(Port.PARAM, ch, data[:2] + crtp.pack_value(p.fmt, value))  # the firmware's ack: an echo
            self._set_param(p, value, "write", t)
        elif ch == PARAM_MISC_CH:
            self._param_misc(data, t)

    def _param_misc(self, data: bytes, t: float) -> None:
        cmd = data[0]
        if cmd == MISC_SETBYNAME:
            group, name, rest = data[1:].split(b"\0", 2)
            full = f"{group.decode('ascii')}.{name.decode('ascii')}"
            names = [p.full_name for p in PARAMS]
            reply = data[:len(group) + len(name) + 3]
            if full not in names:
                self.send(Port.PARAM, PARAM_MISC_CH, reply + bytes([errno.ENOENT]))
                return
            ident = names.index(full)
            p = PARAMS[ident]
            if p.read_only or not rest or rest[0] & 0x0F != crtp.PARAM_TYPES[p.type][0]:
                self.send(Port.PARAM, PARAM_MISC_CH, reply + bytes([errno.EACCES if p.read_only else errno.EINVAL]))
                return
            (value,) = struct.unpack(p.fmt, rest[1:])
            self.send(Port.PARAM, PARAM_MISC_CH, reply + b"\0")
            self._set_param(p, value, "set-by-name", t)
            self.send(Port.PARAM, PARAM_MISC_CH, bytes([MISC_VALUE_UPDATED]) + struct.pack("<H", ident)
                      + crtp.pack_value(p.fmt, self.params[p.full_name]))
            return
        (ident,) = struct.unpack("<H", data[1:3])
        known = ident < len(PARAMS)
        if cmd in (MISC_GET_EXTENDED_TYPE, MISC_GET_EXTENDED_TYPE_V2):
            status = b"" if cmd == MISC_GET_EXTENDED_TYPE else (b"\0" if known else bytes([errno.ENOENT]))
            self.send(Port.PARAM, PARAM_MISC_CH, data[:3] + status + (b"\0" if known else b""))
        elif cmd in (MISC_GET_DEFAULT_VALUE, MISC_GET_DEFAULT_VALUE_V2):
            if not known:
                self.send(Port.PARAM, PARAM_MISC_CH, data[:3] + bytes([errno.ENOENT]))
                return
            p = PARAMS[ident]
            status = b"\0" if cmd == MISC_GET_DEFAULT_VALUE_V2 else b""
            self.send(Port.PARAM, PARAM_MISC_CH, data[:3] + status + crtp.pack_value(p.fmt, p.default))
        elif cmd in MISC_PERSISTENT:  # nothing is persistent here
            self.send(Port.PARAM, PARAM_MISC_CH, data[:3] + bytes([errno.ENOENT]))
        else:
            raise CrtpError(f"param misc command {cmd}")

    def _set_param(self, p: ParamSpec, value: float, via: str, t: float) -> None:
        value = self._roundtrip(p, value)
        self.params[p.full_name] = value
        self.record({"event": "param", "drone": self.spec.id, "name": p.full_name, "value": value, "via": via})
        m = self.model
        if p.full_name == "commander.enHighLevel":
            m.hl_enabled = bool(value)
        elif p.full_name == "stabilizer.stop":
            m.stabilizer_stop = bool(value)
        elif p.full_name == "kalman.resetEstimation" and value:
            m.emit("estimator-reset")
            self.params[p.full_name] = 0  # the firmware clears the flag once the estimator is reset
        m.update(t)

    # --- logging ------------------------------------------------------------------------------------
    def _toc(self, port: int, entries: list[bytes], data: bytes, info_extra: bytes) -> None:
        cmd = data[0]
        if cmd == TOC_INFO_V2:
            self.send(port, 0, bytes([TOC_INFO_V2]) + struct.pack("<HI", len(entries), crtp.toc_crc(entries))
                      + info_extra)
        elif cmd == TOC_ITEM_V2:
            (ident,) = struct.unpack("<H", data[1:3])
            if ident >= len(entries):
                raise CrtpError(f"TOC item {ident} of {len(entries)}")
            self.send(port, 0, data[:3] + entries[ident])
        else:
            raise CrtpError(f"TOC command {cmd} (only the v2 TOC, protocol >= 4, is emulated)")

    def _log(self, packet: Packet, t: float) -> None:
        data = packet.data
        if packet.channel == 0:
            self._toc(Port.LOGGING, LOG_TOC, data, bytes([LOG_MAX_BLOCKS, LOG_MAX_OPS]))
            return
        if packet.channel != 1:
            raise CrtpError(f"log channel {packet.channel}")
        cmd = data[0]
        if cmd == LOG_RESET:
            self.log_blocks.clear()
            self.send(Port.LOGGING, 1, bytes([LOG_RESET, 0, 0]))
            return
        block_id = data[1]
        if cmd in (LOG_CREATE_V2, LOG_APPEND_V2):
            status = self._log_block_variables(cmd, block_id, data[2:])
        elif cmd == LOG_START:
            block = self.log_blocks.get(block_id)
            if block is not None:
                block.period = max(1, data[2]) * 0.01
                block.next_due = t
            status = 0 if block is not None else errno.ENOENT
        elif cmd == LOG_STOP:
            block = self.log_blocks.get(block_id)
            if block is not None:
                block.period = 0.0
            status = 0 if block is not None else errno.ENOENT
        elif cmd == LOG_DELETE:
            status = 0 if self.log_blocks.pop(block_id, None) is not None else errno.ENOENT
        else:
            raise CrtpError(f"log command {cmd} (only the v2 commands, protocol >= 4, are emulated)")
        self.send(Port.LOGGING, 1, bytes([cmd, block_id, status]))

    def _log_block_variables(self, cmd: int, block_id: int, ops: bytes) -> int:
        if len(ops) % 3:
            raise CrtpError("log block: variables come as (type, id16) triples")
        exists = block_id in self.log_blocks
        if cmd == LOG_CREATE_V2 and exists:
            return errno.EEXIST
        if cmd == LOG_APPEND_V2 and not exists:
            return errno.ENOENT
        if cmd == LOG_CREATE_V2 and len(self.log_blocks) >= LOG_MAX_BLOCKS:
            return errno.ENOMEM
        variables = []
        for i in range(0, len(ops), 3):
            fetch, ident = ops[i] & 0x0F, struct.unpack("<H", ops[i + 1:i + 3])[0]
            if ident >= len(LOG_VARIABLES) or fetch not in crtp.LOG_TYPES:
                return errno.ENOENT
            variables.append((ident, fetch))
        block = self.log_blocks.get(block_id, LogBlock([]))
        candidate = LogBlock(block.variables + variables, block.period, block.next_due)
        if candidate.size() > LOG_MAX_PAYLOAD:
            return errno.E2BIG
        self.log_blocks[block_id] = candidate
        return 0

    def emit_log_data(self, t: float) -> None:
        """Send the data of every started log block that is due."""
        stamp = int(t * 1000) & 0xFFFFFF
        for block_id, block in self.log_blocks.items():
            if block.period <= 0 or t < block.next_due:
                continue
            block.next_due = max(block.next_due + block.period, t - block.period)
            payload = b"".join(crtp.pack_value(crtp.LOG_TYPES[fetch], float(LOG_VARIABLES[ident][3](self.model)))
                               for ident, fetch in block.variables)
            self.send(Port.LOGGING, 2, bytes([block_id]) + stamp.to_bytes(3, "little") + payload)

    # --- flight commands ------------------------------------------------------------------------------
    def _commander(self, packet: Packet, t: float) -> None:
        if packet.channel != 0:
            raise CrtpError(f"commander channel {packet.channel}")
        self._command(crtp.decode_rpyt(packet.data), t)

    def _generic(self, packet: Packet, t: float) -> None:
        if packet.channel == 0:
            self._command(crtp.decode_generic(packet.data), t)
        elif packet.channel == 1:
            self._command(crtp.decode_generic_meta(packet.data), t)
        else:
            raise CrtpError(f"generic commander channel {packet.channel}")

    def _high_level(self, packet: Packet, t: float) -> None:
        self._command(crtp.decode_high_level(packet.data), t)

    def _localization(self, packet: Packet, t: float) -> None:
        self._command(crtp.decode_localization(packet.channel, packet.data), t)

    def _supervisor(self, packet: Packet, t: float) -> None:
        if self.spec.protocol_version < 12:
            raise CrtpError(f"no supervisor port before protocol 12 (this drone speaks {self.spec.protocol_version})")
        data = packet.data
        if packet.channel == 0:
            if data[0] != crtp.SUP_GET_STATE_BITFIELD:
                raise CrtpError(f"supervisor info command {data[0]}")
            self.send(Port.SUPERVISOR, 0, bytes([crtp.SUP_RESPONSE | data[0]])
                      + struct.pack("<H", self.model.supervisor_bitfield()))
            return
        if packet.channel != 1:
            raise CrtpError(f"supervisor channel {packet.channel}")
        cmd = crtp.decode_supervisor_command(data)
        self._command(cmd, t)
        m = self.model
        if cmd.kind == "arm":
            self.send(Port.SUPERVISOR, 1, bytes([crtp.SUP_RESPONSE | data[0], not m.locked, m.armed]))
        elif cmd.kind == "crash_recovery":
            self.send(Port.SUPERVISOR, 1, bytes([crtp.SUP_RESPONSE | data[0], not m.crashed, not m.crashed]))


# --- the process -------------------------------------------------------------------------------

class Emulator:
    """Every emulated drone, its UDP socket, the 100 Hz loop, the bus publishers and the record."""

    def __init__(self, config: EmulatorConfig) -> None:
        self.config = config
        self.t0 = time.monotonic()
        self.lock = threading.RLock()
        self.stopping = threading.Event()
        self.record = FlightRecord(config.record)
        self.keys = Keys(config.swarm_id)
        self.seq = Sequencer()
        self.seq_lock = threading.Lock()  # stamped from the UDP thread (events) and the loop (poses)
        self.session = None
        self.tokens: list[Any] = []
        self.publishers: dict[str, Any] = {}
        self.hidden: set[str] = set()
        self.frame = 0
        self.threads: list[threading.Thread] = []
        self.selector = selectors.DefaultSelector()
        self.drones: dict[str, EmulatedCrazyflie] = {}
        try:
            for spec in config.drones:
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                try:
                    sock.bind((spec.host, spec.port))
                except OSError as exc:
                    sock.close()
                    raise ConfigError(f"{spec.id}: cannot listen on udp://{spec.host}:{spec.port}: {exc}") from None
                sock.setblocking(False)
                model = DroneModel(spec, self._emitter(spec.id))
                self.drones[spec.id] = EmulatedCrazyflie(spec, sock, model, self._write)
                self.selector.register(sock, selectors.EVENT_READ, self.drones[spec.id])
        except Exception:
            self.close()
            raise

    def now(self) -> float:
        return time.monotonic() - self.t0

    def _stamp(self, msg: Message) -> Message:
        with self.seq_lock:
            return self.seq.stamp(msg)

    def _write(self, entry: dict[str, Any]) -> None:
        self.record.write({"t": round(self.now(), 4), **entry})

    def _emitter(self, drone: str) -> Callable[..., None]:
        def emit(what: str, **details: Any) -> None:
            t = self.now()
            log.info("t=%.2f %s %s %s", t, drone, what, details or "")
            self.record.write({"t": round(t, 4), "event": "phase", "drone": drone, "what": what, **details})
            if self.session is not None:
                msg = Event(source="emulator", what=what, drone=drone, t=t)
                self.session.put(self.keys.event(), encode(self._stamp(msg)))
        return emit

    def start(self) -> None:
        """Join the bus, start the loops, then declare one liveliness token per drone (= ready)."""
        self.session = open_session(self.config.bus)
        for spec in self.config.drones:
            self.publishers[spec.id] = self.session.declare_publisher(self.keys.mocap(spec.body))
        self.record.write({"t": 0.0, "event": "start", "swarm_id": self.config.swarm_id,
                           "mocap_rate": self.config.mocap_rate, "hide_mocap": self.config.hide_mocap,
                           "drones": [{"id": s.id, "body": s.body, "uri": f"udp://{s.host}:{s.port}",
                                       "start": list(s.start), "protocol_version": s.protocol_version}
                                      for s in self.config.drones]})
        for target, name in ((self._receive_loop, "emulator-udp"), (self._flight_loop, "emulator-loop")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self.threads.append(thread)
        for spec in self.config.drones:
            self.tokens.append(self.session.liveliness().declare_token(self.keys.alive("emulator", spec.id)))
        log.info("emulating %s on swarm %s", ", ".join(f"{s.id}@udp://{s.host}:{s.port}" for s in self.config.drones),
                 self.config.swarm_id)

    def _receive_loop(self) -> None:
        while not self.stopping.is_set():
            for key, _ in self.selector.select(timeout=0.2):
                drone: EmulatedCrazyflie = key.data
                try:
                    datagram, addr = key.fileobj.recvfrom(2048)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError as exc:  # e.g. ICMP port unreachable from a client that went away
                    log.debug("%s: receive error %s", drone.spec.id, exc)
                    continue
                with self.lock:
                    drone.handle(datagram, addr, self.now())

    def _flight_loop(self) -> None:
        cfg = self.config
        tick_rate = max(cfg.physics_rate, cfg.mocap_rate)
        period, mocap_period, state_period = 1.0 / tick_rate, 1.0 / cfg.mocap_rate, 1.0 / cfg.state_rate
        last = next_tick = next_mocap = next_state = self.now()
        while not self.stopping.is_set():
            t = self.now()
            if t < next_tick:
                self.stopping.wait(next_tick - t)
                continue
            next_tick = next_tick + period if next_tick + period > t - 0.1 else t + period
            with self.lock:
                dt = min(t - last, 0.05)
                last = t
                for drone in self.drones.values():
                    drone.model.step(t, dt)
                    drone.emit_log_data(t)
                self._hide_due_bodies(t)  # under the lock, as the UDP thread's phases are
                poses = {d: (c.spec.body, c.model.pos.copy()) for d, c in self.drones.items() if d not in self.hidden}
                if t >= next_state:
                    next_state = max(next_state + state_period, t - state_period)
                    for d, c in self.drones.items():
                        self.record.write({"t": round(t, 4), "event": "state", "drone": d, **c.model.snapshot()})
            if t >= next_mocap:
                next_mocap = max(next_mocap + mocap_period, t - mocap_period)
                self._publish_mocap(t, poses)

    def _hide_due_bodies(self, t: float) -> None:
        """``--hide-mocap``: a body stops being published once its time after take-off has come."""
        for drone, hide_after in self.config.hide_mocap.items():
            model = self.drones[drone].model
            if drone not in self.hidden and model.took_off_at is not None and t >= model.took_off_at + hide_after:
                self.hidden.add(drone)
                model.emit("mocap-hidden", body=self.drones[drone].spec.body, frame=self.frame + 1)  # first without it

    def _publish_mocap(self, t: float, poses: dict[str, tuple[str, np.ndarray]]) -> None:
        self.frame += 1
        for drone, (body, pos) in poses.items():
            msg = Pose(name=body, frame=self.frame, t=t, pos=pos)
            self.publishers[drone].put(encode(self._stamp(msg)))

    def close(self) -> None:
        """Stop the loops, undeclare the tokens, close sockets, the session and the record."""
        self.stopping.set()
        for thread in self.threads:
            thread.join(timeout=2.0)
        for token in self.tokens:
            token.undeclare()
        self.tokens.clear()
        for drone in self.drones.values():
            try:
                self.selector.unregister(drone.sock)
            except (KeyError, ValueError):
                pass
            drone.sock.close()
        self.selector.close()
        if self.session is not None:
            session, self.session = self.session, None
            session.close()
        bad = {d: c.bad_packets for d, c in self.drones.items()}
        self.record.write({"t": round(self.now(), 4), "event": "stop", "bad_packets": bad})
        self.record.close()


# --- command line ------------------------------------------------------------------------------

def _parse_start(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"--start {text!r}: expected X,Y in metres, e.g. 0.5,-1.0") from None
    return x, y


def config_from_args(args: argparse.Namespace) -> EmulatorConfig:
    """EmulatorConfig from the ``swarm emulator`` arguments."""
    from swarm_common.fleet import load_crazyflies

    fleet = load_crazyflies(args.crazyflies)
    ids = fleet.ids
    starts = [_parse_start(s) for s in args.start]
    if not starts and args.scenario is not None:
        from swarm_common.world import make_world

        world = make_world(load_from_args(args), args.seed)
        if len(world.start) < len(ids):
            raise ConfigError(f"scenario {args.scenario} places {len(world.start)} drones; "
                              f"{args.crazyflies} lists {len(ids)}")
        starts = [(float(row[0]), float(row[1])) for row in world.start]
    if args.mocap_rate <= 0 or args.mocap_rate > 1000:
        raise ConfigError(f"--mocap-rate {args.mocap_rate}: must lie in (0, 1000] Hz")
    return build_config(args.crazyflies, starts, swarm_id=args.swarm_id, bus=bus_from_args(args),
                        record=Path(args.record) if args.record else None,
                        hide_mocap=parse_hide_mocap(args.hide_mocap, {d.id: d.rigid_body for d in fleet.drone}),
                        mocap_rate=args.mocap_rate,
                        protocol_versions=parse_protocol_versions(args.protocol_version, ids))


def cmd_emulator(args: argparse.Namespace) -> int:

    setup_logging()
    emulator = Emulator(config_from_args(args))
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        emulator.start()
        while not stop.wait(0.5):
            if not all(thread.is_alive() for thread in emulator.threads):
                log.error("an emulator thread died; stopping")
                return 1
        return 0
    finally:
        emulator.close()
        for s, handler in previous.items():
            signal.signal(s, handler)


def add_cli(sub: argparse._SubParsersAction) -> None:
    """Register ``swarm emulator``."""

    p = sub.add_parser("emulator", help="emulated Crazyflies for cflib on udp://, poses on the bus as mocap")
    p.add_argument("--crazyflies", required=True, help="crazyflies.toml; every drone needs a udp://host:port URI")
    add_scenario_args(p)
    p.set_defaults(scenario=None)  # start positions from a scenario only when one is named
    p.add_argument("--start", action="append", default=[], metavar="X,Y",
                   help="ground start of the next drone (repeat per drone); default: scenario, else a line")
    add_bus_args(p)
    p.add_argument("--record", default=None, help="JSON-lines record of packets, phases and 10 Hz states")
    p.add_argument("--hide-mocap", action="append", default=[], metavar="DRONE@SECONDS",
                   help="stop publishing DRONE's pose SECONDS after its take-off (repeatable)")
    p.add_argument("--mocap-rate", type=float, default=100.0, help="pose rate per body, Hz (default 100)")
    p.add_argument("--protocol-version", action="append", default=[], metavar="N|DRONE=N",
                   help=f"CRTP protocol version reported ({PROTOCOL_RANGE[0]}..{PROTOCOL_RANGE[1]}, "
                        f"default {DEFAULT_PROTOCOL}); DRONE=N for one drone")
    p.set_defaults(func=cmd_emulator)
