"""``swarm experiment swarm-size``: the decentralized swarm over N = 5 .. 50, in processes, in real time.

The paper's scalability section sweeps d_ref and v_ref (``swarm experiment scalability``); its
future work asks for costs independent of the number of agents. This experiment flies the
scale case, ``swarm-50`` (a 1.5 m communication range; the start box widened with N, so what
one agent hears stays the same), with one agent process per drone over Zenoh in real time, and
reports per N both the flight (T, E_d, E_v, order, collisions, closest distances) and its cost
(missed control steps, state-to-setpoint latency, solve time, CPU per agent per step, memory,
start-up, intake). Flights go one at a time: each takes the whole machine. Each keeps its run
record under ``<runs>/n<N>-s<seed>/`` (``-router`` added with ``--router``); one already there for
the same world and transport is not flown again.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from orchestrator.experiments.bench import loop_row
from orchestrator.experiments.sets import SWARM_SIZES
from swarm_common.runrecord import load_run, to_json
from swarm_common.scenario import Scenario, load_scenario
from swarm_common.world import make_world

SCENARIO = "swarm-50"
TARGET_CPU_MS = 1.5  # CPU per agent per control step the scale work aims at (docs/nmpc.md)
LOG_NAME = "swarm-size-log.json"  # per flight: when it started and the load average then
# (column title, row key, format): the report's one table, flight first, then cost.
COLUMNS = (
    ("N", "agents", "{:d}"), ("seed", "seed", "{:d}"), ("T (s)", "T", "{:.2f}"), ("E_d", "E_d", "{:.3f}"),
    ("E_v", "E_v", "{:.3f}"), ("order", "order", "{:.3f}"), ("collisions", "collisions", "{:d}"),
    ("closest drones (m)", "min_agent", "{:.3f}"), ("closest cylinder (m)", "min_obs", "{:.3f}"),
    ("missed steps", "missed_text", "{}"), ("latency median / p99 (ms)", "latency_text", "{}"),
    ("solve median / p99 (ms)", "solve_text", "{}"), ("CPU per agent per step (ms)", "cpu_ms_per_step", "{:.2f}"),
    ("RSS per agent (MB)", "rss_mb_per_agent", "{:.0f}"), ("start-up (s)", "startup_s", "{:.1f}"),
    ("taken in per agent per s", "received_per_agent_per_s", "{:.0f}"), ("load at start", "load_at_start", "{:.2f}"),
)


def recorded(run_dir: Path, scenario: Scenario, seed: int, routed: bool = False) -> bool:
    """True if ``run_dir`` holds a complete real-time record of exactly this world, flown on this
    transport (peers, or every process a client of the run's router)."""
    try:
        json.loads((run_dir / "metrics.json").read_text())
        info = json.loads((run_dir / "run.json").read_text())
        toml = (run_dir / "scenario.toml").read_text()
    except (OSError, ValueError):  # missing, torn or not text
        return False
    return (info.get("seed") == seed and info.get("clock") == "realtime" and "loop_latency" in info
            and ("router" in info.get("transport", {})) == routed
            and toml == make_world(scenario, seed).resolved_scenario().to_toml())


def fly_one(scenario: Scenario, seed: int, run_dir: Path, routed: bool = False) -> None:
    """One real-time flight; its record appears at ``run_dir`` only once complete. ``routed``: every
    process a client of one plain router on loopback (``swarm run --router``)."""
    from orchestrator.distributed import run_distributed
    from swarm_common.bus import BusConfig, free_port

    partial = run_dir.parent / ".partial" / run_dir.name
    shutil.rmtree(partial, ignore_errors=True)
    bus = BusConfig(hub_port=free_port(), routed=True) if routed else None
    out = run_distributed(scenario, "decentralized", "nmpc", seed, lockstep=False, runs_root=partial, progress=False,
                          bus=bus)
    shutil.rmtree(run_dir, ignore_errors=True)
    out.run_dir.rename(run_dir)
    shutil.rmtree(partial, ignore_errors=True)


def row_of(run_dir: Path, n: int, seed: int, dt: float, load: float | None) -> dict:
    """One flight's flight metrics and cost (``bench.loop_row``), from its record alone."""
    info = load_run(run_dir).info
    metrics = json.loads((run_dir / "metrics.json").read_text())
    collisions = int(metrics["agent_collisions"]) + int(metrics["obstacle_collisions"])
    row = {"seed": seed, "run": run_dir.name, **loop_row(info, n, dt, collisions),
           "T": metrics["T"], "completed": metrics["completed"], "min_agent": metrics["min_agent_distance"],
           "min_obs": metrics["min_obstacle_clearance"], "load_at_start": load,
           "code": info.get("versions", {}).get("code"),  # (the git commit it flew on; None: not recorded)
           **{k: metrics["mean"].get(k) for k in ("E_d", "E_v", "order")}}
    row["missed_text"] = f"{row['missed']} / {row['steps']}"
    row["latency_text"] = f"{row['median_ms']:.1f} / {row['p99_ms']:.1f}"
    row["solve_text"] = f"{row['solve_median_ms']:.2f} / {row['solve_p99_ms']:.2f}"
    return row


def cell(row: dict, key: str, fmt: str) -> str:
    value = row.get(key)
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "-"
    return fmt.format(value)


def markdown_table(rows: Sequence[dict]) -> str:
    lines = ["| " + " | ".join(title for title, _, _ in COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(cell(r, key, fmt) for _, key, fmt in COLUMNS) + " |" for r in rows]
    return "\n".join(lines)


def write_figure(rows: Sequence[dict], path: Path) -> Path:
    """CPU per agent per step and the latency's p99 over N, one point per flight."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (cpu, lat) = plt.subplots(1, 2, figsize=(10, 3.8))
    n = [r["agents"] for r in rows]
    cpu.plot(n, [r["cpu_ms_per_step"] for r in rows], "o", color="tab:blue", label="one flight")
    cpu.axhline(TARGET_CPU_MS, color="tab:green", ls=":", label=f"target, {TARGET_CPU_MS:g} ms")
    cpu.set(xlabel="agents N", ylabel="CPU per agent per control step (ms)", ylim=(0, None),
            title="cost of one agent's control step")
    lat.plot(n, [r["p99_ms"] for r in rows], "o", color="tab:red", label="p99, one flight")
    lat.plot(n, [r["median_ms"] for r in rows], "s", color="tab:orange", ms=4, label="median, one flight")
    lat.axhline(1e3 / rows[0]["rate_hz"], color="grey", ls="--", label="control period")
    lat.set(xlabel="agents N", ylabel="state-to-setpoint latency (ms, log)", yscale="log", ylim=(1, 2e4),
            title="latency")
    for ax, where in ((cpu, "lower right"), (lat, "upper left")):
        ax.set_xticks(sorted(set(n)))
        ax.grid(alpha=0.3)
        ax.legend(loc=where)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_swarm_size(sizes: Sequence[int] = SWARM_SIZES, seeds: int = 2, out: Path | str | None = None,
                   runs_dir: Path | str | None = None, scenario: str = SCENARIO, command: str | None = None,
                   progress: bool = True, routed: bool = False) -> tuple[Path, list[str]]:
    """Fly what is missing of N x seeds, then (re)write ``report.md``, ``results.json`` and the
    figure under ``out`` from the run records; returns the report's path and the failed flights."""
    if seeds < 1 or not sizes or min(sizes) < 1:
        raise ValueError("swarm-size: need at least one seed and agent counts of at least 1")
    out = Path(out) if out is not None else Path("reports") / "swarm-size"
    runs = Path(runs_dir) if runs_dir is not None else out / "runs"
    out.mkdir(parents=True, exist_ok=True)
    runs.mkdir(parents=True, exist_ok=True)
    log_path = runs / LOG_NAME
    log = read_log(log_path)
    base = load_scenario(scenario)
    sizes = tuple(dict.fromkeys(sizes))  # (each N once, in the order given)
    tail = "-router" if routed else ""
    jobs = [(n, seed, base.with_agents(n), runs / f"n{n}-s{seed}{tail}") for n in sizes for seed in range(seeds)]
    pending = [job for job in jobs if not recorded(job[3], job[2], job[1], routed)]
    if progress:
        print(f"swarm-size: {len(jobs)} flight(s), {len(jobs) - len(pending)} already recorded, {len(pending)} to fly "
              f"(one at a time, real time)", file=sys.stderr, flush=True)
    failures: list[str] = []
    for i, (n, seed, sc, run_dir) in enumerate(pending, 1):
        load = os.getloadavg()[0]
        if progress:
            print(f"[swarm-size {i}/{len(pending)}] {n} agents, seed {seed} (load average {load:.2f}) ...",
                  file=sys.stderr, flush=True)
        stamp, flight_started = time.strftime("%Y-%m-%d %H:%M:%S"), time.perf_counter()
        try:
            fly_one(sc, seed, run_dir, routed)
        except Exception as exc:  # a failed flight is reported; the others fly, and the report is made of them
            failures.append(f"{n} agents, seed {seed}: {type(exc).__name__}: {exc}")
            print(f"[swarm-size {i}/{len(pending)}] FAILED: {failures[-1]}", file=sys.stderr, flush=True)
            continue
        log[run_dir.name] = {"started": stamp, "load_at_start": round(load, 2),
                             "wall_s": round(time.perf_counter() - flight_started, 1)}
        log_path.write_text(json.dumps(log, indent=1))  # as it goes: an interrupted sweep keeps what it flew
        if progress:
            r = row_of(run_dir, n, seed, sc.mission.dt, load)
            print(f"[swarm-size {i}/{len(pending)}] {n} agents: missed {r['missed_text']}, CPU {r['cpu_ms_per_step']:.2f} "
                  f"ms/step, latency p99 {r['p99_ms']:.1f} ms, collisions {r['collisions']}", file=sys.stderr, flush=True)
    partial = runs / ".partial"
    if partial.is_dir() and not any(partial.iterdir()):
        partial.rmdir()
    done = [job for job in jobs if recorded(job[3], job[2], job[1], routed)]
    if not done:
        raise RuntimeError("swarm-size: no flight recorded, no report: " + "; ".join(failures))
    rows = [row_of(d, n, seed, sc.mission.dt, log.get(d.name, {}).get("load_at_start")) for n, seed, sc, d in done]
    figure = write_figure(rows, out / "swarm-size.png")
    command = command or (f"swarm experiment swarm-size --sizes {' '.join(map(str, sizes))} --seeds {seeds}"
                          f" --scenario {scenario} --out {out} --runs {runs}{' --router' if routed else ''}")
    walls = [log.get(d.name, {}).get("wall_s") for _, _, _, d in done]
    write_report(out, rows, figure, command, base, sum(w for w in walls if w is not None), len(done), runs, failures,
                 routed)
    (out / "results.json").write_text(to_json({"scenario": scenario, "sizes": list(sizes), "seeds": seeds,
                                               "routed": routed, "command": command, "flights": rows,
                                               "failed": failures}))
    return out / "report.md", failures


def read_log(path: Path) -> dict:
    """The flights' start times and loads (empty, with a warning, if the file is unreadable)."""
    if not path.is_file():
        return {}
    try:
        log = json.loads(path.read_text())
    except (OSError, ValueError):
        log = None
    if not isinstance(log, dict):
        print(f"swarm-size: {path} is unreadable: the flights' start loads are lost, the flights kept",
              file=sys.stderr)
        return {}
    return log


def write_report(out: Path, rows: Sequence[dict], figure: Path, command: str, scenario: Scenario, wall: float,
                 flights: int, runs: Path, failures: Sequence[str] = (), routed: bool = False) -> None:
    by_n: dict[int, list[dict]] = {}
    for r in rows:
        by_n.setdefault(r["agents"], []).append(r)
    cpu = {n: float(np.mean([r["cpu_ms_per_step"] for r in rs])) for n, rs in by_n.items()}
    radius = scenario.swarm.comm_radius
    hearing = (f"Scenario `{scenario.name}`: a {radius:g} m communication range, its start box widened along y "
               "with N (`Scenario.with_agents`), so that the density stays the same. Every drone has its own agent "
               "process; the simulator bridge relays each agent its one Nearby message per step (docs/wire.md, "
               "\"Nearby\"). E_d counts each drone's nearest drones whether in range or not: a swarm that splits "
               "into groups out of each other's range shows it as a large E_d." if radius is not None else
               f"Scenario `{scenario.name}`: no communication range (every agent hears every drone, its traffic "
               "grows with N), its start box as the scenario has it. Every drone has its own agent process.")
    hearing += (" Real time at 10 Hz, every process a client of one Zenoh router on loopback (`--router`), seeds "
                "0.. per N." if routed else " Real time at 10 Hz, Zenoh peers on loopback, seeds 0.. per N.")
    phases = scenario.mission.phases
    slotted = phases > 1 and radius is not None
    hearing += (f" The agents step in {phases} slots of the period (`mission.phases`; docs/nmpc.md, \"Slots\"): "
                f"the i-th drone in id order (cf1 the 0th) gets its Nearby message (i mod {phases}) / {phases} of a "
                "period after the period's start."
                if slotted else " Every agent steps at the start of the period (`mission.phases` = 1).")
    smallest = min(cpu)
    codes = sorted({r["code"] for r in rows if r.get("code")})
    unrecorded = sum(not r.get("code") for r in rows)
    if not codes:
        code = ("Code: not recorded (records from before run.json's `versions.code`, or flown from code outside a "
                "git checkout).")
    else:
        code = ("Code: " + ", ".join(f"`{c}`" for c in codes) + " (the git commit each flight's run.json names"
                + (f"; {unrecorded} of the records name none)." if unrecorded else ")."))
    lines = [
        "# The decentralized swarm over its size: N agents, one process each, in real time",
        "",
        f"Command: `{command}` ({flights} flights, {wall / 60:.1f} min of flying with start-up, one after the "
        "other; the load average at each flight's start is in the table: a one-minute average, so it still "
        f"carries the flight before). Machine: {os.cpu_count()} cores, "
        f"{platform.platform()}. {code}",
        "",
        hearing,
        "",
        "A step is missed when its setpoint reaches the recorder more than one period (100 ms) after its "
        "state, or never. CPU per step is each agent process's user + system time over the flight divided by "
        "its control steps: everything it does (Zenoh's threads, decoding, neighbour choice, the solve, "
        "publishing). Taken in: states and plans per agent per second.",
        "",
        markdown_table(rows),
        "",
        f"![CPU per step and latency over N]({figure.name})",
        "",
        "CPU per agent per step, mean over the seeds, relative to N = "
        f"{smallest}: " + ", ".join(f"N = {n}: {cpu[n]:.2f} ms ({cpu[n] / cpu[smallest]:.2f}x)" for n in sorted(cpu)),
        "",
        "Missed control steps, all seeds: " + ", ".join(
            f"N = {n}: {sum(r['missed'] for r in rs)} / {sum(r['steps'] for r in rs)}" for n, rs in sorted(by_n.items()))
        + f". Flights completed: {sum(bool(r['completed']) for r in rows)} of {len(rows)}; collisions: "
        f"{sum(r['collisions'] for r in rows)}.",
        "",
        f"Run records: `{runs}` when this report was made (not committed); the same command rebuilds the "
        "report from them, and flies only what is missing.",
    ]
    if failures:
        lines += ["", "**Flights that failed** (not in the table): " + "; ".join(failures)]
    (out / "report.md").write_text("\n".join(lines) + "\n")
