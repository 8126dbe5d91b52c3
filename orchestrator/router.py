"""``swarm router`` (the bus between machines, and the gate of secure mode) and ``swarm pki``.

Plain: a Zenoh router on loopback unless told otherwise. Secure (``--secure``): it listens on
mutually authenticated TLS only and enforces the access control that ``swarm_common.security``
derives from the wire contract, so each process may put only what its role owns.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from swarm_common.cli import add_secure_args, setup_logging, zenoh_endpoint
from swarm_common.security import DEFAULT_PKI

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"  # loopback unless asked: other machines need --listen
DEFAULT_SECURE_ENDPOINT = "tls/127.0.0.1:7447"


def loopback_endpoint(endpoint: str) -> bool:
    """Whether a Zenoh endpoint (``tcp/127.0.0.1:7447``, ``tcp/[::1]:7447``, ``tcp/localhost:7447``) is loopback."""
    import ipaddress

    if endpoint.startswith("unixsock"):
        return True
    host = endpoint.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def fleet_drones(args: argparse.Namespace) -> list[str]:
    """The drone ids named by ``--drones``, ``--agents`` or ``--crazyflies`` (first given wins)."""
    from swarm_common.wire import DRONE_ID, drone_ids

    if args.drones:
        drones = [d for d in args.drones.split(",") if d]
        bad = [d for d in drones if not DRONE_ID.fullmatch(d)]
        if bad or not drones:
            raise ValueError(f"--drones {args.drones!r}: comma-separated drone ids such as cf1,cf2")
        return drones
    if args.agents is not None:
        if args.agents < 1:
            raise ValueError(f"--agents {args.agents}: at least 1")
        return drone_ids(args.agents)
    if args.crazyflies:
        from swarm_common.fleet import load_crazyflies

        return load_crazyflies(args.crazyflies).ids
    raise ValueError("name the fleet: --drones cf1,cf2,..., --agents N or --crazyflies FILE")


def add_fleet_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--drones", default=None, help="the fleet's drone ids, e.g. cf1,cf2,cf3")
    p.add_argument("--agents", type=int, default=None, help="the fleet is cf1..cfN")
    p.add_argument("--crazyflies", default=None, help="the fleet is this file's drones (config/crazyflies.toml)")


def cmd_router(args: argparse.Namespace) -> int:
    import zenoh

    from swarm_common.bus import config_from_file, router_config
    from swarm_common.security import ROLES, Pki, access_control

    setup_logging()
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if args.zenoh_config and (args.secure or args.listen or args.connect):
        raise ValueError("--zenoh-config replaces every other setting: it does not combine with --secure, "
                         "--listen or --connect (docs/security.md)")
    if args.secure and args.connect:
        raise ValueError("--secure runs one router that every process connects to (docs/security.md): "
                         "--connect to another router does not combine with it")
    listen = args.listen or [DEFAULT_SECURE_ENDPOINT if args.secure else DEFAULT_ROUTER_ENDPOINT]
    if args.zenoh_config:
        conf = config_from_file(args.zenoh_config)
        listen = [f"what {args.zenoh_config} says"]
    elif args.secure:
        plain = [e for e in listen if not e.startswith("tls/")]
        if plain:
            raise ValueError(f"--secure listens on TLS only: {', '.join(plain)} is not a tls/ endpoint")
        if not args.swarm_id:
            raise ValueError("--secure needs --swarm-id: the access rules are the keys of one swarm")
        drones = fleet_drones(args)
        roles = [r for r in args.roles.split(",") if r] if args.roles else None
        unknown = sorted(set(roles or []) - set(ROLES))
        if unknown:
            raise ValueError(f"--roles: unknown {', '.join(unknown)}; the roles are {', '.join(ROLES)}")
        Pki(Path(args.pki)).check("router")
        conf = router_config(listen, args.pki, access_control(args.swarm_id, drones, roles))
    else:
        beyond = [e for e in listen if not loopback_endpoint(e)]
        if beyond:
            print(f"swarm router: warning: listening on {', '.join(beyond)} without --secure: anyone on that "
                  "network can reach the bus, and through it the drones (docs/security.md)", file=sys.stderr)
        conf = router_config(listen, connect=args.connect)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        raise RuntimeError(f"cannot start the router on {', '.join(listen)}: {str(exc).splitlines()[0][:200]}") from None
    mode = (f"secure (mTLS, access control for swarm {args.swarm_id!r}: {len(drones)} drones)"
            if args.secure and not args.zenoh_config else "plain")
    joined = f", joined to {', '.join(args.connect)}" if args.connect else ""
    print(f"zenoh router {session.info.zid()} listening on {', '.join(listen)}{joined}, {mode}; "
          "processes join with --connect <endpoint>; Ctrl-C stops", flush=True)
    try:
        stop.wait()
    finally:
        session.close()
    return 0


def cmd_pki(args: argparse.Namespace) -> int:
    from swarm_common.security import Pki, identities

    pki = Pki(Path(args.pki))
    names = identities(fleet_drones(args))
    created = pki.init(names, tuple(args.host), renew=args.renew)
    for name in names:
        pki.check(name)
    print(f"PKI {pki.root}: {len(names)} identities ({', '.join(names)}); "
          + (f"created {', '.join(created)}" if created else "nothing new"))
    print("each machine needs ca.pem and the .pem/.key of the processes it runs; keep ca.key on this one")
    return 0


def add_cli(sub) -> None:
    p = sub.add_parser("router", help="a Zenoh router: the bus between machines, and the gate of --secure")
    p.add_argument("--listen", action="append", default=[], type=zenoh_endpoint,
                   help=f"endpoint (default {DEFAULT_ROUTER_ENDPOINT}, or {DEFAULT_SECURE_ENDPOINT} with --secure: "
                        "this machine only; for other machines e.g. tls/0.0.0.0:7447)")
    p.add_argument("--connect", action="append", default=[], type=zenoh_endpoint,
                   help="another machine's router to join, e.g. tcp/10.0.0.1:7447 (a router per host, "
                        "docs/multi-machine.md); repeatable; not with --secure")
    p.add_argument("--zenoh-config", default=None, help="a full Zenoh router config file instead")
    p.add_argument("--swarm-id", default=None, help="with --secure: the swarm whose keys the access rules cover")
    p.add_argument("--roles", default=None,
                   help="with --secure: the roles let in besides the agents, e.g. orchestrator,sim (default: all: "
                        "orchestrator, operator, sim, mocap, emulator, radio, central)")
    add_fleet_args(p)
    add_secure_args(p)
    p.set_defaults(func=cmd_router)

    p = sub.add_parser("pki", help="create the fleet's CA, keys and certificates for --secure (docs/security.md)")
    p.add_argument("action", choices=("init",), help="init: create what is missing (the CA, one identity per process)")
    add_fleet_args(p)
    p.add_argument("--host", action="append", default=[],
                   help="a name or address other machines reach the router by (its certificate holds "
                        "localhost and 127.0.0.1 already); repeatable")
    p.add_argument("--renew", action="store_true", help="issue every identity's certificate and key again")
    p.add_argument("--pki", default=str(DEFAULT_PKI), help=f"folder (default {DEFAULT_PKI}; env SWARM_PKI_DIR)")
    p.set_defaults(func=cmd_pki)
