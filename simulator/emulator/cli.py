"""``swarm emulator``: emulated Crazyflies that the real cflib connects to over ``udp://`` (docs/emulator.md)."""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from pathlib import Path
from typing import Any

from simulator.emulator.config import (
    DEFAULT_PROTOCOL, PROTOCOL_RANGE, EmulatorConfig, build_config, parse_hide_mocap, parse_protocol_versions,
)
from simulator.emulator.emulator import Emulator
from simulator.crazyflow import CRAZYFLOW_DRONES, DEFAULT_CRAZYFLOW_DRONE
from simulator.emulator.plants import PHYSICS
from swarm_common.schema import ConfigError
from swarm_common.cli import add_bus_args, add_scenario_args, bus_from_args, load_from_args, setup_logging

log = logging.getLogger("swarm.emulator")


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
    return build_config(args.crazyflies, starts, swarm_id=args.swarm_id, bus=bus_from_args(args, "emulator"),
                        record=Path(args.record) if args.record else None,
                        hide_mocap=parse_hide_mocap(args.hide_mocap, {d.id: d.rigid_body for d in fleet.drone}),
                        mocap_rate=args.mocap_rate, physics=args.physics, crazyflow_drone=args.crazyflow_drone,
                        protocol_versions=parse_protocol_versions(args.protocol_version, ids))


def cmd_emulator(args: argparse.Namespace) -> int:

    setup_logging()
    emulator = Emulator(config_from_args(args))
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    watch = None
    try:
        emulator.start()
        if args.end_with_flight:
            from swarm_common.bus import FlightWatch

            watch = FlightWatch(emulator.session, emulator.keys, stop.set)
        while not stop.wait(0.5):
            if not all(thread.is_alive() for thread in emulator.threads):
                log.error("an emulator thread died; stopping")
                return 1
        return 0
    finally:
        if watch is not None:
            watch.close()
        emulator.close()
        for s, handler in previous.items():
            signal.signal(s, handler)


def add_cli(sub: argparse._SubParsersAction) -> None:
    """Register ``swarm emulator``."""

    p = sub.add_parser("emulator", help="emulated Crazyflies for cflib on udp://, poses on the bus as mocap")
    p.add_argument("--crazyflies", required=True, help="crazyflies.toml; every drone needs a udp://host:port URI")
    add_scenario_args(p, scenario_help="scenario name or TOML path whose start positions the drones take "
                                       "(default: none: --start, else a line along x)")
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
    add_physics_args(p)
    p.add_argument("--end-with-flight", action="store_true",
                   help="end once the flight's orchestrator and radio bridge are both gone (swarm fly --emulate sets it)")
    p.set_defaults(func=cmd_emulator)


def add_physics_args(p: argparse.ArgumentParser) -> None:
    """``--physics`` and ``--crazyflow-drone`` (swarm emulator, swarm fly --emulate)."""
    p.add_argument("--physics", choices=PHYSICS, default="point-mass",
                   help="what flies under the emulated firmware: point-mass (default, light) or crazyflow "
                        "(a Crazyflie 2.x model under the Mellinger controller; pip install -e '.[physics]')")
    p.add_argument("--crazyflow-drone", choices=CRAZYFLOW_DRONES, default=DEFAULT_CRAZYFLOW_DRONE,
                   help=f"with --physics crazyflow: the drone model (default {DEFAULT_CRAZYFLOW_DRONE})")
