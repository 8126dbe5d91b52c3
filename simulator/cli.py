"""``swarm sim-bridge``: the simulated drones as a process on the bus."""

from __future__ import annotations

import argparse

from swarm_common.cli import (
    add_bus_args, add_scenario_args, at_least, bus_from_args, load_from_args, run_process, setup_logging,
)


def cmd_sim_bridge(args: argparse.Namespace) -> int:
    from simulator.bridge import SimBridge
    from swarm_common.world import make_world

    setup_logging()
    bridge = SimBridge(make_world(load_from_args(args), args.seed), bus_from_args(args, "sim"), args.swarm_id,
                       lockstep=not args.realtime, autostart=args.autostart, holds=set(args.hold_at))
    return run_process(bridge)


def add_cli(sub: argparse._SubParsersAction) -> None:
    """Register ``swarm sim-bridge``."""
    p = sub.add_parser("sim-bridge", help="simulated drones on the bus")
    add_scenario_args(p)
    p.add_argument("--lockstep", action="store_true", default=True,
                   help="wait each tick for every live controller's setpoint (default)")
    p.add_argument("--realtime", action="store_true", help="step every dt of wall time with the setpoints in")
    p.add_argument("--autostart", action="store_true", help="start without waiting for a start command")
    p.add_argument("--hold-at", type=at_least(0), action="append", default=[], metavar="TICK",
                   help="lockstep: stop before this tick until a resume command (the orchestrator's faults)")
    add_bus_args(p)
    p.set_defaults(func=cmd_sim_bridge)
