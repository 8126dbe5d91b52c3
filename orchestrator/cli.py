"""The ``swarm`` command: one entry point, one subcommand per job (``swarm --help``)."""

from __future__ import annotations

import argparse
import os
import sys
from contextlib import contextmanager
from pathlib import Path

from swarm_common.cli import (
    add_bus_args, add_scenario_args, add_secure_args, add_solver_arg, at_least, bus_from_args, end_like_ctrl_c,
    end_with_launcher, load_from_args, lossy_output, positive_seconds, show_defaults, zenoh_endpoint,
)
from swarm_common.bus import ROUTED_FROM
from swarm_common.clock import clock_offset
from swarm_common.schema import ConfigError



def cmd_sim(args: argparse.Namespace) -> int:
    from agent.factory import check_kind, is_plugin, load_plugin
    from orchestrator.inprocess import run_inprocess
    from swarm_common.metrics import format_summary

    scenario = load_from_args(args)  # with --agents applied
    check_kind(args.controller)
    if is_plugin(args.controller):
        load_plugin(args.controller)  # a plug-in that cannot load is refused before anything flies
    print(f"flying {scenario.swarm.n_agents} drones through {scenario.name} "
          f"({args.controller}, {args.mode}, seed {args.seed if args.seed is not None else scenario.seed})",
          file=sys.stderr)
    title = f"{scenario.name} / {controller_title(args.controller, scenario)} / {args.mode}"
    with metrics_printed_if_unwritten(title):
        outcome = run_inprocess(scenario, args.controller, args.mode, args.seed, args.runs, progress=not args.quiet,
                                view=view_mode(args), web_port=args.web_port)
    print(format_summary(outcome.summary, title))
    print(f"  wall time        {outcome.wall_time:.1f} s")
    print_solve_times(outcome.run_dir, args.controller, scenario)
    print_run_record(outcome.run_dir, outcome.view)
    return 0


def cmd_metrics(args: argparse.Namespace) -> int:
    from swarm_common.metrics import format_summary
    from orchestrator.recorder import hosts_table
    from swarm_common.runrecord import load_run, recompute_metrics, to_json

    summary = recompute_metrics(args.run)
    if args.json:
        print(to_json(summary.to_dict()))
    else:
        print(format_summary(summary, str(args.run)))
        hosts = hosts_table(load_run(args.run).info)
        if hosts:
            print(hosts)
    return 0


def cmd_scenario(args: argparse.Namespace) -> int:
    from swarm_common.scenario import list_scenarios, load_scenario
    from swarm_common.world import make_world

    if args.action == "list":
        names = list_scenarios()
        width = max(map(len, names), default=0)
        for name in names:
            print(f"{name:<{width}}  {load_scenario(name).description}")
        return 0
    if not args.name:
        raise ConfigError("name a scenario, e.g. `swarm scenario show forest-c`")
    scenario = load_scenario(args.name, args.overlay)
    world = make_world(scenario, args.seed)
    if args.action == "show":
        if args.resolved:
            print(world.resolved_scenario().to_toml())
            return 0
        print(scenario.to_toml())
        print(f"# seed {world.seed}: {len(world.obstacles)} cylinders, start positions:")
        for row in world.start:
            print(f"#   [{row[0]:.2f}, {row[1]:.2f}, {row[2]:.2f}]")
        return 0
    from orchestrator.view.render import render_world

    out = render_world(world, args.output or f"{scenario.name}-s{world.seed}.png")
    print(f"wrote {out}")
    return 0


@contextmanager
def metrics_printed_if_unwritten(title: str):
    """A flight whose record cannot be written (full disk, no permission) still prints its metrics,
    then the one error (``main`` prints it)."""
    from swarm_common.metrics import format_summary
    from swarm_common.runrecord import RecordNotWritten

    try:
        yield
    except RecordNotWritten as exc:
        print(format_summary(exc.summary, title))
        raise


def lockstep_verdict(info: dict) -> str:
    """Whether a lockstep run is what its seed alone decides (docs/architecture.md, "Lockstep clock")."""
    missed = [e for e in info.get("events", []) if e.get("what") == "deadline-missed"]
    gaps = info.get("missing_ticks") or []
    if not missed and not gaps:
        return "reproducible: no deadline missed, no tick missing from the record"
    parts = []
    if missed:
        parts.append(f"{len(missed)} deadline(s) missed, the first at t = {missed[0]['t']:.1f} s (from there on the "
                     "run depends on the scheduling)")
    if gaps:
        parts.append(f"{len(gaps)} tick(s) missing from the record")
    return "; ".join(parts)


def controller_title(controller: str, scenario) -> str:
    """The controller as a run's title names it: the NMPC with its solver."""
    return f"nmpc ({scenario.nmpc.solver})" if controller == "nmpc" else controller


def print_solve_times(run_dir: Path | None, controller: str, scenario) -> None:
    """The NMPC's solve times from the run record (per control step, over every drone)."""
    if run_dir is None or controller != "nmpc":
        return
    from swarm_common.runrecord import load_run

    stats = load_run(run_dir).info.get("solve_time_s") or {}
    if stats.get("median") is not None:
        print(f"  solve time       median {stats['median'] * 1e3:.2f} ms, p99 {stats['p99'] * 1e3:.2f} ms per control "
              f"step ({scenario.nmpc.solver})")


def print_run_record(run_dir: Path | None, view=None) -> None:
    """Where the run record is and its Rerun recording, if one was written (and how to watch it);
    then a web viewer still serving (``view``) serves until Ctrl-C, saying so."""
    from orchestrator.view.rerun_view import finish_view

    if run_dir is not None:
        print(f"run record: {run_dir}")
        if (run_dir / "run.rrd").is_file():
            print(f"rerun recording: {run_dir / 'run.rrd'} (replay: swarm view {run_dir}; "
                  f"in a browser: swarm view {run_dir} --view web)", flush=True)
    finish_view(view, done="the flight is over (its metrics and record above)")


def view_mode(args: argparse.Namespace) -> str:
    """``--view`` as given, else live with a display and file without (orchestrator/view/rerun_view.py)."""
    from orchestrator.view.rerun_view import default_view_mode

    return args.view or default_view_mode()


def routed_run(args: argparse.Namespace, n_agents: int) -> bool:
    """Whether ``swarm run`` makes every process a client of its own loopback router: asked
    (``--router``), or from ``ROUTED_FROM`` agents on unless ``--peers`` or the bus is the user's
    (a config file, routers to join, secure mode, agents elsewhere)."""
    users_bus = args.zenoh_config or args.connect or args.secure or args.external
    return args.router or (not args.peers and not users_bus and n_agents >= ROUTED_FROM)


def recorded_after(args: argparse.Namespace, n_agents: int) -> bool:
    """Whether ``swarm run`` writes run.rrd after the flight rather than as it flies: a real-time
    run from ``ROUTED_FROM`` agents whose view is the headless default (file). Logging every
    message to Rerun as it arrives cost a 30-agent flight 2384 of 7950 deadlines, against about
    100 without (docs/nmpc.md); the recording built from the run record is the one ``swarm view``
    builds."""
    return args.realtime and args.view is None and view_mode(args) == "file" and n_agents >= ROUTED_FROM


def cmd_run(args: argparse.Namespace) -> int:
    from orchestrator.distributed import Fault, run_distributed
    from orchestrator.recorder import hosts_table
    from swarm_common.runrecord import load_run
    from swarm_common.bus import BusConfig, free_port
    from swarm_common.metrics import format_summary

    scenario = load_from_args(args)  # with --agents applied
    if args.peers and args.secure:
        print("swarm run: --peers and --secure do not combine: secure mode runs every process through one router "
              "(docs/security.md)", file=sys.stderr)
        return 2
    end_like_ctrl_c(also_sigint=True)
    bus = None
    routed = routed_run(args, scenario.swarm.n_agents)
    if routed and not args.router:
        print(f"{scenario.swarm.n_agents} agents: every process a client of one router on loopback (a peer pays for "
              f"every other; docs/nmpc.md); --peers keeps peers", flush=True)
    if args.zenoh_config or args.connect or args.secure or routed:
        bus = BusConfig(hub_port=free_port(), config_file=args.zenoh_config, connect=tuple(args.connect),
                        pki=args.pki if args.secure else None, routed=routed)
    title = f"{scenario.name} / {controller_title(args.controller, scenario)} / {args.mode} (distributed)"
    after = recorded_after(args, scenario.swarm.n_agents)
    if after:
        print(f"{scenario.swarm.n_agents} agents in real time: the Rerun recording is written after the flight "
              f"(--view file records as it flies)", flush=True)
    with metrics_printed_if_unwritten(title):
        outcome = run_distributed(scenario, args.mode, args.controller, args.seed, lockstep=not args.realtime,
                                  runs_root=args.runs, faults=[Fault.parse(f) for f in args.fault], bus=bus,
                                  impair=args.impair, external=args.external, swarm_id=args.swarm_id,
                                  view="none" if after else view_mode(args), web_port=args.web_port)
    if after:
        from orchestrator.view.rerun_view import build_recording

        try:
            sink = build_recording(outcome.run_dir, "file")
            if sink is not None:
                sink.close()
        except Exception as exc:  # the flight and its record stand; only the recording is missing
            print(f"could not write run.rrd ({type(exc).__name__}: {exc}); `swarm view {outcome.run_dir}` builds it",
                  file=sys.stderr)
    print(format_summary(outcome.summary, title))
    for event in outcome.events:
        print(f"  event t={event['t']:.1f} s  {event['source']}: {event['what']} {event['drone']}")
    print(f"  wall time        {outcome.wall_time:.1f} s")
    info = load_run(outcome.run_dir).info
    if not args.realtime:
        print(f"  lockstep         {lockstep_verdict(info)}")
    else:
        print(f"  real time        {loop_line(info.get('loop_latency', {}))}")
    print_solve_times(outcome.run_dir, args.controller, scenario)
    hosts = hosts_table(info)
    if hosts:
        print(hosts)
    print_run_record(outcome.run_dir, outcome.view)
    return 0


def loop_line(loop: dict) -> str:
    """A real-time run's loop, in words: the control steps whose setpoint missed the period, and
    the state-to-setpoint latency (run.json ``loop_latency``)."""
    missed = f"{loop.get('missed', 0)} of {loop.get('steps', 0)} control steps missed their period"
    if "median_ms" not in loop:
        return missed
    line = (f"{missed}; state to setpoint at the recorder median {loop['median_ms']:.1f} ms, p99 "
            f"{loop['p99_ms']:.1f} ms, max {loop['max_ms']:.1f} ms")
    split = loop.get("split")
    if split:  # (the controllers on the recorder's host)
        line += (f" (medians: {split['to_setpoint_ms']['median']:.1f} ms to the setpoint's put, "
                 f"{split['to_recorder_ms']['median']:.1f} ms on to the recorder)")
    return line


def cmd_fly(args: argparse.Namespace) -> int:
    from orchestrator.distributed import Fault
    from orchestrator.fly import run_fly
    from swarm_common.metrics import format_summary

    scenario = load_from_args(args)
    end_like_ctrl_c(also_sigint=False)
    title = f"{scenario.name} / fly{' (emulated)' if args.emulate else ''} / nmpc ({scenario.nmpc.solver})"
    with metrics_printed_if_unwritten(title):
        outcome = run_fly(args.crazyflies, scenario, args.seed, emulate=args.emulate, mocap_source=args.mocap,
                          mocap_host=args.mocap_host, runs_root=args.runs, faults=[Fault.parse(f) for f in args.fault],
                          hide_mocap=args.hide_mocap, emergency_at=args.emergency_at,
                          bus=bus_from_args(args, "orchestrator"), swarm_id=args.swarm_id, view=view_mode(args),
                          web_port=args.web_port, physics=args.physics)
    print(format_summary(outcome.summary, title))
    crashed = {e.get("drone") for e in outcome.events if e.get("source") == "emulator" and e.get("what") == "crashed"}
    for drone, phase in sorted(outcome.phases.items()):  # the radio bridge's view; the emulator knows crashes
        print(f"  {drone}: {phase}" + ("  (CRASHED in the emulator: emulator.jsonl says how)" if drone in crashed else ""))
    print(f"  wall time        {outcome.wall_time:.1f} s")
    print_run_record(outcome.run_dir, outcome.view)
    return 0


COMMAND_ROLES = {  # `swarm --help` lists the commands by what they are for
    "fly in simulation and compare": ("sim", "run", "compare", "sweep", "experiment", "tune-pf", "bench"),
    "fly Crazyflies (`swarm radio stop`: the emergency stop, from any terminal)": ("fly", "radio", "mocap", "emulator"),
    "look at a run": ("view", "metrics", "scenario"),
    "processes of a flight that `run` starts (by hand on other machines, docs/multi-machine.md)":
        ("agent", "central", "sim-bridge", "router"),
    "secure mode (docs/security.md)": ("pki",),
}


def commands_by_role() -> str:
    return "commands by role:\n" + "\n".join(f"  {role}:\n    {', '.join(names)}" for role, names in COMMAND_ROLES.items())


def build_parser() -> argparse.ArgumentParser:
    from orchestrator.view.rerun_view import add_view_arg
    from simulator.emulator.plants import PHYSICS
    from swarm_common.scenario import PLANTS

    parser = argparse.ArgumentParser(prog="swarm", description="Predictive Swarm: NMPC aerial swarms.",
                                     epilog=commands_by_role(), formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("sim", help="fly a swarm in-process in simulation and write a run record")
    add_scenario_args(p)
    p.add_argument("--controller", default="nmpc", metavar="pf|nmpc|MODULE:FACTORY|FILE.py:FACTORY",
                   help="pf, nmpc (default), or a plug-in controller (examples/custom_controller.py)")
    p.add_argument("--mode", choices=("decentralized", "centralized"), default="decentralized",
                   help="one controller per drone (default), or the paper's centralized NMPC")
    p.add_argument("--agents", type=at_least(1), default=None,
                   help="override swarm.n_agents (default: the scenario's); with a communication range the start "
                        "box widens in proportion (the density kept)")
    p.add_argument("--plant", choices=PLANTS, default=None,
                   help="override realism.plant: double-integrator (the NMPC's own model) or crazyflow "
                        "(Crazyflie 2.x models fed full-state setpoints as the radio bridge feeds real ones) "
                        "(default: the scenario's, double-integrator unless it says otherwise)")
    add_solver_arg(p)
    p.add_argument("--runs", default="runs", help="folder for run records (default: runs)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    add_view_arg(p)
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("metrics", help="recompute the metrics of a recorded run from its files")
    p.add_argument("run", type=Path, help="run record folder, e.g. runs/<id>")
    p.add_argument("--json", action="store_true", help="the metrics as JSON")
    p.set_defaults(func=cmd_metrics)

    p = sub.add_parser("scenario", help="list, show or render scenarios")
    p.add_argument("action", choices=("list", "show", "render"),
                   help="list: every shipped scenario; show: one as text (--resolved: its world as TOML); render: a PNG")
    p.add_argument("name", nargs="?", help="scenario name or TOML path")
    p.add_argument("--seed", type=at_least(0), default=None, help="world seed (default: the scenario's)")
    p.add_argument("--overlay", action="append", default=[], help="TOML overlay merged onto it")
    p.add_argument("--resolved", action="store_true", help="show: print the resolved world as TOML")
    p.add_argument("-o", "--output", help="render: output PNG path (default: <name>-s<seed>.png in the current folder)")
    p.set_defaults(func=cmd_scenario)

    p = sub.add_parser("run", help="fly with one process per drone (or the central solver) over Zenoh")
    add_scenario_args(p)
    p.add_argument("--controller", default="nmpc", metavar="pf|nmpc|MODULE:FACTORY|FILE.py:FACTORY",
                   help="each agent's controller: pf, nmpc (default), or a plug-in (examples/custom_controller.py)")
    p.add_argument("--mode", choices=("decentralized", "centralized"), default="decentralized",
                   help="one agent per drone (default), or the paper's centralized NMPC as one process")
    clock = p.add_mutually_exclusive_group()
    clock.add_argument("--lockstep", action="store_true", default=True, help="reproducible clock (default)")
    clock.add_argument("--realtime", action="store_true", help="wall clock, agents asynchronous")
    p.add_argument("--agents", type=at_least(1), default=None,
                   help="override swarm.n_agents (default: the scenario's); with a communication range the start "
                        "box widens in proportion (the density kept)")
    p.add_argument("--plant", choices=PLANTS, default=None,
                   help="override realism.plant: double-integrator (the NMPC's own model) or crazyflow "
                        "(Crazyflie 2.x models fed full-state setpoints as the radio bridge feeds real ones) "
                        "(default: the scenario's, double-integrator unless it says otherwise)")
    add_solver_arg(p)
    p.add_argument("--runs", default="runs", help="folder for run records (default: runs)")
    p.add_argument("--fault", action="append", default=[], metavar="ACTION:DRONE@SECONDS[+SECONDS]",
                   help="inject kill:cf2@3.0, freeze:cf2@3.0 or freeze:cf2@5+3 (resumes 3 s later); lockstep: at "
                        "that exact tick (repeatable)")
    p.add_argument("--impair", default=None, help="lossy neighbour links for every agent, e.g. drop=0.2,delayed=0.3,delay=0.1")
    p.add_argument("--external", action="append", default=[],
                   help="a drone whose agent runs elsewhere (another machine): not spawned, waited for")
    p.add_argument("--swarm-id", default=None, help="key prefix swarm/<id>/... (default: a fresh one)")
    p.add_argument("--zenoh-config", default=None, help="a Zenoh config file for every process of the run")
    p.add_argument("--connect", action="append", default=[], type=zenoh_endpoint,
                   help="routers to join, e.g. tcp/10.0.0.1:7447 (every process of the run; docs/multi-machine.md)")
    routing = p.add_mutually_exclusive_group()
    routing.add_argument("--router", action="store_true",
                         help=f"every process a client of one router that the run starts on loopback, not a peer of "
                              f"every other (default: peers below {ROUTED_FROM} agents, this from {ROUTED_FROM} on): "
                              "cheaper for large swarms (docs/nmpc.md, \"The real-time loop\")")
    routing.add_argument("--peers", action="store_true",
                         help=f"peers of each other even from {ROUTED_FROM} agents on (default: a router from there)")
    add_secure_args(p)
    add_view_arg(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("fly", help="fly Crazyflies (or the emulator's) from take-off to landing")
    add_scenario_args(p)
    add_solver_arg(p)
    p.add_argument("--crazyflies", default="config/crazyflies.toml", help="drones, URIs and flight settings")
    p.add_argument("--emulate", action="store_true", help="start the Crazyflie emulator (no hardware)")
    p.add_argument("--mocap", default="optitrack", help="mocap source: optitrack, vicon, qualisys, vrpn, mock "
                                                         "(with --emulate: the emulator)")
    p.add_argument("--mocap-host", default="localhost", help="mocap server address")
    p.add_argument("--runs", default="runs", help="folder for run records (default: runs)")
    p.add_argument("--fault", action="append", default=[], metavar="ACTION:DRONE@SECONDS[+SECONDS]",
                   help="test: kill:cf2@3.0, freeze:cf2@3.0 or freeze:cf2@5+3 (s after hand-over)")
    p.add_argument("--hide-mocap", action="append", default=[], help="test (--emulate): cf2@3.0 hides that body")
    p.add_argument("--emergency-at", type=positive_seconds, default=None, help="test: emergency stop at t s after hand-over")
    p.add_argument("--physics", choices=PHYSICS, default="point-mass",
                   help="with --emulate: what flies under the emulated firmware, point-mass (default) or crazyflow "
                        "(a Crazyflie 2.x model under the Mellinger controller; pip install -e '.[physics]')")
    add_bus_args(p)  # fixed defaults, so that `swarm radio stop` from another terminal reaches this flight
    add_view_arg(p)
    p.set_defaults(func=cmd_fly)

    # The processes' own subcommands, each registered by the package that owns the process, then
    # the others. Imported here, not at the top: `swarm radio stop` (the emergency stop) builds
    # only its own parser, so that it acts without loading the rest.
    from agent import cli as agent_cli
    from mocap_bridge import cli as mocap_cli
    from orchestrator import router
    from orchestrator.experiments import cli as experiments_cli
    from orchestrator.view import rerun_view
    from radio_bridge import cli as radio_cli
    from simulator import cli as simulator_cli
    from simulator.emulator import cli as emulator_cli

    for module in (agent_cli, simulator_cli, emulator_cli, mocap_cli, radio_cli, router, experiments_cli, rerun_view):
        module.add_cli(sub)
    return show_defaults(parser)


def radio_command_parser() -> argparse.ArgumentParser:
    """``swarm radio <command>`` alone: the emergency stop must not wait for every other import."""
    from radio_bridge import cli as radio_cli

    parser = argparse.ArgumentParser(prog="swarm")
    radio_cli.add_cli(parser.add_subparsers(dest="command", required=True))
    return show_defaults(parser)


def main(argv: list[str] | None = None) -> int:
    from radio_bridge.cli import ACTIONS

    argv = sys.argv[1:] if argv is None else argv
    end_with_launcher()
    quick = len(argv) > 1 and argv[0] == "radio" and argv[1] in ACTIONS and argv[1] != "run"
    args = (radio_command_parser() if quick else build_parser()).parse_args(argv)
    lossy_output("" if quick else args.command)  # a full disk under logs/ loses log lines, never the process
    args.argv = argv[1:]  # after the subcommand (swarm agent passes it on to one process per drone)
    try:
        clock_offset()  # a bad SWARM_CLOCK_OFFSET is refused before anything starts
        return args.func(args)
    except BrokenPipeError:  # `swarm ... | head`: the reader has what it wanted; quiet, as Unix tools are
        sys.stderr.flush()
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # (no second error at exit's flush)
        return 141
    except (ConfigError, OSError, ValueError, TimeoutError, RuntimeError) as exc:  # world errors are ConfigErrors
        # RuntimeError covers swarm_common.bus.BusError (a Zenoh session that cannot open)
        print(f"swarm {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"swarm {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
