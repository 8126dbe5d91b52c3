"""``swarm agent`` (one drone's brain) and ``swarm central`` (the centralized NMPC) as processes."""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import threading
import time

from swarm_common.cli import (
    add_bus_args, add_scenario_args, bus_from_args, load_from_args, run_process, setup_logging,
)


def drones_named(values: list[str], fleet: list[str]) -> list[str]:
    """The drones of ``--drone cf2 --drone cf4`` or ``--drone cf2,cf4``, each in ``fleet`` and once."""
    named = [d.strip() for v in values for d in v.split(",") if d.strip()]
    unknown = [d for d in named if d not in fleet]
    if unknown or not named:
        raise ValueError(f"--drone {','.join(unknown) or '(none)'}: this swarm's drones are {', '.join(fleet)}")
    twice = sorted({d for d in named if named.count(d) > 1})
    if twice:
        raise ValueError(f"--drone {', '.join(twice)} named twice: one agent per drone")
    return named


def without_drone_args(argv: list[str]) -> list[str]:
    """``argv`` (after the subcommand) without its ``--drone`` options."""
    out, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg == "--drone":
            skip = True
        elif not arg.startswith("--drone="):
            out.append(arg)
    return out


INTERRUPTED = 130  # swarm's exit code after Ctrl-C


def _die_with_parent() -> None:
    """In a child, before exec: SIGTERM when the parent dies (Linux), so none is orphaned; and
    the signals the parent blocks while it spawns unblocked again (a mask is inherited)."""
    import ctypes

    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM, signal.SIGHUP, signal.SIGINT})

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def run_agents(drones: list[str], argv: list[str]) -> int:
    """One ``swarm agent`` process per drone (this host's share of the swarm, docs/multi-machine.md),
    until all have ended. SIGTERM, SIGHUP or SIGINT here is passed on to each; a child that ends
    with an error is reported at once, the others go on; each dies with this process. The worst
    exit code wins (a signal's as 128 + its number)."""
    rest = without_drone_args(argv)
    children: dict[str, subprocess.Popen] = {}
    stopping = []

    def pass_on(signum: int, frame) -> None:
        stopping.append(signum)
        for proc in children.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)  # (CasADi may swallow a SIGINT that lands in a solve)

    caught = {signal.SIGTERM, signal.SIGHUP, signal.SIGINT}
    for sig in caught:
        signal.signal(sig, pass_on)
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, caught)  # one arriving mid-spawn reaches every child
    try:
        for d in drones:
            children[d] = subprocess.Popen([sys.executable, "-m", "orchestrator.cli", "agent", "--drone", d, *rest],
                                           preexec_fn=_die_with_parent)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
    print(f"swarm agent: {len(children)} agents, one process each: "
          + ", ".join(f"{d} (pid {p.pid})" for d, p in children.items()), file=sys.stderr, flush=True)
    codes: dict[str, int] = {}
    while len(codes) < len(children):
        for d, proc in children.items():
            if d not in codes and proc.poll() is not None:
                codes[d] = proc.returncode if proc.returncode >= 0 else 128 - proc.returncode
                if stopping and codes[d] in (INTERRUPTED, 128 + signal.SIGTERM):
                    codes[d] = 0  # stopped as asked
                if codes[d] != 0 and len(codes) < len(children):
                    print(f"swarm agent: {d}'s agent ended (exit {codes[d]}); the others go on", file=sys.stderr,
                          flush=True)
        time.sleep(0.2)
    failed = {d: c for d, c in codes.items() if c != 0}
    if failed:
        print("swarm agent: ended with errors: " + ", ".join(f"{d} (exit {c})" for d, c in failed.items()),
              file=sys.stderr)
    return max(codes.values())


def cmd_agent(args: argparse.Namespace) -> int:
    from agent.factory import make_controller
    from agent.process import AgentProcess
    from swarm_common.bus import PhysicalBounds
    from swarm_common.security import agent_identity
    from swarm_common.wire import drone_ids
    from swarm_common.world import make_world

    setup_logging()
    world = make_world(load_from_args(args))
    sc = world.scenario
    named = drones_named(args.drone, drone_ids(sc.swarm.n_agents))
    if len(named) > 1:
        return run_agents(named, args.argv)
    args.drone = named[0]
    controller = make_controller(args.controller, sc, realtime=args.realtime)
    drones = drone_ids(sc.swarm.n_agents)
    impairment = None
    if args.impair:
        from swarm_common.bus import Impairment

        impairment = Impairment.parse(args.impair, seed=drones.index(args.drone) if args.drone in drones else 0)
    lockstep = not args.realtime
    proc = AgentProcess(args.drone, drones, controller, world.obstacles,
                        sc.swarm.neighbours, sc.nmpc.plan_timeout, bus_from_args(args, agent_identity(args.drone)), args.swarm_id,
                        lockstep=lockstep, impairment=impairment, comm_radius=sc.swarm.comm_radius, dt=sc.mission.dt,
                        bounds=PhysicalBounds.of_scenario(sc), world_id=world.fingerprint())
    stop_on_signals(proc)
    print(f"swarm agent {args.drone}: up on swarm {args.swarm_id} (world {world.fingerprint()}, "
          f"{'lockstep' if lockstep else 'real time'}); waiting for the run's start", file=sys.stderr, flush=True)
    code = run_process(proc)
    if proc.refused:
        print(f"swarm agent {args.drone}: refused the run's start: {proc.refused}", file=sys.stderr)
    return code


def stop_on_signals(proc) -> None:
    """SIGTERM, SIGINT and SIGHUP end the agent as the run's stop does: its loop ends, its session
    and token close (exit 0). A flag and a thread, not an exception: CasADi swallows an interrupt
    that lands in a solve, and a lock held at that moment must not be taken again."""
    def handler(signum: int, frame) -> None:
        threading.Thread(target=proc.stop, name="stop", daemon=True).start()

    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, handler)


def cmd_central(args: argparse.Namespace) -> int:
    from agent.central_process import CentralProcess
    from swarm_common.wire import drone_ids
    from swarm_common.world import make_world

    setup_logging()
    world = make_world(load_from_args(args))
    if args.realtime and world.scenario.mission.phases > 1:
        raise ValueError(f"mission.phases = {world.scenario.mission.phases} spreads the agents' steps over the period; "
                         "the centralized solve steps every drone at once: an overlay with [mission] phases = 1")
    proc = CentralProcess(world, drone_ids(world.scenario.swarm.n_agents), bus_from_args(args, "central"), args.swarm_id,
                          enforce_deadline=args.realtime)
    return run_process(proc)


def add_cli(sub: argparse._SubParsersAction) -> None:
    """Register ``swarm agent`` and ``swarm central``."""
    # No abbreviated options: several drones' agents are started with this command's own arguments.
    p = sub.add_parser("agent", help="one drone's agent process (or one each for several drones)", allow_abbrev=False)
    add_scenario_args(p, seed=False)
    p.add_argument("--drone", required=True, action="append",
                   help="drone id, e.g. cf3; several (cf2,cf4 or repeated): one agent process each")
    p.add_argument("--controller", default="nmpc", metavar="pf|nmpc|MODULE:FACTORY|FILE.py:FACTORY",
                   help="pf, nmpc (default), or a plug-in controller (examples/custom_controller.py)")
    p.add_argument("--lockstep", action="store_true", default=True, help="the simulator's ticks (default)")
    p.add_argument("--realtime", action="store_true", help="the wall clock: act on each new state")
    p.add_argument("--impair", default=None, help="test harness: lossy neighbour links, e.g. drop=0.2,delayed=0.3,delay=0.1")
    add_bus_args(p)
    p.set_defaults(func=cmd_agent)

    p = sub.add_parser("central", help="the centralized NMPC as one process on the bus")
    add_scenario_args(p, seed=False)
    p.add_argument("--lockstep", action="store_true", default=True, help="the simulator's ticks (default)")
    p.add_argument("--realtime", action="store_true", help="reject solves over the time budget")
    add_bus_args(p)
    p.set_defaults(func=cmd_central)
