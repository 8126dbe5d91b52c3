"""``swarm agent`` (one drone's brain) and ``swarm central`` (the centralized NMPC) as processes."""

from __future__ import annotations

import argparse

from swarm_common.cli import (
    add_bus_args, add_scenario_args, bus_from_args, load_from_args, run_process, setup_logging,
)


def cmd_agent(args: argparse.Namespace) -> int:
    from agent.factory import make_controller
    from agent.process import AgentProcess, Hearing
    from swarm_common.bus import PhysicalBounds
    from swarm_common.security import agent_identity
    from swarm_common.wire import drone_ids
    from swarm_common.world import make_world

    setup_logging()
    world = make_world(load_from_args(args))
    sc = world.scenario
    controller = make_controller(args.controller, sc, realtime=args.realtime)
    drones = drone_ids(sc.swarm.n_agents)
    impairment = None
    if args.impair:
        from swarm_common.bus import Impairment

        impairment = Impairment.parse(args.impair, seed=drones.index(args.drone) if args.drone in drones else 0)
    lockstep = not args.realtime
    proc = AgentProcess(args.drone, drones, controller, world.obstacles,
                        sc.swarm.neighbours, sc.nmpc.plan_timeout, bus_from_args(args, agent_identity(args.drone)), args.swarm_id,
                        lockstep=lockstep, impairment=impairment, hearing=Hearing.from_scenario(sc, lockstep),
                        starts=dict(zip(drones, world.start)), dt=sc.mission.dt,
                        bounds=PhysicalBounds.of_scenario(sc))
    return run_process(proc)


def cmd_central(args: argparse.Namespace) -> int:
    from agent.central_process import CentralProcess
    from swarm_common.wire import drone_ids
    from swarm_common.world import make_world

    setup_logging()
    world = make_world(load_from_args(args))
    proc = CentralProcess(world, drone_ids(world.scenario.swarm.n_agents), bus_from_args(args, "central"), args.swarm_id,
                          enforce_deadline=args.realtime)
    return run_process(proc)


def add_cli(sub: argparse._SubParsersAction) -> None:
    """Register ``swarm agent`` and ``swarm central``."""
    p = sub.add_parser("agent", help="one drone's agent process")
    add_scenario_args(p, seed=False)
    p.add_argument("--drone", required=True, help="drone id, e.g. cf3")
    p.add_argument("--controller", default="nmpc", metavar="pf|nmpc|MODULE:FACTORY|FILE.py:FACTORY",
                   help="pf, nmpc (default), or a plug-in controller (examples/custom_controller.py)")
    p.add_argument("--lockstep", action="store_true", default=True)
    p.add_argument("--realtime", action="store_true")
    p.add_argument("--impair", default=None, help="test harness: lossy neighbour links, e.g. drop=0.2,delayed=0.3,delay=0.1")
    add_bus_args(p)
    p.set_defaults(func=cmd_agent)

    p = sub.add_parser("central", help="the centralized NMPC as one process on the bus")
    add_scenario_args(p, seed=False)
    p.add_argument("--lockstep", action="store_true", default=True)
    p.add_argument("--realtime", action="store_true", help="reject solves over the time budget")
    add_bus_args(p)
    p.set_defaults(func=cmd_central)
