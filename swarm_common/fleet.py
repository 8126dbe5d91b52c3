"""``crazyflies.toml``: the drones of a real (or emulated) flight and how the radio bridge flies them.

One file, read by the radio bridge, the mocap bridge (rigid-body names) and the Crazyflie
emulator (which ports to answer on). Invalid files are refused, with the file, field and
rule named, before any radio is opened.

    [flight]
    takeoff_height = 1.0          # m, high-level commander take-off
    ...
    [[drone]]
    id = "cf1"                    # drone id on the bus (cf1, cf2, ...)
    uri = "radio://0/80/2M/E7E7E7E701"   # or udp://127.0.0.1:19850 for the emulator
    body = "cf1"                  # rigid-body name in the mocap system
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from swarm_common.schema import ConfigError, build, spec
from swarm_common.wire import DRONE_ID

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

EMULATOR_BASE_PORT = 19850  # cflib's udp:// convention: drone n answers on 19850 + n
_URI = re.compile(r"^(radio://\d+/\d+/(250K|1M|2M)(/[0-9A-Fa-f]{10})?|(udp|tcp)://[\w.\-]+:\d+|usb://\d+|debug://.*)$")


GEOFENCE_CEILING = 0.5  # m above z_max: with a geofence, a drone this high lands


@dataclass(frozen=True)
class Flight:
    """Flight settings shared by every drone (times in s, distances in m, rates in Hz)."""

    takeoff_height: float = spec(1.0, lo=0.2, hi=3.0, doc="high-level take-off height, m")
    takeoff_duration: float = spec(2.5, lo=0.5, hi=20.0, doc="s")
    land_height: float = spec(0.0, lo=0.0, hi=0.5, doc="landing target height, m")
    land_duration: float = spec(3.0, lo=0.5, hi=20.0, doc="s")
    pad_speed: float = spec(0.4, lo=0.1, hi=2.0, doc="speed to a landing pad (high-level go_to), m/s")
    pad_offset: float = spec(0.5, lo=0.0, hi=10.0, doc="swarm fly: landing pads this far past the arrival plane, m")
    pad_spacing: float = spec(0.5, lo=0.0, hi=5.0, doc="swarm fly: between pads, m; 0 lands each drone where it is")
    setpoint_rate: float = spec(20.0, lo=5.0, hi=100.0, doc="setpoints streamed to each drone, Hz")
    extpos_rate: float = spec(50.0, lo=5.0, hi=200.0, doc="mocap positions streamed to each drone, Hz")
    agent_timeout: float = spec(0.5, lo=0.05, hi=5.0, doc="no fresh setpoint this long: brake and hover")
    hover_timeout: float = spec(3.0, lo=0.5, hi=60.0, doc="hovering without an agent this long: land")
    mocap_timeout: float = spec(0.3, lo=0.05, hi=5.0, doc="no mocap position this long: land")
    connect_timeout: float = spec(10.0, lo=1.0, hi=120.0, doc="per-drone cflib connection, s")
    estimator_settle: float = spec(1.0, lo=0.0, hi=10.0, doc="mocap positions streamed after the estimator "
                                                           "reset before take-off, s")
    v_max: float = spec(1.0, lo=0.1, hi=5.0, doc="setpoint speed limit, m/s")
    a_max: float = spec(3.0, lo=0.1, hi=20.0, doc="setpoint acceleration limit, m/s^2")
    z_min: float = spec(0.2, lo=0.0, hi=10.0, doc="setpoints are clipped into [z_min, z_max], m")
    z_max: float = spec(2.5, lo=0.1, hi=10.0)
    geofence: tuple[float, ...] = spec([], doc="[x_min, x_max, y_min, y_max], m: a drone outside (or more than "
                                               "0.5 m above z_max) lands; [] none")

    def validate(self, where: str) -> None:
        if self.geofence and (len(self.geofence) != 4 or self.geofence[0] >= self.geofence[1]
                              or self.geofence[2] >= self.geofence[3]):
            raise ConfigError(f"{where}.geofence = {list(self.geofence)}: expected [x_min, x_max, y_min, y_max] "
                              "with min < max")
        if self.setpoint_rate > self.extpos_rate:
            raise ConfigError(f"{where}.setpoint_rate = {self.setpoint_rate}: at most extpos_rate = "
                              f"{self.extpos_rate} (the bridge's loop runs at extpos_rate)")
        if self.z_max <= self.z_min:
            raise ConfigError(f"{where}.z_max = {self.z_max}: must be above z_min = {self.z_min}")
        if not self.z_min <= self.takeoff_height <= self.z_max:
            raise ConfigError(f"{where}.takeoff_height = {self.takeoff_height}: must lie in "
                              f"[z_min, z_max] = [{self.z_min}, {self.z_max}]")

    def outside_geofence(self, pos) -> bool:
        """True for a position (x, y[, z]) outside the geofence, or more than ``GEOFENCE_CEILING`` above
        ``z_max`` (setpoints never ask for that: the drone is not following them); never without one."""
        if not self.geofence:
            return False
        x_min, x_max, y_min, y_max = self.geofence
        too_high = len(pos) > 2 and pos[2] > self.z_max + GEOFENCE_CEILING
        return too_high or not (x_min <= pos[0] <= x_max and y_min <= pos[1] <= y_max)


@dataclass(frozen=True)
class Drone:
    id: str = spec(doc="drone id on the bus, e.g. cf1")
    uri: str = spec(doc="cflib URI: radio://0/80/2M/E7E7E7E701, or udp://127.0.0.1:19850")
    body: str = spec("", doc="rigid-body name in the mocap system (default: the id)")

    def validate(self, where: str) -> None:
        if not DRONE_ID.fullmatch(self.id):
            raise ConfigError(f"{where}.id = {self.id!r}: ASCII letters, digits, - and _ only, starting with a "
                              "letter, and not \"all\" (the command target of every drone)")
        if not _URI.match(self.uri):
            raise ConfigError(f"{where}.uri = {self.uri!r}: not a cflib URI (radio://0/80/2M/E7E7E7E701, "
                              "udp://127.0.0.1:19850, usb://0)")
        if self.uri.startswith("radio://") and not 0 <= int(self.uri.split("/")[3]) <= 125:
            raise ConfigError(f"{where}.uri = {self.uri!r}: radio channel {int(self.uri.split('/')[3])} out of "
                              "range, allowed 0 to 125")
        if self.uri.startswith(("udp://", "tcp://")) and not 1 <= int(self.uri.rsplit(":", 1)[1]) <= 65535:
            raise ConfigError(f"{where}.uri = {self.uri!r}: port {int(self.uri.rsplit(':', 1)[1])} out of range, "
                              "allowed 1 to 65535")

    @property
    def rigid_body(self) -> str:
        return self.body or self.id

    @property
    def udp_port(self) -> int | None:
        """The port of a ``udp://host:port`` URI (the emulator's), else None."""
        return int(self.uri.rsplit(":", 1)[1]) if self.uri.startswith("udp://") else None


@dataclass(frozen=True)
class Crazyflies:
    flight: Flight
    drone: tuple[Drone, ...] = spec([], doc="one [[drone]] table per Crazyflie")

    def validate(self, where: str) -> None:
        if not self.drone:
            raise ConfigError(f"{where or '[top]'}: no [[drone]] tables; list at least one Crazyflie")
        for attr in ("id", "uri", "rigid_body"):
            values = [getattr(d, attr) for d in self.drone]
            dup = sorted({v for v in values if values.count(v) > 1})
            if dup:
                raise ConfigError(f"drone.{attr}: duplicate value(s) {', '.join(dup)}")

    @property
    def ids(self) -> list[str]:
        return [d.id for d in self.drone]

    def by_id(self, drone: str) -> Drone:
        for d in self.drone:
            if d.id == drone:
                return d
        raise ConfigError(f"no drone {drone!r} in this file; it lists {', '.join(self.ids)}")


def load_crazyflies(path: str | Path) -> Crazyflies:
    """Read and validate a crazyflies file; ConfigError names the file and the field."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such crazyflies file")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    try:
        return build(Crazyflies, data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def emulator_crazyflies(n: int, flight: Flight | None = None, host: str = "127.0.0.1",
                        base_port: int = EMULATOR_BASE_PORT) -> Crazyflies:
    """n drones cf1..cfn on the emulator's UDP ports (base_port + i)."""
    drones = tuple(Drone(id=f"cf{i + 1}", uri=f"udp://{host}:{base_port + i}", body=f"cf{i + 1}") for i in range(n))
    return Crazyflies(flight=flight or Flight(), drone=drones)
