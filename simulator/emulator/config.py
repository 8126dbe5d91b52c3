"""What the emulator emulates: which drones, on which UDP ports, starting where, and its options."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarm_common.bus import BusConfig
from swarm_common.schema import ConfigError

DEFAULT_PROTOCOL = 12
PROTOCOL_RANGE = (4, 12)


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
    physics: str = "point-mass"  # plants.PHYSICS: what flies under the emulated firmware
    crazyflow_drone: str = "cf2x_L250"  # with physics crazyflow: its drone model (plants.CRAZYFLOW_DRONES)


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
