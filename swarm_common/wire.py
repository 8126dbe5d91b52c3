"""The wire contract: every key expression and message schema on the bus (docs/wire.md).

Payloads are msgpack maps with a schema version ``v``, the message ``kind``, a per-sender
sequence number ``seq`` and the sender's wall-clock ``stamp``. ``decode`` turns bytes into a
typed, validated record or raises ``WireError``; receivers count and log those, never crash.
"""

from __future__ import annotations

import math
import reprlib
import re
import struct
import typing
from dataclasses import dataclass, field, fields
from functools import lru_cache
from typing import Any, Callable, ClassVar, Container

import msgpack
import numpy as np

from swarm_common.clock import HOST_NAME, MAX_HOST_NAME, wall_time

SCHEMA_VERSION = 10  # 2: states on cell keys, Telemetry.overheard / neighbours; 3: event/<source>;
# 4: Clock.lost and unapplied, Command.tick, the commands resume and writeoff; 5: Telemetry.host and its
# traffic counters (messages_in, bytes_in, messages_out, bytes_out), Command.world and clock; 6: Nearby
# (nearby/<drone>: a communication range's traffic, one message per agent and step), State.in_range gone;
# 7: a plan's states packed (bytes of little-endian float64, row by row), not a list of numbers; 8: Nearby.radius;
# 9: a Nearby's parts packed (drones, states as t/p/v rows, plan headers, the plans' rows), not a map per part;
# 10: Clock.slot (real time with mission.phases: one clock per slot of the period)
MAX_PHASES = 20  # slots of a control period at most (scenario mission.phases)
MAX_PAYLOAD = 64 * 1024  # bytes: every receiver refuses a larger message undecoded (a plan of 1001 states is 48 KB)
PLAN_DTYPE = np.dtype("<f8")  # a plan's states on the wire: float64, so a plan arrives bit for bit as computed
PLAN_ROW = 6 * PLAN_DTYPE.itemsize  # bytes per plan state (p, v)
# A drone id is one key-expression chunk of ASCII letters, digits, - and _: cf1, drone-7 ("all" is
# the command target of every drone, never a drone).
DRONE_ID = re.compile(r"(?!all$)[A-Za-z][A-Za-z0-9_\-]*")
SIM_COMMANDS = ("resume", "writeoff")  # the simulator's, for the lockstep holds of injected faults
COMMANDS = ("takeoff", "start", "land", "stop", "emergency", *SIM_COMMANDS)


def drone_ids(n: int) -> list[str]:
    """The default drone ids of an n-drone swarm: cf1 .. cfN."""
    return [f"cf{i + 1}" for i in range(n)]


# States travel on a key that names the horizontal cell the drone is in (``state/<cell>/<drone>``):
# a subscriber may take one region's states. (Agents with a communication range hear ``Nearby``.)
CELL_SIZE = 1.0  # m, side of a square cell in the x-y plane


def cell_of(pos: np.ndarray | list[float]) -> str:
    """The key chunk of the cell holding ``pos``: ``c<ix>_<iy>``, e.g. ``c3_-2``."""
    return f"c{math.floor(pos[0] / CELL_SIZE)}_{math.floor(pos[1] / CELL_SIZE)}"


class WireError(ValueError):
    """A message that does not follow the contract (bad bytes, wrong version, bad values)."""


class Keys:
    """Key expressions of one swarm. ``<drone>`` is a drone id such as ``cf3``."""

    def __init__(self, swarm_id: str) -> None:
        if not swarm_id or any(c in swarm_id for c in "/*$#?"):
            raise ValueError(f"invalid swarm id {swarm_id!r}")
        self.root = f"swarm/{swarm_id}"

    def state(self, drone: str = "*", cell: str = "*") -> str:  # simulator / mocap bridge -> all
        return f"{self.root}/state/{cell}/{drone}"

    def state_of(self, msg: "State") -> str:  # the one key a state may travel on
        return self.state(msg.drone, cell_of(msg.pos))

    def nearby(self, drone: str = "*") -> str:  # states' source -> one agent, with a communication range
        return f"{self.root}/nearby/{drone}"

    def plan(self, drone: str = "*") -> str:  # agent -> neighbours, recorder; with a range -> states' source
        return f"{self.root}/plan/{drone}"

    def setpoint(self, drone: str = "*") -> str:  # agent / central -> simulator or radio bridge
        return f"{self.root}/setpoint/{drone}"

    def telemetry(self, drone: str = "*") -> str:  # agent / central -> recorder
        return f"{self.root}/telemetry/{drone}"

    def cmd(self, target: str = "*") -> str:  # orchestrator / CLI -> drone id or "all"
        return f"{self.root}/cmd/{target}"

    def clock(self) -> str:  # simulator -> all (lockstep ticks, end of run)
        return f"{self.root}/clock"

    def event(self, source: str = "*") -> str:  # a process -> recorder (faults, phase changes); source: its role
        return f"{self.root}/event/{source}"

    def mocap(self, body: str = "*") -> str:  # raw rigid-body poses (emulator, mocap sources) -> mocap bridge
        return f"{self.root}/mocap/{body}"

    def mocap_status(self) -> str:  # mocap bridge -> recorder, radio bridge
        return f"{self.root}/mocap-status"

    def link(self, drone: str = "*") -> str:  # radio bridge -> recorder (per-drone link statistics)
        return f"{self.root}/link/{drone}"

    def alive(self, role: str = "*", name: str = "*") -> str:  # liveliness tokens
        return f"{self.root}/alive/{role}/{name}"

    def all(self) -> str:
        return f"{self.root}/**"


# Sanity bounds every receiver applies, whatever the scenario: far beyond any flight, yet small
# enough that no arithmetic on them overflows (counters fit the run record's int32 arrays).
MAX_INT = 2**31 - 1  # ticks, sequence numbers, counters, iterations: 0 .. MAX_INT
MAX_VECTOR = 1e6  # m, m/s, m/s^2: positions, velocities, accelerations, plan states
MAX_SCALAR = 1e12  # s and the like: times (wall-clock stamps are ~1.8e9), rates, qualities
MAX_TEXT = 1024  # characters of any string field
MAX_LIST = 256  # entries of a list (names in a mocap status or clock, a Nearby's states): above swarm.n_agents' cap
MAX_STATUS = 3  # solve status codes (agent/controller.py STATUS_*)


def _short(value: Any) -> str:
    """A bounded repr for error texts (a hostile value may be huge or nested deep)."""
    if isinstance(value, str):
        return reprlib.repr(value[:64])
    if value is None or isinstance(value, (int, float)):
        return reprlib.repr(value)
    return f"<{type(value).__name__}>"  # containers: their type only, never their contents


_NUMBER_TYPES = frozenset({int, float})


def _vec(value: Any, n: int, name: str) -> np.ndarray:
    """A short vector (a position, a velocity): n numbers, finite, within MAX_VECTOR."""
    # msgpack gives exactly int, float or bool: the types' set, built in C, is 6x faster than isinstance per item
    if not isinstance(value, list) or len(value) != n or not set(map(type, value)) <= _NUMBER_TYPES:
        raise WireError(f"{name}: expected a list of {n} numbers")
    # (NaN fails every comparison and infinities the bound: one pass in Python beats numpy on 3 numbers)
    if not all(-MAX_VECTOR <= v <= MAX_VECTOR for v in value):
        raise WireError(f"{name}: not finite or beyond {MAX_VECTOR:g}")
    return np.array(value, dtype=float)


def _finite(value: Any, name: str, lo: float = -MAX_SCALAR, hi: float = MAX_SCALAR) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or not lo <= value <= hi:
        raise WireError(f"{name}: expected a finite number in [{lo:g}, {hi:g}], got {_short(value)}")
    return float(value)


@lru_cache(maxsize=None)
def _field_names(cls: type) -> tuple[str, ...]:
    """A message class's field names, in order (``dataclasses.fields`` builds them anew each call)."""
    return tuple(f.name for f in fields(cls))


@dataclass
class Message:
    kind: ClassVar[str] = ""
    key_field: ClassVar[str | None] = None  # the field the key's last chunk must equal (drone, target, name)
    seq: int = 0
    stamp: float = 0.0

    def body(self) -> dict[str, Any]:
        out = {}
        for name in _field_names(type(self)):
            value = getattr(self, name)
            out[name] = value.tolist() if isinstance(value, np.ndarray) else value
        return out

    @classmethod
    def from_fields(cls, fields_: dict[str, Any]) -> "Message":
        """The message of its decoded, type-checked wire fields (``check`` follows)."""
        return cls(**fields_)

    def check(self) -> None:
        """Validate what the field types do not say, after decoding; raise WireError. (The decoder has
        already bounded every field by its type: floats finite within MAX_SCALAR, counters within
        [0, MAX_INT], strings within MAX_TEXT; see ``_bounded``.)"""

    def key_chunks(self) -> tuple[str, ...]:
        """The last chunks of the only key this message may travel on (its drone, target, body)."""
        return (getattr(self, self.key_field),) if self.key_field else ()


@dataclass
class State(Message):
    kind: ClassVar[str] = "state"
    key_field: ClassVar[str | None] = "drone"
    drone: str = ""
    tick: int = 0
    t: float = 0.0
    pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    vel: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def check(self) -> None:
        self.pos, self.vel = _vec(self.pos, 3, "pos"), _vec(self.vel, 3, "vel")

    def key_chunks(self) -> tuple[str, ...]:
        return cell_of(self.pos), self.drone


@dataclass
class PlanMsg(Message):
    kind: ClassVar[str] = "plan"
    key_field: ClassVar[str | None] = "drone"
    drone: str = ""
    tick: int = 0
    t0: float = 0.0
    dt: float = 0.1
    states: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))

    def body(self) -> dict[str, Any]:
        out = {name: getattr(self, name) for name in _field_names(type(self))}  # (its states not as lists first)
        out["states"] = np.ascontiguousarray(self.states, dtype=PLAN_DTYPE).tobytes()
        return out

    def check(self) -> None:
        self.dt = _finite(self.dt, "dt", 1e-3, 10.0)
        states = self.states
        if not isinstance(states, bytes) or not states or len(states) % PLAN_ROW or len(states) > PLAN_ROW * 1001:
            raise WireError("states: expected 6 x (P+1) little-endian float64 as bytes, P <= 1000")
        arr = np.frombuffer(states, dtype=PLAN_DTYPE).reshape(-1, 6)
        if not np.isfinite(arr).all() or np.abs(arr).max() > MAX_VECTOR:
            raise WireError(f"states: not finite or beyond {MAX_VECTOR:g}")
        self.states = arr.astype(float)  # (a native, writable copy)


@dataclass
class Setpoint(Message):
    kind: ClassVar[str] = "setpoint"
    key_field: ClassVar[str | None] = "drone"
    drone: str = ""
    tick: int = 0
    t: float = 0.0
    acc: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def check(self) -> None:
        self.acc = _vec(self.acc, 3, "acc")


NEARBY_STATE_ROW = 7 * PLAN_DTYPE.itemsize  # bytes per relayed state (t, p, v)
_REAL = (float, int)  # msgpack's number types (a bool is none)


@dataclass
class Nearby(Message):
    """With a communication range, the states' source's one message to one agent per step: that
    drone's state first, then the states of the drones within range (of the same tick, in drone
    order), and the newest plan of a tick before this one of each of those that has made one.

    On the wire the parts are packed (``body``): the drones' ids, their states as one block of
    float64 rows (t, p, v), each plan's header (drone, tick, t0, dt, rows) and all plans' states
    as one block. A receiver checks each block at once, not each number; the records it gets
    back carry the message's seq and stamp (the source's)."""

    kind: ClassVar[str] = "nearby"
    key_field: ClassVar[str | None] = "drone"
    drone: str = ""
    tick: int = 0
    radius: float = 0.0  # m: the communication range the source relays for (the agent checks it is its own)
    states: list = field(default_factory=list)  # State, own first
    plans: list = field(default_factory=list)  # PlanMsg, drones among the states' (never its own)

    def body(self) -> dict[str, Any]:
        return self.packed_body(nearby_state_row, nearby_plan_part)

    def packed_body(self, state_row: Callable[["State"], bytes],
                    plan_part: Callable[["PlanMsg"], tuple[list, bytes]]) -> dict[str, Any]:
        """``body``, each state's row and each plan's header and rows from the functions given
        (``NearbyPacker``'s remember them across one tick's messages)."""
        out = {name: getattr(self, name) for name in ("seq", "stamp", "drone", "tick", "radius")}
        out["drones"] = [m.drone for m in self.states]
        out["states"] = b"".join([state_row(m) for m in self.states])
        parts = [plan_part(m) for m in self.plans]
        out["plans"] = [header for header, _ in parts]
        out["plan_states"] = b"".join([rows for _, rows in parts])
        return out

    @classmethod
    def from_fields(cls, fields_: dict[str, Any]) -> "Nearby":
        wire = tuple(fields_.pop(name) for name in ("drones", "states", "plans", "plan_states"))
        msg = cls(**fields_)
        msg.__dict__["_wire"] = wire  # unpacked by check()
        return msg

    def check(self) -> None:
        wire = self.__dict__.pop("_wire", None)
        if wire is None:
            return  # (built in code, or checked already: its parts are records)
        drones, rows, plans, plan_rows = wire
        if len(drones) > MAX_LIST:
            raise WireError(f"nearby.drones: expected a list of at most {MAX_LIST} drone ids")
        if not all(d.__class__ is str and len(d) <= MAX_TEXT for d in drones):
            raise WireError(f"nearby.drones: a drone id is a string of at most {MAX_TEXT} characters")
        if not drones or drones[0] != self.drone:
            raise WireError("nearby.states: the first state must be the drone's own")
        if len(set(drones)) != len(drones):
            raise WireError("nearby.states: a drone twice")
        if not isinstance(rows, bytes) or len(rows) != len(drones) * NEARBY_STATE_ROW:
            raise WireError("nearby.states: expected 7 little-endian float64 (t, p, v) per drone, as bytes")
        block = np.frombuffer(rows, dtype=PLAN_DTYPE).reshape(-1, 7)
        times = block[:, 0].tolist()
        if not (np.abs(block[:, 1:]).max() <= MAX_VECTOR and all(-MAX_SCALAR <= t <= MAX_SCALAR for t in times)):
            raise WireError(f"nearby.states: not finite or beyond {MAX_VECTOR:g} (t: {MAX_SCALAR:g})")  # (NaN
        block = block.astype(float)  # (a native, writable copy; each state's vectors are views of it) fails too)
        self.states = [State(drone=d, tick=self.tick, t=t, pos=block[i, 1:4], vel=block[i, 4:7], seq=self.seq,
                             stamp=self.stamp) for i, (d, t) in enumerate(zip(drones, times))]
        if len(plans) > MAX_LIST or not all(p.__class__ is list and len(p) == 5 for p in plans):
            raise WireError(f"nearby.plans: expected a list of at most {MAX_LIST} lists (drone, tick, t0, dt, rows)")
        for d, tick, t0, dt, n in plans:  # each as a plan's own fields are checked (PlanMsg)
            if d.__class__ is not str or tick.__class__ is not int or n.__class__ is not int \
                    or t0.__class__ not in _REAL or dt.__class__ not in _REAL:
                raise WireError("nearby.plans: a header's types are not (str, int, number, number, int)")
            if not (len(d) <= MAX_TEXT and 0 <= tick <= MAX_INT and -MAX_SCALAR <= t0 <= MAX_SCALAR
                    and 1e-3 <= dt <= 10.0 and 1 <= n <= 1001):
                raise WireError(f"nearby.plans: a header beyond its bounds (tick 0..{MAX_INT}, t0 finite, dt "
                                "0.001..10 s, 1..1001 rows)")
        if not isinstance(plan_rows, bytes) or len(plan_rows) != PLAN_ROW * sum(p[4] for p in plans):
            raise WireError("nearby.plan_states: expected the plans' rows (6 little-endian float64 each), as bytes")
        planned = [p[0] for p in plans]
        if len(set(planned)) != len(planned) or not set(planned) <= set(drones[1:]):
            raise WireError("nearby.plans: a drone twice, its own, or one whose state is not in it")
        if any(p[1] >= self.tick for p in plans):
            raise WireError("nearby.plans: a plan not older than the states")
        block = np.frombuffer(plan_rows, dtype=PLAN_DTYPE).reshape(-1, 6)
        if block.size and not np.abs(block).max() <= MAX_VECTOR:
            raise WireError(f"nearby.plan_states: not finite or beyond {MAX_VECTOR:g}")
        block, start = block.astype(float), 0
        self.plans = []
        for d, tick, t0, dt, n in plans:
            self.plans.append(PlanMsg(drone=d, tick=tick, t0=float(t0), dt=float(dt), states=block[start:start + n], seq=self.seq,
                                      stamp=self.stamp))
            start += n

    def heard(self) -> list[str]:
        """Every drone named in it (its own first)."""
        return [m.drone for m in self.states]


_STATE_ROW = struct.Struct("<7d")  # a Nearby's state row: t, p, v as little-endian float64 (PLAN_DTYPE)


def nearby_state_row(state: State) -> bytes:
    """A state's row in a Nearby message: t, p, v (``NEARBY_STATE_ROW`` bytes)."""
    return _STATE_ROW.pack(state.t, *state.pos, *state.vel)


def nearby_plan_part(plan: PlanMsg) -> tuple[list, bytes]:
    """A plan's header in a Nearby message (drone, tick, t0, dt, rows) and its rows (``PLAN_ROW`` bytes each)."""
    return ([plan.drone, int(plan.tick), float(plan.t0), float(plan.dt), len(plan.states)],
            np.ascontiguousarray(plan.states, dtype=PLAN_DTYPE).tobytes())


class NearbyPacker:
    """Encodes one tick's Nearby messages (``encode``'s bytes), each state's row and each plan's
    part packed once: a drone's state and plan are in the message of every drone in its range.
    For one tick's messages: it knows a state or plan by its identity (and keeps it, so that no
    other takes its ``id``), so one changed after it was packed would go out as it was."""

    def __init__(self) -> None:
        self._rows: dict[int, tuple[State, bytes]] = {}
        self._plans: dict[int, tuple[PlanMsg, tuple[list, bytes]]] = {}

    def _row(self, state: State) -> bytes:
        known = self._rows.get(id(state))
        if known is None:
            known = self._rows[id(state)] = (state, nearby_state_row(state))
        return known[1]

    def _plan(self, plan: PlanMsg) -> tuple[list, bytes]:
        known = self._plans.get(id(plan))
        if known is None:
            known = self._plans[id(plan)] = (plan, nearby_plan_part(plan))
        return known[1]

    def encode(self, msg: Nearby) -> bytes:
        return msgpack.packb({"v": SCHEMA_VERSION, "kind": msg.kind, **msg.packed_body(self._row, self._plan)},
                             use_bin_type=True)


# What a Nearby message's parts take on the wire, at most (msgpack; measured, plus room for the
# longest counters and a string header): how a states' source fills one within MAX_PAYLOAD.
def nearby_header_bytes(drone: str) -> int:
    return 160 + len(drone.encode())


def state_body_bytes(drone: str) -> int:
    return NEARBY_STATE_ROW + 3 + len(drone.encode())


def plan_body_bytes(drone: str, rows: int) -> int:
    return 32 + len(drone.encode()) + rows * PLAN_ROW


@dataclass
class Telemetry(Message):
    kind: ClassVar[str] = "telemetry"
    key_field: ClassVar[str | None] = "drone"
    drone: str = ""
    tick: int = 0
    solve_time: float = 0.0
    iterations: int = 0
    status: int = 0
    violation: float = 0.0
    bad_messages: int = 0
    stale_neighbours: int = 0
    received: int = 0  # states and plans this controller has taken in since it started
    overheard: int = 0  # states and plans that reached it from beyond its communication range (dropped)
    neighbours: int = 0  # neighbours in this step's observation
    host: str = ""  # the controller's host name (per-host figures in the run record; never trusted for more)
    messages_in: int = 0  # every sample its subscriptions delivered since it started (bad ones too)
    bytes_in: int = 0  # their payload bytes
    messages_out: int = 0  # setpoints, plans and telemetry it put since it started (before this one)
    bytes_out: int = 0  # their payload bytes

    def check(self) -> None:
        if self.host and not HOST_NAME.fullmatch(self.host):
            raise WireError(f"telemetry.host {_short(self.host)}: a host name is letters, digits, '.', '_' and '-', "
                            f"at most {MAX_HOST_NAME}")
        if not 0 <= self.status <= MAX_STATUS:
            raise WireError(f"telemetry.status {self.status}: solve status codes are 0..{MAX_STATUS}")


@dataclass
class Clock(Message):
    kind: ClassVar[str] = "clock"
    tick: int = 0
    t: float = 0.0
    done: bool = False
    lost: list = field(default_factory=list)  # the drones written off (done: those that ended so)
    unapplied: list = field(default_factory=list)  # the drones whose setpoint of tick - 1 was not applied
    slot: int = 0  # real time with mission.phases: the slot of the period whose Nearby messages went out with it

    def check(self) -> None:
        if self.slot >= MAX_PHASES:
            raise WireError(f"clock.slot {self.slot}: slots are 0..{MAX_PHASES - 1}")
        for name in ("lost", "unapplied"):
            names = getattr(self, name)
            if not isinstance(names, list) or len(names) > MAX_LIST \
                    or not all(isinstance(d, str) and DRONE_ID.fullmatch(d) and len(d) <= 64 for d in names):
                raise WireError(f"clock.{name}: expected a list of drone ids")


@dataclass
class Command(Message):
    kind: ClassVar[str] = "cmd"
    key_field: ClassVar[str | None] = "target"
    target: str = "all"
    command: str = "stop"
    pos: list = field(default_factory=list)  # land: the pad [x, y] to land on; empty: where it is
    tick: int = 0  # resume to all: the held tick it ends
    world: str = ""  # start: the run's world (World.fingerprint); an agent flying another refuses
    clock: str = ""  # start: "lockstep" or "realtime"; an agent on the other clock refuses

    def check(self) -> None:
        if self.command not in COMMANDS:
            raise WireError(f"command {_short(self.command)}: must be one of {', '.join(COMMANDS)}")
        if not isinstance(self.pos, list) or len(self.pos) not in (0, 2):
            raise WireError("cmd.pos: expected [] or [x, y]")
        self.pos = [_finite(v, "cmd.pos", -MAX_VECTOR, MAX_VECTOR) for v in self.pos]


@dataclass
class Event(Message):
    kind: ClassVar[str] = "event"
    key_field: ClassVar[str | None] = "source"
    source: str = ""
    what: str = ""
    drone: str = ""
    t: float = 0.0


@dataclass
class Pose(Message):
    """One rigid body in one motion-capture frame (position only; the swarm flies yaw-fixed)."""

    kind: ClassVar[str] = "pose"
    key_field: ClassVar[str | None] = "name"
    name: str = ""  # the rigid body's name in the mocap system
    frame: int = 0
    t: float = 0.0
    pos: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def check(self) -> None:
        if not self.name:
            raise WireError("pose: empty rigid-body name")
        self.pos = _vec(self.pos, 3, "pos")


@dataclass
class MocapStatus(Message):
    """The mocap bridge's health: measured frame rate and the bodies not seen within the timeout."""

    kind: ClassVar[str] = "mocap"
    frame_rate: float = 0.0
    frames: int = 0
    rejected: int = 0
    lost: list = field(default_factory=list)

    def check(self) -> None:
        if not isinstance(self.lost, list) or len(self.lost) > MAX_LIST \
                or not all(isinstance(b, str) and len(b) <= MAX_TEXT for b in self.lost):
            raise WireError("mocap.lost: expected a list of body names")


@dataclass
class LinkStats(Message):
    """A radio link's health and the drone's flight phase, from the radio bridge."""

    kind: ClassVar[str] = "link"
    key_field: ClassVar[str | None] = "drone"
    drone: str = ""
    phase: str = ""
    connected: bool = False
    sent: int = 0  # packets the bridge sent to this drone (setpoints, positions, commands)
    link_quality: float = -1.0  # % of packets acknowledged at first try (radio only); -1: unknown
    latency_ms: float = -1.0  # cflib's p95 round-trip of link pings; -1: not measured


MESSAGES: dict[str, type[Message]] = {
    cls.kind: cls for cls in (State, PlanMsg, Setpoint, Nearby, Telemetry, Clock, Command, Event, Pose, MocapStatus,
                              LinkStats)
}
_TYPES = {int: (int,), float: (int, float), str: (str,), bool: (bool,), list: (list,), bytes: (bytes,)}
# Per message class: (field name, the Python types its value may have on the wire, or None: checked in check()).
_FIELDS = {cls: [(f.name, _TYPES.get(typing.get_type_hints(cls)[f.name])) for f in fields(cls)]
           for cls in MESSAGES.values()}
_FIELDS[Nearby] = [(name, _TYPES[kind]) for name, kind in (
    ("seq", int), ("stamp", float), ("drone", str), ("tick", int), ("radius", float), ("drones", list),
    ("states", bytes), ("plans", list), ("plan_states", bytes))]  # packed (Nearby.body)


def encode(msg: Message) -> bytes:
    return msgpack.packb({"v": SCHEMA_VERSION, "kind": msg.kind, **msg.body()}, use_bin_type=True)


def key_mismatch(msg: Message, key: str) -> str | None:
    """Why ``msg`` cannot have come on ``key`` (its drone, target, body or a state's cell is not
    the key's), or None."""
    expected = msg.key_chunks()
    if not expected:
        return None
    tail = tuple(key.rsplit("/", len(expected))[-len(expected):])
    return None if tail == expected else f"{msg.kind} for {'/'.join(expected)} on key {key}"


def _bounded(cls: type[Message], name: str, value: Any, allowed: tuple[type, ...] | None) -> Any:
    """Counters and ticks within [0, MAX_INT], every float finite within MAX_SCALAR, strings short."""
    if allowed == _TYPES[float]:
        return _finite(value, f"{cls.kind}.{name}")
    if isinstance(value, int) and not isinstance(value, bool) and not 0 <= value <= MAX_INT:
        raise WireError(f"{cls.kind}.{name}: {value} outside [0, {MAX_INT}]")
    if isinstance(value, str) and len(value) > MAX_TEXT:
        raise WireError(f"{cls.kind}.{name}: longer than {MAX_TEXT} characters")
    return value


def _field_check(cls: type[Message], name: str, allowed: tuple[type, ...] | None) -> Callable[[Any], Any]:
    """One field's check as a decoded value meets it: of its type (msgpack gives exactly int,
    float, bool, str, bytes, list, dict or None: compared by type, a bool is no number), then
    ``_bounded``. The common types get a closure of their own (a Nearby has ~60 fields)."""
    wrong = f"{cls.kind}.{name}: wrong type "
    if allowed == _TYPES[float]:
        label = f"{cls.kind}.{name}"

        def number(value: Any) -> float:
            if value.__class__ is not float and value.__class__ is not int:
                raise WireError(wrong + type(value).__name__)
            if not -MAX_SCALAR <= value <= MAX_SCALAR:  # (NaN fails the comparison too)
                return _finite(value, label)  # raises, with its message
            return float(value)
        return number
    if allowed == _TYPES[int]:
        def counter(value: Any) -> int:
            if value.__class__ is not int:
                raise WireError(wrong + type(value).__name__)
            if not 0 <= value <= MAX_INT:
                raise WireError(f"{cls.kind}.{name}: {value} outside [0, {MAX_INT}]")
            return value
        return counter

    def other(value: Any) -> Any:
        if allowed and (not isinstance(value, allowed) or (bool not in allowed and isinstance(value, bool))):
            raise WireError(wrong + type(value).__name__)
        return _bounded(cls, name, value, allowed)
    return other


_CHECKS = {cls: [(name, _field_check(cls, name, allowed)) for name, allowed in specs] for cls, specs in _FIELDS.items()}


def decode(payload: bytes, expect: type[Message] | None = None, drones: Container[str] | None = None) -> Message:
    """Bytes -> validated message; ``expect`` pins the kind, ``drones`` the known drone ids (a set).

    Raises WireError and nothing else, whatever arrives (deep nesting and huge values included).
    """
    try:
        return _decode(payload, expect, drones)
    except WireError:
        raise
    except Exception as exc:  # a shape no check foresaw (e.g. nesting beyond the recursion limit)
        raise WireError(f"malformed payload ({type(exc).__name__})") from None


def _decode(payload: bytes, expect: type[Message] | None, drones: Container[str] | None) -> Message:
    try:
        data = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types for garbage
        raise WireError(f"not msgpack: {type(exc).__name__}") from None
    if not isinstance(data, dict):
        raise WireError("payload is not a map")
    if type(data.get("v")) is not int or data.get("v") != SCHEMA_VERSION:
        raise WireError(f"schema version {_short(data.get('v'))}, expected {SCHEMA_VERSION}")
    kind = data.get("kind")
    cls = MESSAGES.get(kind) if isinstance(kind, str) else None
    if cls is None or (expect is not None and cls is not expect):
        raise WireError(f"unexpected message kind {_short(data.get('kind'))}")
    msg = _build(cls, data)
    if drones is None:
        return msg
    drone = getattr(msg, "drone", None)
    if drone and drone not in drones:
        raise WireError(f"unknown drone id {drone!r}")
    named = {"lost": msg.lost, "unapplied": msg.unapplied} if isinstance(msg, Clock) else \
        {"states": msg.heard()} if isinstance(msg, Nearby) else {}
    for name, ids in named.items():
        if any(d not in drones for d in ids):
            raise WireError(f"{cls.kind}.{name}: an unknown drone id")
    return msg


def _build(cls: type[Message], data: dict) -> Message:
    """A message of ``cls`` from its decoded map: every field present, of its type, bounded; checked."""
    kwargs = {}
    for name, check in _CHECKS[cls]:
        if name not in data:
            raise WireError(f"{cls.kind}: missing field {name!r}")
        kwargs[name] = check(data[name])
    msg = cls.from_fields(kwargs)
    try:
        msg.check()
    except WireError:
        raise
    except (TypeError, ValueError, OverflowError, AttributeError) as exc:  # a shape check() did not foresee
        raise WireError(f"{cls.kind}: malformed ({type(exc).__name__}: {exc})") from None
    return msg


class Sequencer:
    """Per-sender sequence numbers and stamps for outgoing messages."""

    def __init__(self) -> None:
        self.seq = 0

    def stamp(self, msg: Message) -> Message:
        self.seq += 1
        msg.seq, msg.stamp = self.seq, wall_time()
        return msg
