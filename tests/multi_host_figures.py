"""Cross-host figures (`make multi-host-figures`, needs root): one real-time flight on one host,
then the same world over three hosts (network namespaces, a router per host, tests/netns.py),
each printed with its per-host table (latency within and across hosts, clock offsets, traffic).

    sudo .venv/bin/python tests/multi_host_figures.py [--scenario forest-b] [--seed 3] [--offsets 0.7,-0.4,0]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from conftest import REPO  # noqa: E402
from netns import SWARM, Hosts, fly_on_hosts, host_env, usable  # noqa: E402
from orchestrator.recorder import hosts_table  # noqa: E402
from swarm_common.runrecord import load_run  # noqa: E402
from swarm_common.scenario import load_scenario  # noqa: E402
from swarm_common.world import make_world  # noqa: E402


def describe(title: str, run_dir: Path) -> None:
    rec = load_run(run_dir)
    lat = rec.info["loop_latency"]
    print(f"\n{title}: {run_dir}")
    print(f"  all drones: latency median {lat.get('median_ms', float('nan')):.1f} ms, p99 "
          f"{lat.get('p99_ms', float('nan')):.1f} ms, missed {lat['missed']} of {lat['steps']}")
    print(hosts_table(rec.info) or "  (one host)")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="forest-b")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--offsets", default="0,0,0", help="clock offsets (s) of hosts a,b,c")
    args = p.parse_args()
    why = usable()
    if why:
        print(f"multi-host figures: {why}", file=sys.stderr)
        return 2
    offsets = dict(zip("abc", (float(x) for x in args.offsets.split(","))))
    scenario = load_scenario(args.scenario)
    drones = [f"cf{i + 1}" for i in range(scenario.swarm.n_agents)]
    # cf1 beside the simulator; the rest split over hosts b and c.
    agent_host = {d: "a" if i == 0 else ("b" if i % 2 else "c") for i, d in enumerate(drones)}
    with tempfile.TemporaryDirectory(prefix="multi-host-") as tmp:
        out = Path(tmp)
        world = out / "world.toml"
        world.write_text(make_world(scenario, args.seed).resolved_scenario().to_toml())
        print(f"load average {os.getloadavg()[0]:.2f}; one host, real time ...", flush=True)
        alone = subprocess.run([*SWARM, "run", "--scenario", str(world), "--seed", str(args.seed), "--realtime",
                                "--view", "none", "--runs", str(out / "alone")], env=host_env(), cwd=REPO,
                               capture_output=True, text=True, timeout=600)
        if alone.returncode != 0:
            print(alone.stderr[-3000:], file=sys.stderr)
            return 1
        (alone_dir,) = (out / "alone").iterdir()
        describe("one host", alone_dir)
        print(f"\nload average {os.getloadavg()[0]:.2f}; three hosts {agent_host}, offsets {offsets} ...", flush=True)
        with Hosts(["a", "b", "c"]) as hosts:
            run_dir, _ = fly_on_hosts(hosts, world, out, realtime=True, offsets=offsets, agent_host=agent_host,
                                      seed=args.seed, timeout=600)
        describe("three hosts", run_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
