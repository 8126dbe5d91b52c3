"""``swarm mocap``: run the mocap bridge (registered by ``orchestrator/cli.py``)."""

from __future__ import annotations

import argparse
import signal

from mocap_bridge.sources import SOURCES
from swarm_common.cli import add_bus_args, bus_from_args, setup_logging


def add_cli(sub: argparse._SubParsersAction) -> None:
    """Add the ``mocap`` subcommand to the ``swarm`` parser."""
    p = sub.add_parser("mocap", help="motion-capture frames in, drone State messages out (docs/mocap.md)",
                       description="Publish each drone's position and filtered velocity from a motion-capture "
                                   "system or from Pose messages on the bus.")
    p.add_argument("--source", choices=SOURCES, default="bus",
                   help="bus: Pose messages on swarm/<id>/mocap/*; otherwise a motioncapture system type")
    p.add_argument("--host", default="localhost", help="motion-capture server (motioncapture sources)")
    p.add_argument("--mocap-option", action="append", default=[], metavar="KEY=VALUE",
                   help='extra motioncapture.connect setting, e.g. rigid_bodies="cf1(0,0,1,1,0,0,0)" for mock')
    p.add_argument("--crazyflies", default=None, metavar="FILE",
                   help="crazyflies.toml: maps each [[drone]]'s body (rigid-body name) to its id")
    p.add_argument("--body", action="append", default=[], metavar="NAME=DRONE",
                   help="map rigid body NAME to drone id DRONE (repeatable; overrides the file)")
    p.add_argument("--rate", type=float, default=10.0, help="State messages per drone per second (default 10)")
    p.add_argument("--dt", type=float, default=0.1, help="control period for the tick count, s (default 0.1)")
    p.add_argument("--max-speed", type=float, default=5.0, metavar="M/S",
                   help="reject frames implying a faster jump (default 5)")
    p.add_argument("--reinit-after", type=int, default=5,
                   help="consecutive agreeing outliers after which the track restarts there (default 5)")
    p.add_argument("--timeout", type=float, default=0.3, help="body unseen this long is lost, s (default 0.3)")
    p.add_argument("--cutoff", type=float, default=5.0, metavar="HZ", help="velocity low-pass cutoff (default 5)")
    p.add_argument("--comm-radius", type=float, default=None, metavar="M",
                   help="the scenario's communication range: send each agent the states and plans of the drones "
                        "within it, one Nearby message per step (default: none; agents then hear every drone)")
    p.add_argument("--neighbours", type=int, default=3, metavar="K",
                   help="with --comm-radius: the K nearest a controller chooses, whose plans a message must hold "
                        "(default 3)")
    p.add_argument("--end-with-flight", action="store_true",
                   help="end once the flight's orchestrator and radio bridge are both gone (swarm fly sets it: a "
                        "killed orchestrator leaves nothing behind once the radio bridge has landed every drone)")
    add_bus_args(p)
    p.set_defaults(func=cmd_mocap)


def _options(flags: list[str]) -> list[tuple[str, str]]:
    from swarm_common.schema import ConfigError

    out = []
    for flag in flags:
        key, sep, value = flag.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--mocap-option {flag!r}: expected KEY=VALUE")
        out.append((key.strip(), value))
    return out


def config_from_args(args: argparse.Namespace):
    """The ``MocapConfig`` the command line describes (validated)."""
    from mocap_bridge.bridge import MocapConfig, body_map
    from swarm_common.schema import build

    return build(MocapConfig, {
        "bodies": body_map(args.crazyflies, args.body), "source": args.source, "host": args.host,
        "options": _options(args.mocap_option), "rate": args.rate, "dt": args.dt,
        "comm_radius": args.comm_radius, "neighbours": args.neighbours,
        "filter": {"cutoff_hz": args.cutoff, "max_speed": args.max_speed, "reinit_after": args.reinit_after,
                   "timeout": args.timeout},
    }, "mocap")


class Terminated(Exception):
    """SIGTERM, raised in the main thread (a handler that took locks could deadlock there)."""


def _raise_terminated(signum: int, frame) -> None:
    raise Terminated()


def cmd_mocap(args: argparse.Namespace) -> int:
    """Run the bridge until SIGINT (exit code 130) or SIGTERM (0)."""
    from mocap_bridge.bridge import MocapBridge
    from swarm_common.bus import FlightWatch

    setup_logging()
    bridge = MocapBridge(config_from_args(args), bus_from_args(args, "mocap"), args.swarm_id)
    watch = FlightWatch(bridge.session, bridge.keys, bridge.stop) if args.end_with_flight else None
    try:
        # A vendor connect may block holding the GIL, where no Python handler can run: until the
        # source is open, SIGINT and SIGTERM end the process at once (peers see its token go).
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        bridge.open()
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, _raise_terminated)
        return bridge.run()
    except Terminated:
        return 0
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        if watch is not None:
            watch.close()
        bridge.close()
