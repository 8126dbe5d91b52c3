"""``swarm radio``: run the radio bridge, or send it a command from any terminal.

    swarm radio --crazyflies crazyflies.toml          # the bridge (Ctrl-C or SIGTERM lands; Ctrl-C twice: motors off)
    swarm radio takeoff | start | land [--drone cf2]
    swarm radio stop                                   # EMERGENCY STOP: motors off at once
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time

from swarm_common.cli import add_bus_args, bus_from_args, setup_logging

ACTIONS = ("run", "takeoff", "start", "land", "stop")
# What each CLI action sends on the wire, and the phase the bridge acknowledges it with.
WIRE_COMMAND = {"takeoff": ("takeoff", "taking-off"), "start": ("start", "hovering"),
                "land": ("land", "landing"), "stop": ("emergency", "stopped")}


def add_cli(sub: argparse._SubParsersAction) -> None:
    """Register ``swarm radio``."""
    p = sub.add_parser("radio", help="radio bridge to Crazyflies (cflib), or a command to it: "
                                     "takeoff, start, land, stop (= emergency stop)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("action", nargs="?", choices=ACTIONS, default="run",
                   help="run (default): the bridge; takeoff, start, land: commands to it; stop: EMERGENCY STOP")
    p.add_argument("--crazyflies", default="config/crazyflies.toml", help="drones, URIs and flight settings")
    p.add_argument("--drone", default="all", help="command target (default: all)")
    p.add_argument("--scenario", default=None,
                   help="the bridge: the world flown (its cylinders); a landing pad whose way crosses one is "
                        "refused (default: none, and the ways to the pads are not checked: a warning says so)")
    p.add_argument("--timeout", type=float, default=3.0, help="commands: seconds to wait for acknowledgements")
    add_bus_args(p)
    p.set_defaults(func=cmd_radio)


def cmd_radio(args: argparse.Namespace) -> int:

    if args.action != "run":
        return send_command(bus_from_args(args, "operator"), args.swarm_id, args.action, args.drone, args.timeout)
    from radio_bridge.bridge import RadioBridge
    from swarm_common.fleet import load_crazyflies

    config = load_crazyflies(args.crazyflies)  # a bad file is refused before any radio opens
    obstacles, clearance = None, 0.0
    if args.scenario:  # the cylinders a flight to a landing pad must keep clear of
        from swarm_common.scenario import load_scenario
        from swarm_common.world import make_world

        world = make_world(load_scenario(args.scenario))
        obstacles, clearance = world.obstacles, 2 * world.scenario.swarm.drone_radius
    setup_logging()
    if obstacles is None:
        logging.getLogger("swarm.radio").warning(
            "no --scenario: the ways to the landing pads are not checked against the cylinders (give it the "
            "world flown, as swarm fly does)")
    bridge = RadioBridge(config, bus_from_args(args, "radio"), args.swarm_id, obstacles, clearance)
    interrupts = {"count": 0}

    def on_signal(signum: int, frame: object) -> None:  # sets events only: no radio I/O in a handler
        if signum == signal.SIGINT:
            interrupts["count"] += 1
        if interrupts["count"] >= 2:
            os.write(2, b"radio: EMERGENCY STOP\n")
            bridge.request_emergency()
        else:
            os.write(2, b"radio: landing every drone (Ctrl-C again: emergency stop)\n")
            bridge.request_stop()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    try:
        return bridge.run()
    finally:
        bridge.close()


LINK_ROUND = 1.2  # s: the radio bridge sends every drone's link statistics at least once a second


def send_command(bus, swarm_id: str, action: str, target: str, timeout: float) -> int:
    """Publish the command at once and again every 0.2 s until the bridge acknowledges it (its phase
    events) for the target, or for every drone it drives (learnt from its link statistics), or the
    timeout."""
    from swarm_common.bus import BadMessages, open_session, subscribe
    from swarm_common.wire import Command, Event, Keys, LinkStats, Sequencer, encode

    command, ack_phase = WIRE_COMMAND[action]
    keys = Keys(swarm_id)
    acked: dict[str, str] = {}
    driven: set[str] = set()  # the drones the bridge drives, from its link statistics
    changed = threading.Condition()

    def on_event(msg: Event, key: str) -> None:
        if msg.what.startswith(ack_phase) and (target in ("all", msg.drone)):
            with changed:
                acked[msg.drone] = msg.what
                changed.notify_all()

    first_link: float | None = None  # when the first link statistics came (monotonic)

    def on_link(msg: LinkStats, key: str) -> None:
        nonlocal first_link
        with changed:
            driven.add(msg.drone)
            first_link = time.monotonic() if first_link is None else first_link

    def done() -> bool:
        if target != "all":
            return target in acked
        # Every drone the bridge drives is known once a whole round of its link statistics came
        # (it sends them for all its drones at least every LINK_ROUND s): before that, a drone
        # whose statistics were not heard yet would be missed, and the stop reported as complete.
        heard_a_round = first_link is not None and time.monotonic() - first_link >= LINK_ROUND
        return heard_a_round and driven <= set(acked)

    session = open_session(bus)
    seq = Sequencer()
    bad = BadMessages("radio-cli")
    try:
        subs = [subscribe(session, keys.event("radio"), Event, on_event, bad),
                subscribe(session, keys.link(), LinkStats, on_link, bad)]
        end = time.monotonic() + timeout
        with changed:
            while True:
                session.put(keys.cmd(target), encode(seq.stamp(Command(target=target, command=command))))
                if changed.wait_for(done, min(0.2, max(0.0, end - time.monotonic()))) or time.monotonic() >= end:
                    break
        for sub in subs:
            sub.undeclare()
    finally:
        session.close()
    for drone, what in sorted(acked.items()):
        print(f"  {drone}: {what}")
    unanswered = sorted((driven if target == "all" else {target}) - set(acked)) if acked else []
    for drone in unanswered:
        print(f"  {drone}: no acknowledgement within {timeout:.0f} s", file=sys.stderr)
    if unanswered:
        return 1
    if not acked:
        hint = ("" if bus.secure else "; a flight in secure mode needs --secure (and its --pki)")
        print(f"swarm radio {action}: no acknowledgement within {timeout:.0f} s from a radio bridge on swarm "
              f"{swarm_id!r} (hub port {bus.hub_port}){hint}", file=sys.stderr)
        return 1
    return 0
