"""``swarm compare``: decentralized vs centralized NMPC, as processes over Zenoh, on the same worlds.

Each seed is flown in both modes (lockstep by default, so the numbers do not depend on the
machine's load) and one side-by-side table gives the metrics, the solve times, the loop
latency through the bus and the message rate.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from agent.nmpc.local import compile_notice
from orchestrator.distributed import run_distributed
from orchestrator.experiments.sweep import summary_row
from swarm_common.metrics import SERIES
from swarm_common.runrecord import load_run
from swarm_common.scenario import Scenario

MODES = ("decentralized", "centralized")


def compare(scenario: Scenario, seeds: int, first_seed: int = 0, lockstep: bool = True,
            runs_root: Path | str = "runs", progress: bool = True) -> list[dict]:
    """One row per (mode, seed): metrics plus timing and bus figures from the run record."""
    if not lockstep and scenario.mission.phases > 1:  # (refused before the first flight, not after it)
        raise ValueError(f"{scenario.name}: mission.phases = {scenario.mission.phases} spreads the agents' steps over "
                         "the period, and the centralized solve that swarm compare also flies steps every drone at "
                         "once: compare in lockstep, or with an overlay setting [mission] phases = 1")
    rows = []
    notice = compile_notice(scenario)
    if progress and notice:
        print(f"[compare] {notice}", file=sys.stderr, flush=True)
    for seed in range(first_seed, first_seed + seeds):
        for mode in MODES:
            out = run_distributed(scenario, mode, "nmpc", seed, lockstep=lockstep, runs_root=runs_root,
                                  progress=False)
            info = load_run(out.run_dir).info
            solve, loop = info["solve_time_s"], info["loop_latency"]
            rows.append(dict(mode=mode, seed=seed, run=str(out.run_dir), **summary_row(out.summary),
                             solve_median_ms=solve["median"] * 1e3, solve_p99_ms=solve["p99"] * 1e3,
                             loop_median_ms=loop.get("median_ms", np.nan), loop_p99_ms=loop.get("p99_ms", np.nan),
                             missed=loop["missed"], messages_per_s=info["messages_per_second"],
                             wall_s=out.wall_time))
            if progress:
                print(f"[compare] seed {seed} {mode:<13} T {out.summary.T:6.2f} s  collisions "
                      f"{out.summary.agent_collisions}/{out.summary.obstacle_collisions}  "
                      f"solve median {rows[-1]['solve_median_ms']:.1f} ms  wall {out.wall_time:.1f} s",
                      file=sys.stderr, flush=True)
    return rows


ROWS = [("T", "T (s)", 2), *[(name, name, 3) for name in SERIES],
        ("min_agent", "min inter-agent distance (m)", 3), ("min_obs", "min obstacle clearance (m)", 3),
        ("solve_median_ms", "solve time median (ms)", 1), ("solve_p99_ms", "solve time p99 (ms)", 1),
        ("loop_median_ms", "state-to-setpoint latency median (ms)", 1),
        ("loop_p99_ms", "state-to-setpoint latency p99 (ms)", 1),
        ("messages_per_s", "messages per second (recorded)", 0), ("wall_s", "wall time per run (s)", 1)]


def side_by_side(rows: list[dict]) -> str:
    """Markdown table: one line per figure, mean +- std over seeds per mode; collisions summed."""
    seeds = len({r["seed"] for r in rows})
    out = [f"| over {seeds} seed(s) | " + " | ".join(MODES) + " |", "|---|" + "---|" * len(MODES)]
    by_mode = {m: [r for r in rows if r["mode"] == m] for m in MODES}
    for key, label, digits in ROWS:
        cells = []
        for m in MODES:
            vals = np.array([r[key] for r in by_mode[m]], dtype=float)
            cells.append(f"{np.nanmean(vals):.{digits}f} ± {np.nanstd(vals):.{digits}f}" if len(vals) else "n/a")
        out.append(f"| {label} | " + " | ".join(cells) + " |")
    for key, label in (("agent_collisions", "collisions agent-agent (sum)"),
                       ("obstacle_collisions", "collisions agent-obstacle (sum)"),
                       ("missed", "control steps whose setpoint took longer than dt (sum)")):
        out.append(f"| {label} | " + " | ".join(str(int(sum(r[key] for r in by_mode[m]))) for m in MODES) + " |")
    completed = [f"{sum(r['completed'] for r in by_mode[m])}/{len(by_mode[m])}" for m in MODES]
    out.append("| runs completed | " + " | ".join(completed) + " |")
    return "\n".join(out)


def run_compare(scenario: Scenario, seeds: int, first_seed: int, lockstep: bool, runs_root: str,
                json_path: str | None) -> None:
    rows = compare(scenario, seeds, first_seed, lockstep, runs_root)
    print(side_by_side(rows))
    where = f"each row's folder: 'run' in {json_path}" if json_path else "--json FILE lists each row's folder"
    print(f"run records: {len(rows)} in {Path(runs_root).resolve()} ({where})")
    if json_path:
        Path(json_path).write_text(json.dumps(rows, indent=1))
