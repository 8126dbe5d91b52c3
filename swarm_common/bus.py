"""Zenoh sessions and decoding subscriptions shared by every process.

Default: peer mode on loopback, multicast scouting off (nothing leaves the machine), one hub
endpoint that every process connects to; gossip makes the peers find each other. With
``connect`` endpoints a process is a Zenoh client of routers (``swarm router``) on any machine;
a Zenoh config file replaces all of this.
"""

from __future__ import annotations

import ctypes
import heapq
import json
import logging
import math
import os
import random
import re
import socket
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
import zenoh

from swarm_common.wire import (  # noqa: F401 (MAX_PAYLOAD: the bus's too)
    MAX_INT, MAX_PAYLOAD, Keys, Message, Nearby, PlanMsg, Setpoint, State, WireError, decode, key_mismatch,
)

log = logging.getLogger("swarm.bus")
DEFAULT_PORT = 7450
# The orchestrator's start and stop wait for room rather than being dropped on a congested link
# (Zenoh drops puts by default). Only for puts made once, by a thread that holds no lock a
# callback takes: a blocked put waits up to Zenoh's wait_before_close (5 s), then closes the link.
# Everything that repeats (lockstep ticks, the end-of-run clock, `swarm radio` commands until
# acknowledged) or is latest-value data (states, plans, setpoints) stays droppable.
CONTROL = {"congestion_control": zenoh.CongestionControl.BLOCK}


# From this many agents ``swarm run`` and ``swarm bench loop`` make every process a client of one
# loopback router, not a peer of every other: an idle peer pays 7 ms/s at 50, a client 1 (docs/nmpc.md).
ROUTED_FROM = 30


@dataclass(frozen=True)
class BusConfig:
    """How a process joins the bus: the loopback hub by default, or a Zenoh config / routers.

    Secure (``pki`` set; docs/security.md): a client of the router on ``tls/localhost:<hub_port>``
    (or of the ``connect`` endpoints), with ``identity``'s certificate, over mutually
    authenticated TLS only; the router's access control decides what it may put.

    ``routed`` (plain; read by ``orchestrator.distributed.open_bus_run``, which starts the router
    and gives every process ``connect`` to it): a run's processes are clients of one router on
    ``tcp/127.0.0.1:<hub_port>`` (``swarm run --router``), not peers of each other. A peer pays
    for every subscription any other peer declares or drops (0.25-0.4 ms of CPU each on this
    machine), and agents with a range re-declare as they move: with a router only the router
    does (docs/nmpc.md, "The real-time loop").
    """

    hub_port: int = DEFAULT_PORT
    is_hub: bool = False
    config_file: str | None = None
    connect: tuple[str, ...] = ()
    pki: str | None = None
    identity: str = ""
    routed: bool = False

    @property
    def secure(self) -> bool:
        return self.pki is not None

    def as_identity(self, identity: str) -> "BusConfig":
        """The same bus, joined as ``identity`` (what each role's process does with its flags)."""
        return replace(self, identity=identity)

    def zenoh_config(self) -> zenoh.Config:
        if self.config_file and self.secure:
            raise BusError("--secure and --zenoh-config do not combine: a config file would replace the TLS "
                           "and access-control settings (docs/security.md)")
        if self.config_file:
            return config_from_file(self.config_file)
        conf = _base_config()
        if self.secure:
            if not self.identity:
                raise BusError("secure bus: this process has no identity (a bug: BusConfig.as_identity)")
            from swarm_common.security import Pki

            plain = [e for e in self.connect if not e.startswith("tls/")]
            if plain:
                raise BusError(f"--secure connects over TLS only: use tls/ endpoints, not {', '.join(plain)}")
            conf.insert_json5("mode", '"client"')
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect) or [f"tls/localhost:{self.hub_port}"]))
            conf.insert_json5("transport/link/protocols", '["tls"]')
            conf.insert_json5("transport/link/tls", json.dumps(Pki(Path(self.pki)).tls(self.identity)))
            return conf
        if self.connect:  # routers elsewhere (`swarm router`): a client, all traffic through them
            conf.insert_json5("mode", '"client"')
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
            return conf
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/gossip/enabled", "true")
        if self.is_hub:
            conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{self.hub_port}"]))
        else:
            conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
            conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{self.hub_port}"]))
        return conf

    def args(self) -> list[str]:
        """Command-line flags that give a child process the same bus (it adds its own identity)."""
        out = ["--hub-port", str(self.hub_port)]
        if self.config_file:  # absolute: a child may run in another folder
            out += ["--zenoh-config", str(Path(self.config_file).resolve())]
        for endpoint in self.connect:
            out += ["--connect", endpoint]
        if self.pki is not None:
            out += ["--secure", "--pki", str(Path(self.pki).resolve())]
        return out


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now (for a hub, a router, a viewer)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def free_udp_ports(n: int) -> list[int]:
    """n distinct UDP ports free on 127.0.0.1 right now (emulated Crazyflies)."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    try:
        for sock in socks:
            sock.bind(("127.0.0.1", 0))
        return [sock.getsockname()[1] for sock in socks]
    finally:
        for sock in socks:
            sock.close()


class BusError(RuntimeError):
    """A Zenoh session that cannot be opened (port in use, bad config file, unreachable router)."""


def open_session(config: BusConfig) -> zenoh.Session:
    runtime = os.environ.get("ZENOH_RUNTIME")
    if runtime is not None and not runtime.strip():  # (as `export ZENOH_RUNTIME=` leaves it: empty means unset,
        del os.environ["ZENOH_RUNTIME"]  # where Zenoh would panic at its first session)
    try:
        return zenoh.open(config.zenoh_config())
    except zenoh.ZError as exc:
        text = str(exc).splitlines()[0].split(" at /")[0][:200]
        hint = ""
        if config.is_hub and "in use" in text:
            hint = f" (is another run using hub port {config.hub_port}? choose --hub-port)"
        elif config.secure and "connect" in text:
            where = ", ".join(config.connect) or f"tls/localhost:{config.hub_port}"
            hint = (f" (is the secure router up at {where}? does its certificate name that host: "
                    "`swarm pki init --host <address>` on the CA machine, then copy router.pem and router.key? "
                    f"is {config.identity}'s certificate in {config.pki} from that router's CA?)")
        elif any(e.startswith("tls/") for e in config.connect):
            hint = " (a tls/ endpoint is a secure router: add --secure and --pki)"
        raise BusError(f"cannot open the Zenoh session{hint}: {text}") from None
    except BaseException as exc:  # a panic in Zenoh's Rust (pyo3's PanicException is no Exception)
        if type(exc).__name__ != "PanicException":
            raise
        text = str(exc).splitlines()[0][:200] if str(exc) else "no message"
        hint = f" (is ZENOH_RUNTIME={os.environ['ZENOH_RUNTIME']!r} Zenoh's runtime syntax? unset it)" \
            if os.environ.get("ZENOH_RUNTIME") else ""
        raise BusError(f"cannot open the Zenoh session: Zenoh failed inside{hint}: {text}") from None


def wait_matched(publishers, timeout: float) -> bool:
    """Until every publisher has at least one matching subscriber (a declaration reached this
    session), or ``timeout`` s; whether they all matched. Any subscriber counts (the recorder's, for
    setpoints and telemetry), so this shortens the window in which a first message goes nowhere
    but does not close it: lockstep runs also repeat a tick whose answers are missing."""
    deadline = time.monotonic() + timeout
    flags, listeners = [], []
    for pub in publishers:
        matched = threading.Event()
        listeners.append(pub.declare_matching_listener(lambda status, m=matched: status.matching and m.set()))
        if pub.matching_status.matching:
            matched.set()
        flags.append(matched)
    try:
        return all(flag.wait(max(0.0, deadline - time.monotonic())) for flag in flags)
    finally:
        for listener in listeners:
            listener.undeclare()


class StatePublishers:
    """One declared publisher per drone on its current cell's key, re-declared when the drone
    changes cell (a declared publisher keeps its routes; a bare ``session.put`` recomputes them
    on every call, at a cost that grows with the subscriptions the session knows)."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.session, self.keys = session, keys
        self.publishers: dict[str, zenoh.Publisher] = {}
        self.lock = threading.Lock()

    def put(self, state: State, payload: bytes) -> None:
        key = self.keys.state_of(state)
        with self.lock:
            pub = self.publishers.get(state.drone)
            if pub is None or str(pub.key_expr) != key:
                if pub is not None:
                    pub.undeclare()
                pub = self.publishers[state.drone] = self.session.declare_publisher(key)
            pub.put(payload)


# Batches of 64 KB a link may queue for sending at the data priority (Zenoh's default: 2, its most: 16).
# Without shared memory a tick's burst from the states' source is the whole of its 50 Nearby messages
# and 50 states, ~300 KB at 50 agents: with 2 batches the rest was dropped (25-32 ticks of states
# missing from the record per 30 s flight). Lazily allocated: only a burst uses them.
TX_DATA_BATCHES = 16


# s between the switches of a process's GIL (Python's default: 0.005). A message's handler runs on a
# Python thread, which waits for the GIL behind the process's others, up to 5 ms a turn. In the recorder
# (the checkpoint building the trajectory, telemetry, the view) that wait was read as latency the control
# loop never had: at 50 agents in 5 slots, p99 89 -> 33 ms (docs/nmpc.md, "Slots"). ``prompt_arrivals()``
# sets it in the recording process. Not in the simulator: its main thread sleeps between its slots (its
# setpoints' handler waited 0.24 ms median, 2.2 ms p99 longer than the recorder's at 10 agents in 5 slots),
# and in a tick's burst the switches could hold back its relay, which every agent waits for.
ARRIVAL_SWITCH_INTERVAL = 0.0005


def prompt_arrivals() -> None:
    """Make this process's Python threads switch the GIL every ``ARRIVAL_SWITCH_INTERVAL`` s: for the
    process that records a run (its arrivals are the loop's latency)."""
    sys.setswitchinterval(ARRIVAL_SWITCH_INTERVAL)


def _base_config() -> zenoh.Config:
    """What every session and router of ours sets, whatever its role: no multicast scouting (the
    endpoints are given) and no shared memory. With shared memory on, Zenoh carries messages of
    3 KB and more (a Nearby at 50 agents) through a 16 MB pool that each process maps, and from the
    first such message on, each process keeps watchdog threads and its ``net`` runtime on timers
    of about 20 wakeups a second each, traffic or not: in an agent at 10 Hz, four wakeups and 0.1 ms
    of CPU per control step (docs/nmpc.md, 2026-12-18, evening)."""
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", "false")
    conf.insert_json5("transport/link/tx/queue/size/data", str(TX_DATA_BATCHES))
    return conf


_SETS_SHARED_MEMORY = re.compile(r"""["']?shared_memory["']?\s*:\s*\{[^{}]*?["']?enabled["']?\s*:""")
_JSON5_COMMENT = re.compile(r"//[^\n]*|/\*.*?\*/", re.S)


def config_from_file(path: str | Path) -> zenoh.Config:
    """A user's Zenoh config file (``--zenoh-config``), as written, except that shared memory is off
    unless the file sets ``transport: { shared_memory: { enabled: ... } }`` itself (as in every other
    mode, ``_base_config``). Raises BusError naming the file, with Zenoh's whole message, when it
    cannot be read."""
    try:
        text = Path(path).read_text()
        conf = zenoh.Config.from_file(str(path))
    except (OSError, zenoh.ZError) as exc:
        why = str(exc).split(" at /")[0].strip() if isinstance(exc, zenoh.ZError) else exc.strerror or str(exc)
        raise BusError(f"cannot read the Zenoh config {path}: {why}") from None
    if not _SETS_SHARED_MEMORY.search(_JSON5_COMMENT.sub("", text)):
        conf.insert_json5("transport/shared_memory/enabled", "false")
    return conf


def router_config(listen: list[str], pki: str | None = None, access_control: dict | None = None,
                  connect: list[str] | None = None) -> zenoh.Config:
    """A Zenoh router listening on ``listen`` endpoints (no multicast scouting), joined to the
    routers at ``connect`` (a router per host); with ``pki``, on mutually authenticated TLS only,
    as identity ``router``, enforcing ``access_control``."""
    conf = _base_config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if pki is not None:
        from swarm_common.security import Pki

        conf.insert_json5("transport/link/protocols", '["tls"]')
        conf.insert_json5("transport/link/tls", json.dumps(Pki(Path(pki)).tls("router")))
    if access_control is not None:
        conf.insert_json5("access_control", json.dumps(access_control))
    return conf


# Kinds of rejection, as run.json's ``bad_reasons`` counts them.
MALFORMED = "malformed"  # not a valid message of the key's kind (bytes, schema, bounds)
WRONG_KEY = "wrong key"  # its drone, target, body or cell is not its key's
FAR_AHEAD = "tick far ahead"  # TickOrder: implausibly far ahead of the newest tick
HANDLER_ERROR = "handler error"  # the receiver failed on it (a bug, counted rather than fatal)
IMPLAUSIBLE = "implausible"  # beyond what a drone of this scenario can do (PhysicalBounds)
TOO_LARGE = "too large"  # a payload over MAX_PAYLOAD bytes: not even decoded
OTHER_KEYS = "(other keys)"  # where BadMessages counts past its MAX_KEYS distinct keys


TRAFFIC_FIELDS = ("messages_in", "bytes_in", "messages_out", "bytes_out")
COUNTER_WRAP = MAX_INT + 1  # traffic counters on the wire count modulo this


def counter_step(previous: int, current: int) -> int:
    """How far a wrapping counter went from ``previous`` to ``current``: across one wrap, or, when
    it went back by less than half the range, from 0 (its sender restarted)."""
    if current >= previous:
        return current - previous
    return current + COUNTER_WRAP - previous if previous - current > COUNTER_WRAP // 2 else current


class Traffic:
    """What this process took in from its decoding subscriptions and what it counted out: messages
    and payload bytes each way (per-host figures in the run record, docs/multi-machine.md)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.messages_in = self.bytes_in = self.messages_out = self.bytes_out = 0

    def took_in(self, size: int) -> None:
        with self.lock:
            self.messages_in += 1
            self.bytes_in += size

    def put_out(self, size: int) -> None:
        with self.lock:
            self.messages_out += 1
            self.bytes_out += size

    def counters(self) -> dict[str, int]:
        """messages_in, bytes_in, messages_out, bytes_out so far (the Telemetry fields), each
        wrapping at 2^31 as the wire's integers must (receivers add up the differences)."""
        with self.lock:
            values = (self.messages_in, self.bytes_in, self.messages_out, self.bytes_out)
        return dict(zip(TRAFFIC_FIELDS, (v % COUNTER_WRAP for v in values)))


TRAFFIC = Traffic()  # this process's: every subscription made with ``subscribe`` counts into it


class BadMessages:
    """Counts (and logs, rate-limited) messages dropped for breaking the contract: per key, and per
    key and kind of rejection (``TOO_LARGE``, ``MALFORMED``, ``WRONG_KEY``, ``IMPLAUSIBLE``, ``FAR_AHEAD``,
    ``HANDLER_ERROR``)."""

    def __init__(self, owner: str) -> None:
        self.owner = owner
        self.counts: Counter[str] = Counter()
        self.by_reason: dict[str, Counter[str]] = {}
        self.lock = threading.Lock()

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def reasons(self) -> dict[str, dict[str, int]]:
        """key -> kind of rejection -> count (for run.json)."""
        with self.lock:
            return {key: dict(kinds) for key, kinds in self.by_reason.items()}

    MAX_KEYS = 200  # distinct keys counted apart; a sender choosing keys cannot grow the record past it

    def add(self, key: str, reason: str, kind: str = MALFORMED) -> None:
        with self.lock:
            if key not in self.counts and len(self.counts) >= self.MAX_KEYS:
                key = OTHER_KEYS
            self.counts[key] += 1
            self.by_reason.setdefault(key, Counter())[kind] += 1
            n = self.counts[key]
        if n <= 3 or n % 100 == 0:
            log.warning("%s: dropped bad message #%d on %s: %s", self.owner, n, key, reason)


@dataclass(frozen=True)
class PhysicalBounds:
    """What a drone can physically do, as receivers check it: speeds up to ``speed``, accelerations
    up to ``acc``, and (when ``lo``/``hi`` are set) positions inside that box. Generous on purpose
    (a real drone overshoots its limits, a mocap velocity is noisy): it catches values no drone
    produces, not a forgery that looks like a flight."""

    speed: float
    acc: float
    lo: tuple[float, float, float] | None = None
    hi: tuple[float, float, float] | None = None
    dt: float | None = None  # the control period: a state's t lies within one period of tick x dt

    @classmethod
    def of_scenario(cls, scenario) -> "PhysicalBounds":
        """Three times the scenario's limits (plus 1; speeds: or a fall from 1 m above ``z_max``, if
        faster: a drone whose motors stopped), and the region grown by what a drone at ``v_max``
        covers in the mission's duration (z: not below 1 m under the ground)."""
        limits, region = scenario.limits, scenario.region
        reach = limits.v_max * scenario.mission.duration + 5.0
        fall = math.sqrt(2 * 9.81 * (region.z_max + 1.0))
        return cls(speed=max(3 * limits.v_max, fall) + 1.0, acc=3 * limits.a_max + 1.0,
                   lo=(region.x_min - reach, region.y_min - reach, -1.0),
                   hi=(region.x_max + reach, region.y_max + reach, region.z_max + reach), dt=scenario.mission.dt)

    @classmethod
    def of_limits(cls, v_max: float, a_max: float) -> "PhysicalBounds":
        """Speed and acceleration only (a fleet file's ``[flight]`` limits), no box."""
        return cls(speed=3 * v_max + 1.0, acc=3 * a_max + 1.0)

    def _where(self, pos: np.ndarray | list[float]) -> str | None:
        """Why a position (an array, or its list) is outside the reachable box, or None."""
        row = pos.tolist() if isinstance(pos, np.ndarray) else pos
        if self.lo is not None and not all(lo <= p <= hi for lo, p, hi in zip(self.lo, row, self.hi)):
            return f"position {np.round(np.asarray(pos, dtype=float), 2).tolist()} outside the reachable box"
        return None

    def violation(self, msg: Message) -> str | None:
        """Why ``msg`` is beyond what a drone can do, or None (kinds other than state, plan and
        setpoint always pass)."""
        if isinstance(msg, State):  # (per message, on the receiving thread: plain floats)
            if self.dt is not None and abs(msg.t - msg.tick * self.dt) > self.dt:
                return f"t {msg.t:.3g} s is not tick {msg.tick} x dt {self.dt:g} s"
            speed = math.hypot(*msg.vel.tolist())
            if speed > self.speed:
                return f"speed {speed:.1f} m/s above {self.speed:.1f}"
            return self._where(msg.pos)
        if isinstance(msg, PlanMsg):  # (plain Python over its rows: an agent checks a Nearby's few plans
            rows = msg.states.tolist()  # every step, and each numpy call costs it microseconds after its idle gap)
            if not rows:
                return None
            top = math.sqrt(max(r[3] * r[3] + r[4] * r[4] + r[5] * r[5] for r in rows))
            if top > self.speed:
                return f"plan speed {top:.1f} m/s above {self.speed:.1f}"
            for pos in (rows[0][:3], rows[-1][:3]):
                why = self._where(pos)
                if why:
                    return f"plan {why}"
            return None
        if isinstance(msg, Setpoint) and math.hypot(*msg.acc.tolist()) > self.acc:
            return f"acceleration {math.hypot(*msg.acc.tolist()):.1f} m/s^2 above {self.acc:.1f}"
        if isinstance(msg, Nearby):  # its own state, before its tick is believed; the receiver checks the rest
            why = self.violation(msg.states[0])
            return f"own state: {why}" if why else None
        return None


class TickOrder:
    """Which ticks of each stream (a message kind from one drone, or the clock) to believe.

    A tick behind its stream's newest is a replay or was reordered on the way ("old": dropped,
    unless ``keep_old``, for receivers that file messages by tick); the newest again is "same". A
    tick further ahead of the newest tick seen on any stream than ``slack`` ticks plus twice the
    time since then allows is forged or garbled ("far": dropped and counted as bad), so one forged
    far-future tick is never adopted and cannot shut out the real stream. A stream that keeps
    arriving where the order says it should not (``confirm`` advancing ticks in a row) is real: a
    restarted sender, a receiver that joined late, or the real sender after a forgery that got in.
    It is adopted from there. (So is a forger that keeps sending an advancing stream: on the plain
    bus nothing tells it from a sender; secure mode keeps it off the key, docs/security.md.)
    """

    def __init__(self, dt: float, keep_old: bool = False, slack: int = 20, confirm: int = 5,
                 clock: Callable[[], float] = time.monotonic, ceiling: Callable[[], int] | None = None,
                 follows: TickOrder | None = None) -> None:
        """``ceiling``: for the receiver that makes the ticks (the simulator), the newest tick that
        exists; one beyond it is forged, refused as "far" and never adopted. ``follows``: another
        order whose newest tick counts as this one's too (plans follow states: a plan as new as
        the newest state is plausible, however long no plan has come, as when the last neighbour
        went out of range a while ago, in a lockstep run faster than real time)."""
        self.dt, self.keep_old, self.slack, self.confirm, self.clock = dt, keep_old, slack, confirm, clock
        self.ceiling, self.follows = ceiling, follows
        self.newest: dict[str, int] = {}  # stream -> its newest tick accepted
        self.front = (0, clock())  # the newest tick accepted on any stream, and when
        self.rival: dict[tuple[str, str], tuple[int, int]] = {}  # (stream, verdict) -> (last, advances in a row)
        self.lock = threading.Lock()
        self.old = 0  # refused as behind their stream (replays, reordering)
        self.far = 0  # refused as implausibly far ahead

    def admit(self, stream: str, tick: int) -> str:
        """"new" (adopted), "same", or "old" / "far" (refused)."""
        now = self.clock()
        if self.ceiling is not None and tick > self.ceiling():
            with self.lock:
                self.far += 1
            return "far"
        with self.lock:
            newest = self.newest.get(stream)
            if newest == tick:
                return "same"
            if newest is not None and tick < newest:
                verdict = "old"
            else:
                front, when = self.front
                if self.follows is not None and self.follows.front[0] > front:
                    front, when = self.follows.front  # (a tuple, replaced whole: read without its lock)
                verdict = "new" if tick <= front + self.slack + 2 * (now - when) / self.dt else "far"
            if verdict != "new":
                rival = (stream, verdict)  # behind and ahead are told apart: replays do not mix with restarts
                last, run = self.rival.get(rival, (tick, 0))
                if 0 <= tick - last <= self.slack:
                    last, run = tick, run + (tick > last)
                elif run == 0:  # (one that fits neither is ignored: a stray between a rival's ticks)
                    last = tick
                self.rival[rival] = (last, run)
                if run < self.confirm:
                    self.far += verdict == "far"
                    self.old += verdict == "old"
                    return verdict
            self.newest[stream] = tick
            self.rival.pop((stream, "old"), None)
            self.rival.pop((stream, "far"), None)
            if tick > self.front[0]:
                self.front = (tick, now)
            return "new"

    def newest_tick(self, stream: str) -> int | None:
        with self.lock:
            return self.newest.get(stream)


@dataclass(frozen=True)
class Impairment:
    """Test harness for lossy links: drop a fraction of received messages, delay another.

    Parsed from ``drop=0.2,delayed=0.3,delay=0.1``: 20 % dropped, 30 % delivered 0.1 s late.
    """

    drop: float = 0.0
    delayed: float = 0.0
    delay: float = 0.0
    seed: int = 0

    @classmethod
    def parse(cls, text: str, seed: int = 0) -> "Impairment":
        values = {}
        for item in filter(None, text.split(",")):
            name, _, value = item.partition("=")
            if name not in ("drop", "delayed", "delay"):
                raise ValueError(f"impairment {text!r}: unknown {name!r}; use drop=, delayed=, delay=")
            try:
                values[name] = float(value)
            except ValueError:
                raise ValueError(f"impairment {text!r}: {name} needs a number") from None
        out = cls(seed=seed, **values)
        if not (0 <= out.drop <= 1 and 0 <= out.delayed <= 1 and out.drop + out.delayed <= 1
                and 0 <= out.delay <= 60):
            raise ValueError(f"impairment {text!r}: fractions in [0, 1] summing to at most 1, delay in [0, 60] s")
        return out

    def text(self) -> str:
        return f"drop={self.drop:g},delayed={self.delayed:g},delay={self.delay:g}"


class ImpairedLink:
    """Applies an ``Impairment`` to deliveries: drops, or hands them to one timer thread."""

    def __init__(self, impairment: Impairment) -> None:
        self.impairment = impairment
        self.rng = random.Random(impairment.seed)
        self.cond = threading.Condition()
        self.queue: list[tuple[float, int, Callable[[], None]]] = []
        self.counter = 0
        self.dropped = 0
        self.late = 0
        threading.Thread(target=self._deliver_late, daemon=True, name="impaired-link").start()

    def verdict(self) -> str:
        """What the link does to the next delivery: "drop", "late" or "now" (counted)."""
        with self.cond:
            draw = self.rng.random()
            if draw < self.impairment.drop:
                self.dropped += 1
                return "drop"
            if draw < self.impairment.drop + self.impairment.delayed:
                self.late += 1
                return "late"
        return "now"

    def later(self, deliver: Callable[[], None]) -> None:
        """``deliver()`` after the impairment's delay, on the link's timer thread."""
        with self.cond:
            self.counter += 1
            heapq.heappush(self.queue, (time.perf_counter() + self.impairment.delay, self.counter, deliver))
            self.cond.notify()

    def pass_on(self, deliver: Callable[[], None]) -> None:
        verdict = self.verdict()
        if verdict == "late":
            self.later(deliver)
        elif verdict == "now":
            deliver()

    def _deliver_late(self) -> None:
        while True:
            with self.cond:
                while not self.queue or self.queue[0][0] > time.perf_counter():
                    self.cond.wait(None if not self.queue else self.queue[0][0] - time.perf_counter())
                _, _, deliver = heapq.heappop(self.queue)
            deliver()


_KEPT_THREAD_STATES: set[int] = set()  # the Zenoh threads whose Python thread state is kept


def _keep_thread_state() -> None:
    """Keep the calling Zenoh thread's Python thread state for the life of the process.

    Each time a Zenoh (Rust) thread runs a Python callback, pyo3 takes the GIL with
    ``PyGILState_Ensure`` and gives it back with ``PyGILState_Release``: on a thread that Python
    did not start, that builds a thread state and tears it down again, with its 16 KB frame stack
    mapped and unmapped (py-spy and strace on an agent: one mmap/munmap pair per message). That
    is 60 to 100 us of CPU per callback on this machine (docs/nmpc.md, "The real-time loop").
    One ``PyGILState_Ensure`` never released keeps the thread state, and the release after each
    callback is then only a count down."""
    ident = threading.get_ident()
    if ident not in _KEPT_THREAD_STATES:
        _KEPT_THREAD_STATES.add(ident)
        ctypes.pythonapi.PyGILState_Ensure()


def on_zenoh_thread(handler: Callable[[zenoh.Sample], None]) -> zenoh.handlers.Callback:
    """``handler`` as a Zenoh callback run on the thread that received the sample.

    A plain Python callable would get a Python thread of its own (zenoh-python's default), which
    is not a daemon: a process whose session was never closed (an exception on the way out) then
    never exits, and its liveliness tokens never go. Handlers given this way must not block.
    """
    def kept(sample: zenoh.Sample) -> None:
        _keep_thread_state()
        handler(sample)

    return zenoh.handlers.Callback(kept, indirect=False)


def watch_liveliness(session: zenoh.Session, key: str, handler: Callable[[zenoh.Sample], None],
                     history: bool = False):
    """Liveliness tokens matching ``key``: ``handler(sample)`` on each arrival (PUT) and loss
    (DELETE), on Zenoh's thread; ``history`` also reports the tokens already there."""
    def guarded(sample: zenoh.Sample) -> None:
        try:
            handler(sample)
        except Exception:  # a handler bug must not kill Zenoh's thread
            log.exception("liveliness handler for %s", key)

    return session.liveliness().declare_subscriber(key, on_zenoh_thread(guarded), history=history)


class FlightWatch:
    """For a process that ``swarm fly`` starts and that would otherwise outlive a killed orchestrator
    (the mocap bridge, the emulator): ``on_over()``, once, when the flight is over with nobody left
    to say so, i.e. the orchestrator's and the radio bridge's liveliness tokens both seen, then both
    gone for ``grace`` s. While the radio bridge is up it may be landing the drones (with this
    process's states), so nothing ends; it ends itself once every drone is down."""

    ROLES = ("orchestrator", "radio")

    def __init__(self, session: zenoh.Session, keys: Keys, on_over: Callable[[], None], grace: float = 5.0) -> None:
        self.on_over, self.grace = on_over, grace
        self.lock = threading.Lock()
        self.up: dict[str, set[str]] = {role: set() for role in self.ROLES}
        self.seen: set[str] = set()
        self.empty_since: float | None = None
        self.over = threading.Event()
        self._subs = [watch_liveliness(session, keys.alive(role), lambda sample, role=role: self._on(role, sample),
                                       history=True) for role in self.ROLES]
        threading.Thread(target=self._watch, name="flight-watch", daemon=True).start()

    def _on(self, role: str, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.up[role].add(name)
                self.seen.add(role)
            else:
                self.up[role].discard(name)
            gone = self.seen == set(self.ROLES) and not any(self.up.values())
            self.empty_since = (self.empty_since or time.monotonic()) if gone else None

    def _watch(self) -> None:
        while not self.over.wait(0.2):
            with self.lock:
                since = self.empty_since
            if since is not None and time.monotonic() - since >= self.grace:
                self.over.set()
                log.warning("the flight's orchestrator and radio bridge have been gone for %.0f s: ending", self.grace)
                self.on_over()

    def close(self) -> None:
        self.over.set()
        for sub in self._subs:
            sub.undeclare()


def subscribe(
    session: zenoh.Session,
    key: str,
    kind: type[Message],
    handler: Callable[[Message, str], None],
    bad: BadMessages,
    drones: set[str] | None = None,
    impaired: ImpairedLink | None = None,
    spared: frozenset[str] = frozenset(),
    own_thread: bool = False,
    order: TickOrder | None = None,
    bounds: PhysicalBounds | None = None,
):
    """Subscribe to ``key``; decoded, validated messages go to ``handler(msg, key)``.

    The handler runs on the Zenoh thread that received the sample (an agent with a range holds
    dozens of subscriptions: a Python thread each would thrash a laptop); ``own_thread`` gives it
    a Python thread of its own instead, for a handler that may wait on a lock held for long.

    A message whose drone (target, body) is not the key it came on is dropped and counted.
    With ``order``, so is a message whose tick is far ahead of its stream's (``TickOrder``); one
    behind its stream's newest is dropped quietly, unless the order keeps old ones. With
    ``bounds``, a state, plan or setpoint beyond what a drone can do is dropped and counted.

    With ``impaired``, messages (except those about a drone in ``spared``) cross a lossy link.
    """

    def deliver(msg: Message, key_str: str) -> None:
        try:
            handler(msg, key_str)
        except Exception as exc:  # a handler bug must not kill the process; it is counted
            bad.add(key_str, f"handler error: {type(exc).__name__}: {exc}", HANDLER_ERROR)

    def on_sample(sample: zenoh.Sample) -> None:
        key_str = str(sample.key_expr)
        TRAFFIC.took_in(len(sample.payload))
        if len(sample.payload) > MAX_PAYLOAD:
            bad.add(key_str, f"{len(sample.payload)} bytes, over {MAX_PAYLOAD}", TOO_LARGE)
            return
        try:
            msg = decode(sample.payload.to_bytes(), kind, drones)
        except WireError as exc:
            bad.add(key_str, str(exc), MALFORMED)
            return
        wrong_key = key_mismatch(msg, key_str)
        if wrong_key:
            bad.add(key_str, wrong_key, WRONG_KEY)
            return
        if bounds is not None:
            why = bounds.violation(msg)
            if why:
                bad.add(key_str, why, IMPLAUSIBLE)
                return
        if order is not None:
            stream = f"{msg.kind}/{getattr(msg, 'drone', '')}"
            verdict = order.admit(stream, msg.tick)
            if verdict == "far":
                newest = order.ceiling() if order.ceiling is not None else order.front[0]
                bad.add(key_str, f"{msg.kind} tick {msg.tick} far ahead of the newest ({newest})", FAR_AHEAD)
                return
            if verdict == "old" and not order.keep_old:
                return
        if impaired is not None and getattr(msg, "drone", None) not in spared:
            impaired.pass_on(lambda: deliver(msg, key_str))
        else:
            deliver(msg, key_str)

    return session.declare_subscriber(key, zenoh.handlers.Callback(on_sample, indirect=True) if own_thread
                                      else on_zenoh_thread(on_sample))
