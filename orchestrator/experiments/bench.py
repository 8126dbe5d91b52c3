"""``swarm bench solver`` and ``swarm bench loop``: NMPC solve times, and the real-time loop.

``bench solver``: solve times over closed-loop flights through forest-c (in-process).

For each case the swarm flies with the solver under test (``--solver``; default the scenario's,
rti); IPOPT solves exactly the same problems (same parameters, bounds and warm start)
alongside, without being applied, so the two columns compare like with like. Times are
wall-clock per solve, one thread.
"""

from __future__ import annotations

import json
import math
import os
import sys
import tempfile
from dataclasses import dataclass

import numpy as np

from agent.nmpc.core import solver_settings
from agent.nmpc.solver import make_solver
from simulator.flight import DecentralizedPolicy, fly
from swarm_common.bus import ROUTED_FROM
from swarm_common.metrics import MetricParams, summarize
from swarm_common.scenario import ConfigError, Scenario, load_scenario
from swarm_common.world import make_world


@dataclass
class BenchCase:
    name: str
    mode: str
    agents: int
    horizon: int
    default_steps: int | None = None  # cap for the cases whose every solve is expensive


DEFAULT_CASES = [
    BenchCase("local P=20", "decentralized", 5, 20),
    BenchCase("local P=40", "decentralized", 5, 40),
    BenchCase("central N=5 P=20", "centralized", 5, 20),
    BenchCase("central N=10 P=20", "centralized", 10, 20, 100),
    BenchCase("central N=20 P=20", "centralized", 20, 20, 40),
]


def percentiles(times: list[float]) -> dict[str, float]:
    arr = np.asarray(times) * 1e3
    return {"median_ms": float(np.median(arr)), "p90_ms": float(np.percentile(arr, 90)),
            "p99_ms": float(np.percentile(arr, 99)), "max_ms": float(arr.max()), "solves": int(arr.size)}


def case_scenario(base: Scenario, case: BenchCase, max_steps: int | None) -> Scenario:
    """``base`` with ``case.agents`` drones. With a communication range the start box widens
    along y in proportion (same density: what one agent hears stays the same); without one the
    5-drone box grows as the cube root of N (a denser, all-hearing swarm)."""
    duration = base.mission.duration if max_steps is None else max_steps * base.mission.dt
    scaled = base.with_agents(case.agents)  # with a range: the box widened (``Scenario.with_agents``)
    if base.swarm.comm_radius is None:
        side = (case.agents / 5) ** (1 / 3)
        scaled = scaled.with_overrides(start={"size": [side, max(1.0, side * 2), side]})
    return scaled.with_overrides(nmpc={"horizon": case.horizon}, mission={"duration": duration})


def run_case(base: Scenario, case: BenchCase, seed: int, max_steps: int | None, compile: bool | None,
             solver: str) -> dict:
    from agent.factory import make_controller
    from agent.nmpc.central import CentralizedPolicy

    scenario = case_scenario(base, case, max_steps)
    world = make_world(scenario, seed)
    if case.mode == "decentralized":
        controllers = [make_controller("nmpc", scenario, solver=solver, compile=compile) for _ in range(case.agents)]
        shadow = make_solver(controllers[0].shape, solver_settings(scenario, "ipopt"), compile)
        cores = [c.core for c in controllers]
        policy = DecentralizedPolicy(controllers, world)
    else:
        policy = CentralizedPolicy(world, solver, compile)
        shadow = make_solver(policy.solver.shape, solver_settings(scenario, "ipopt"), compile)
        cores = [policy.solver.core]
    for core in cores:
        core.shadow = shadow
        core.budget = math.inf  # measure the solver, never cut it short
    result = fly(world, policy)
    solve_time = result.trajectory.extra["solve_time"][:-1]
    # Centralized: one solve per step serves every drone, so count it once (column 0).
    fast = (solve_time if case.mode == "decentralized" else solve_time[:, :1]).ravel()
    ref = [r.solve_time for core in cores for r in core.shadow_results]
    fast_iters = result.trajectory.extra["iterations"][:-1].ravel()
    tr = result.trajectory
    summary = summarize(tr.t, tr.pos, tr.vel, world.obstacles, MetricParams.from_scenario(scenario))
    out = {"case": case.name, "mode": case.mode, "agents": case.agents, "horizon": case.horizon, "solver": solver,
           "steps": result.steps, "completed": result.completed,
           "collisions": summary.agent_collisions + summary.obstacle_collisions,
           solver: percentiles(fast), "ipopt": percentiles(ref),
           f"{solver}_iterations_median": float(np.median(fast_iters)),
           "ipopt_failures": int(sum(not r.success for core in cores for r in core.shadow_results))}
    out["ratio_median"] = out["ipopt"]["median_ms"] / out[solver]["median_ms"]
    return out


def format_table(rows: list[dict]) -> str:
    head = (f"{'case':<20}{'steps':>6}  {'solver':<7}{'median ms':>10}{'p90':>8}{'p99':>8}{'max':>8}"
            f"  ipopt/flown (median)")
    lines = [head, "-" * len(head)]
    for r in rows:
        for solver in (r["solver"], "ipopt"):
            s = r[solver]
            flown = solver == r["solver"]
            ratio = f"  {r['ratio_median']:>19.1f}x" if flown else ""
            label = r["case"] if flown else ""
            steps = str(r["steps"]) if flown else ""
            lines.append(f"{label:<20}{steps:>6}  {solver:<7}{s['median_ms']:10.2f}{s['p90_ms']:8.2f}"
                         f"{s['p99_ms']:8.2f}{s['max_ms']:8.2f}{ratio}")
    return "\n".join(lines)


def bench_solver(scenario_name: str = "forest-c", seed: int = 3, cases: list[str] | None = None,
                 max_steps: int | None = None, json_path: str | None = None,
                 compile: bool | None = None, solver: str | None = None) -> list[dict]:
    base = load_scenario(scenario_name)
    solver = solver or base.nmpc.solver
    selected = [c for c in DEFAULT_CASES if cases is None or c.name in cases]
    if cases and not selected:
        raise ValueError(f"no such case; known: {', '.join(c.name for c in DEFAULT_CASES)}")
    rows = []
    for case in selected:
        print(f"[bench] {case.name}: flying {scenario_name} seed {seed} with {solver} ...", file=sys.stderr, flush=True)
        rows.append(run_case(base, case, seed, max_steps or case.default_steps, compile, solver))
        done = rows[-1]
        print(f"[bench] {case.name}: {done['steps']} steps, {solver} median {done[solver]['median_ms']:.2f} ms, "
              f"ipopt {done['ipopt']['median_ms']:.2f} ms", file=sys.stderr, flush=True)
    print(format_table(rows))
    if json_path:
        with open(json_path, "w") as fh:
            json.dump({"scenario": scenario_name, "seed": seed, "solver": solver, "results": rows}, fh, indent=2)
        print(f"wrote {json_path}")
    return rows


def bench_loop(scenario_name: str = "swarm-50", agent_counts: tuple[int, ...] = (5, 10, 20), seed: int = 3,
               duration: float = 15.0, json_path: str | None = None, runs_root: str | None = None,
               pki: str | None = None, solver: str | None = None, routed: bool | None = None,
               phases: int | None = None) -> list[dict]:
    """``swarm bench loop``: real-time flights with one process per drone over Zenoh.

    Per agent count: state-to-setpoint latency through the bus (median, p99, max), control steps
    whose setpoint missed the period, solve times, CPU per agent process per control step (ms,
    everything the process did: bus, decode, neighbours, solve, publish), its resident memory,
    the swarm's start-up time, and the states and plans each agent took in per second.
    ``runs_root``: keep each flight's run record there (default: a temporary folder, removed).
    ``pki``: fly in secure mode (mTLS through one router, access control) with that PKI folder.
    ``solver``: the agents' NMPC solver (default: the scenario's).
    ``routed``: every process a client of one plain router on loopback (True) or peers (False);
    default: as ``swarm run`` flies, a router from ``ROUTED_FROM`` agents on. ``phases``: the
    scenario's mission.phases (the agents' steps spread over that many slots of the period).
    """
    from orchestrator.distributed import run_distributed
    from swarm_common.bus import BusConfig, free_port
    from swarm_common.runrecord import load_run

    base = load_scenario(scenario_name)
    if solver:
        base = base.with_overrides(nmpc={"solver": solver})
    if phases is not None:
        base = base.with_overrides(mission={"phases": phases})
        why = base.slots_refused(realtime=True)
        if why:  # (before the first flight's progress line)
            raise ConfigError(f"--phases {phases}: {why.replace('or phases = 1', 'or --phases 1')}")
    if round(duration / base.mission.dt) < 1:
        raise ConfigError(f"--duration {duration:g}: at least one control period ({base.mission.dt:g} s)")
    rows = []
    for n in agent_counts:
        via_router = through_router(n, routed)
        scenario = case_scenario(base, BenchCase(f"loop N={n}", "decentralized", n, base.nmpc.horizon),
                                 round(duration / base.mission.dt))
        print(f"[bench loop] {n} agents, real time{f' in {base.mission.phases} slots' if base.mission.phases > 1 else ''}, "
              f"{duration:.0f} s of {scenario_name}"
              f"{', secure' if pki else ''}{', through a router' if via_router and not pki else ', as peers' if not pki else ''}"
              " ...", file=sys.stderr, flush=True)
        bus = BusConfig(hub_port=free_port(), pki=pki, routed=via_router) if pki or via_router else None
        load = os.getloadavg()[0]  # (the table's "load": what else ran, as a benchmark is quoted with)
        with tempfile.TemporaryDirectory() as scratch:
            out = run_distributed(scenario, "decentralized", "nmpc", seed, lockstep=False,
                                  runs_root=runs_root or scratch, progress=False, bus=bus)
            info = load_run(out.run_dir).info
        if runs_root:
            print(f"[bench loop] run record: {out.run_dir}", file=sys.stderr)
        rows.append({**loop_row(info, n, base.mission.dt, out.summary.agent_collisions + out.summary.obstacle_collisions),
                     "routed": via_router or bool(pki), "load_at_start": load, "phases": base.mission.phases})
        print(format_loop_table(rows[-1:]).splitlines()[-1], file=sys.stderr)
    print(format_loop_table(rows))
    for row in rows:
        print(format_threads(row))
        split = format_split(row)
        if split:
            print(split)
    if json_path:
        with open(json_path, "w") as fh:
            json.dump({"scenario": scenario_name, "seed": seed, "duration_s": duration, "secure": bool(pki),
                       "solver": base.nmpc.solver, "results": rows}, fh, indent=2)
        print(f"wrote {json_path}")
    return rows


def through_router(agents: int, routed: bool | None) -> bool:
    """Whether ``bench loop`` flies ``agents`` through a router: as asked, else as ``swarm run``
    does (from ``ROUTED_FROM`` agents on), so that the bench measures what a user flies."""
    return routed if routed is not None else agents >= ROUTED_FROM


def loop_row(info: dict, n: int, dt: float, collisions: int) -> dict:
    """What a real-time flight of ``n`` agent processes cost, from its run record's ``info``
    (run.json): missed steps, latency, solve times, CPU, memory and intake per agent, start-up."""
    agents = [v for k, v in info["cpu_fraction"].items() if k.startswith("cf")]
    rss = [v for k, v in info["rss_mb"].items() if k.startswith("cf")]
    pss = [v for k, v in info.get("pss_mb", {}).items() if k.startswith("cf")]
    intake = list(info["received_per_second"].values())
    loop = info["loop_latency"]
    return {"agents": n, "rate_hz": 1 / dt, **loop,
            "missed_fraction": loop["missed"] / max(loop["steps"], 1),
            "solve_median_ms": info["solve_time_s"]["median"] * 1e3,
            "solve_p99_ms": info["solve_time_s"]["p99"] * 1e3,
            "cpu_per_agent": float(np.mean(agents)), "cpu_sim": info["cpu_fraction"].get("sim", 0.0),
            "orchestrator_percent": 100 * info["cpu_fraction"].get("orchestrator", float("nan")),  # recorder, run loop
            "router_percent": 100 * info["cpu_fraction"].get("router", 0.0),  # the run's router (secure, routed)
            "cpu_ms_per_step": float(np.mean(agents)) * dt * 1e3,
            "rss_mb_per_agent": float(np.mean(rss)) if rss else float("nan"),
            "pss_mb_per_agent": float(np.mean(pss)) if pss else float("nan"),
            "startup_s": info["startup_s"],
            "received_per_agent_per_s": float(np.mean(intake)) if intake else float("nan"),
            "messages_per_s": info["messages_per_second"], "collisions": collisions,
            "agent_threads_ms_per_step": agent_threads(info.get("cpu_by_thread", {}), dt)}


def agent_threads(by_thread: dict[str, dict[str, float]], dt: float) -> dict[str, float]:
    """An agent's CPU per control step (ms) per kind of thread (run.json's ``cpu_by_thread``), the
    mean over the agents; most first."""
    agents = [kinds for name, kinds in by_thread.items() if name.startswith("cf")]
    kinds = {kind for one in agents for kind in one}
    means = {kind: float(np.mean([one.get(kind, 0.0) for one in agents])) * dt * 1e3 for kind in kinds}
    return dict(sorted(means.items(), key=lambda kv: -kv[1]))


def format_threads(row: dict) -> str:
    """One line: where an agent's CPU per step went, by thread (those above 0.01 ms)."""
    parts = [f"{kind} {ms:.2f}" for kind, ms in row.get("agent_threads_ms_per_step", {}).items() if ms >= 0.01]
    return f"  {row['agents']} agents, CPU per step by thread (ms): {', '.join(parts) or 'not measured'}"


def format_split(row: dict) -> str:
    """One line: the latency in two parts (run.json ``loop_latency.split``, the controllers on the
    recorder's host): state to the setpoint's stamp, then the setpoint's way here; '' without it."""
    split = row.get("split")
    if not split:
        return ""
    there, back = split["to_setpoint_ms"], split["to_recorder_ms"]
    return (f"  {row['agents']} agents, latency in two parts (ms, median / p99): state to setpoint put "
            f"{there['median']:.1f} / {there['p99']:.1f}, put to the recorder {back['median']:.1f} / {back['p99']:.1f}")


def format_loop_table(rows: list[dict]) -> str:
    """One line per agent count: missed steps, latency, solve, CPU and memory per agent, start-up, intake,
    the simulator's, the orchestrator's (its recorder) and the router's CPU, % of one core ("peers" when
    there was no router), and the load average at the case's start."""
    columns = [("agents", 6, "{:d}", "agents"), ("steps", 7, "{:d}", "steps"), ("missed", 7, "{:d}", "missed"),
               ("latency med ms", 15, "{:.1f}", "median_ms"), ("p99", 9, "{:.1f}", "p99_ms"),
               ("max", 9, "{:.1f}", "max_ms"), ("solve med ms", 13, "{:.1f}", "solve_median_ms"),
               ("p99", 8, "{:.1f}", "solve_p99_ms"), ("CPU/step ms", 12, "{:.1f}", "cpu_ms_per_step"),
               ("RSS MB", 7, "{:.0f}", "rss_mb_per_agent"), ("PSS MB", 7, "{:.0f}", "pss_mb_per_agent"),
               ("start s", 8, "{:.1f}", "startup_s"),
               ("in/s", 7, "{:.0f}", "received_per_agent_per_s"), ("sim %", 6, "{:.0f}", "sim_percent"),
               ("orch %", 7, "{:.0f}", "orchestrator_percent"), ("router %", 9, "{}", "router_column"),
               ("coll", 5, "{:d}", "collisions"), ("load", 6, "{:.2f}", "load_at_start")]
    head = " ".join(f"{title:>{width}}" for title, width, _, _ in columns)
    lines = [head, "-" * len(head)]
    for r in rows:
        r = {**r, "router_column": f"{r['router_percent']:.0f}" if r.get("routed") else "peers",
             "sim_percent": 100 * r.get("cpu_sim", float("nan"))}
        lines.append(" ".join(f"{fmt.format(r.get(key, float('nan'))):>{width}}" for _, width, fmt, key in columns))
    return "\n".join(lines)
