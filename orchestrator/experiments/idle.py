"""``swarm bench idle``: what a Zenoh peer costs doing nothing, per size of the bus.

N processes each open one session of the bus as the agents do (``BusConfig``: peers on loopback,
the first the hub, or with ``--router`` clients of one router), declare an agent's subscriptions
and liveliness token, and then sit still: no message is published. Each measures its own CPU
(``getrusage``) over ``duration`` seconds once every process is up; what it pays is the bus's
upkeep (links, keep-alives, leases), which in peer mode grows with the number of peers.

A child is ``python -m orchestrator.experiments.idle --hub-port P [--hub] [--connect E]
--duration S --ready FILE``: it writes its CPU in ms per second to stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SUBSCRIPTIONS = ("nearby/{me}", "clock", "cmd/**", "alive/controller/*", "alive/sim/*", "alive/mocap/*")
UP_TIMEOUT = 60.0  # s for every process to open its session


def cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def idle_peer(args: argparse.Namespace) -> int:
    """One child: a session, an agent's declarations, then CPU over the measured window."""
    from swarm_common.bus import BusConfig, on_zenoh_thread, open_session

    bus = BusConfig(hub_port=args.hub_port, is_hub=args.hub, connect=tuple(args.connect))
    session = open_session(bus)
    me = f"idle{os.getpid()}"
    subs = [session.declare_subscriber(f"swarm/idle/{key.format(me=me)}", on_zenoh_thread(lambda sample: None))
            for key in SUBSCRIPTIONS]
    token = session.liveliness().declare_token(f"swarm/idle/alive/controller/{me}")
    Path(args.ready, me).touch()
    deadline = time.monotonic() + UP_TIMEOUT
    while len(os.listdir(args.ready)) < args.peers and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(args.settle)  # (the links and routes between them settle)
    start = cpu_seconds()
    time.sleep(args.duration)
    print(f"{(cpu_seconds() - start) / args.duration * 1000:.3f}", flush=True)
    token.undeclare()
    for sub in subs:
        sub.undeclare()
    session.close()
    return 0


def bench_idle(counts: tuple[int, ...], duration: float = 10.0, routed: bool = False,
               settle: float = 3.0, json_path: str | None = None) -> list[dict]:
    """``swarm bench idle``: per count N, N idle sessions; their CPU in ms per second (mean, max).
    ``json_path``: also write the rows there. (The router's own CPU is not measured.)"""
    from orchestrator.distributed import REPO, _child_env, start_router, stop_router
    from swarm_common.bus import free_port

    rows = []
    for n in counts:
        print(f"[bench idle] {n} idle {'clients of a router' if routed else 'peers'}, {duration:g} s ...",
              file=sys.stderr, flush=True)
        port = free_port()
        with tempfile.TemporaryDirectory() as ready:
            router = start_router(None, "idle", [], port, Path(ready) / "router.log") if routed else None
            ready_dir = Path(ready, "up")
            ready_dir.mkdir()
            procs = []
            try:
                for i in range(n):
                    where = ["--connect", f"tcp/127.0.0.1:{port}"] if routed else (["--hub"] if i == 0 else [])
                    procs.append(subprocess.Popen(
                        [sys.executable, "-m", "orchestrator.experiments.idle", "--hub-port", str(port), *where,
                         "--peers", str(n), "--duration", str(duration), "--settle", str(settle),
                         "--ready", str(ready_dir)], cwd=str(REPO), env=_child_env(), stdout=subprocess.PIPE,
                        stderr=subprocess.DEVNULL, text=True))
                    if i == 0 and not routed:  # the hub listens before the others connect to it
                        up = time.monotonic() + UP_TIMEOUT
                        while not any(ready_dir.iterdir()) and procs[0].poll() is None and time.monotonic() < up:
                            time.sleep(0.05)
                wait = UP_TIMEOUT + settle + duration + 30
                outputs = [p.communicate(timeout=wait)[0].strip() for p in procs]
            finally:
                for p in procs:
                    if p.poll() is None:
                        p.kill()
                        p.wait()
                stop_router(router)
        values = [float(v) for v in outputs if v]
        if len(values) < n:
            raise RuntimeError(f"{n - len(values)} of the {n} idle sessions reported nothing (could not open the bus?)")
        rows.append({"sessions": n, "routed": routed, "cpu_ms_per_s_mean": sum(values) / n,
                     "cpu_ms_per_s_max": max(values)})
        print(f"{n:>9} {rows[-1]['cpu_ms_per_s_mean']:>22.2f} {rows[-1]['cpu_ms_per_s_max']:>10.2f}", file=sys.stderr)
    print(f"idle bus sessions, {'clients of one router (its own CPU not counted)' if routed else 'peers'}, "
          f"{duration:g} s each:")
    print(f"{'sessions':>9} {'CPU ms/s mean':>22} {'max':>10}")
    for row in rows:
        print(f"{row['sessions']:>9} {row['cpu_ms_per_s_mean']:>22.2f} {row['cpu_ms_per_s_max']:>10.2f}")
    if json_path:
        with open(json_path, "w") as fh:
            json.dump({"duration_s": duration, "routed": routed, "results": rows}, fh, indent=2)
        print(f"wrote {json_path}")
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description="one idle bus session (a child of `swarm bench idle`)")
    parser.add_argument("--hub-port", type=int, required=True)
    parser.add_argument("--hub", action="store_true")
    parser.add_argument("--connect", action="append", default=[])
    parser.add_argument("--peers", type=int, required=True)
    parser.add_argument("--duration", type=float, required=True)
    parser.add_argument("--settle", type=float, default=3.0)
    parser.add_argument("--ready", required=True)
    return idle_peer(parser.parse_args())


if __name__ == "__main__":
    sys.exit(main())
