"""``swarm bench step``: one agent's control step, in CPU time, back to back and after idle gaps.

An agent at 10 Hz computes for about a millisecond and then sleeps for the rest of the period, while
up to 49 other processes run. Its step does not cost what the same step costs in a tight loop: after
a gap its caches hold other work (on this 2-core VM the idle core is handed back to the host), so
every array, object and line of code it touches comes from memory again. This bench measures that
cost: one drone's observations are recorded from an in-process lockstep flight (``simulator/flight.py``,
the agents' own rule for what each drone sees), then replayed through a fresh controller of the same
kind the agent runs, with a sleep of each gap before each step. The figure is the controller's
``compute`` (neighbours' predictions, parameters, warm start, solve, plan) in thread CPU time,
``time.thread_time`` (the whole of it: ``orchestrator`` keeps OpenBLAS to one thread); the bus's
decoding and publishing are ``swarm bench loop``'s (docs/nmpc.md). It replays the NMPC controller
(an agent's default) without the real-time deadline, which changes what a late solve flies, not
what it costs; the observations are a lockstep flight's, every message on time.
"""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

from agent.controller import Observation
from swarm_common.scenario import Scenario, load_scenario
from swarm_common.world import make_world

GAPS_MS = (0.0, 1.0, 10.0, 30.0, 95.0)  # 95 ms: what an agent of a 10 Hz loop sleeps between its steps


def record_observations(scenario: Scenario, seed: int, drone: int = 0, solver: str | None = None) -> list[Observation]:
    """Every observation drone ``drone`` (an index) sees in a lockstep in-process flight of ``scenario``."""
    from agent.factory import make_controller
    from simulator.flight import DecentralizedPolicy, fly

    world = make_world(scenario, seed)
    controllers = [make_controller("nmpc", scenario, solver=solver) for _ in range(scenario.swarm.n_agents)]
    seen: list[Observation] = []
    watched = controllers[drone]
    compute = watched.compute

    def recording(obs: Observation):
        seen.append(obs)
        return compute(obs)

    watched.compute = recording
    fly(world, DecentralizedPolicy(controllers, world))
    return seen


def replay(scenario: Scenario, observations: list[Observation], gap_s: float, solver: str | None = None) -> np.ndarray:
    """CPU seconds of each ``compute`` of a fresh controller over ``observations``, each after ``gap_s`` s idle."""
    from agent.factory import make_controller

    controller = make_controller("nmpc", scenario, solver=solver)  # (as an agent's: the scenario's solver, compiled)
    times = np.empty(len(observations))
    for i, obs in enumerate(observations):
        if gap_s > 0:
            time.sleep(gap_s)
        start = time.thread_time()
        controller.compute(obs)
        times[i] = time.thread_time() - start
    return times


def step_rows(times_by_gap: dict[float, np.ndarray]) -> list[dict]:
    """A row per gap: CPU median, p90, mean (ms) and the median over the back-to-back one's (gap 0;
    None without it)."""
    rows = []
    for gap_ms, times in times_by_gap.items():
        ms = times * 1e3
        rows.append({"gap_ms": gap_ms, "steps": int(ms.size), "median_ms": float(np.median(ms)),
                     "p90_ms": float(np.percentile(ms, 90)), "mean_ms": float(ms.mean())})
    back_to_back = next((r["median_ms"] for r in rows if r["gap_ms"] == 0), None)
    for r in rows:
        r["vs_back_to_back"] = r["median_ms"] / back_to_back if back_to_back else None
    return rows


def format_step_table(rows: list[dict]) -> str:
    head = f"{'idle gap ms':>11}{'steps':>7}{'CPU median ms':>15}{'p90':>8}{'mean':>8}{'x back to back':>16}"
    lines = [head, "-" * len(head)]
    for r in rows:
        ratio = f"{r['vs_back_to_back']:16.2f}" if r["vs_back_to_back"] is not None else f"{'':>16}"
        lines.append(f"{r['gap_ms']:11.0f}{r['steps']:7d}{r['median_ms']:15.3f}{r['p90_ms']:8.3f}{r['mean_ms']:8.3f}"
                     f"{ratio}")
    return "\n".join(lines)


def bench_step(scenario_name: str = "swarm-50", seed: int = 3, agents: int = 5, max_steps: int = 150,
               gaps_ms: tuple[float, ...] = GAPS_MS, json_path: str | None = None,
               solver: str | None = None) -> list[dict]:
    """Record one drone's observations in a flight of ``agents`` drones (at most ``max_steps``), then
    replay them after each idle gap; print a row per gap, optionally write them to ``json_path``."""
    base = load_scenario(scenario_name)
    scenario = base.with_agents(agents).with_overrides(mission={"duration": max_steps * base.mission.dt})
    load = os.getloadavg()[0]
    wait = max_steps * sum(gaps_ms) / 1e3
    print(f"[bench step] recording cf1's observations: {agents} drone{'s' if agents != 1 else ''} of {scenario_name}, "
          f"seed {seed}, at most {max_steps} steps (load average {load:.2f}); then about {wait:.0f} s of replays "
          "and their idle gaps ...", file=sys.stderr, flush=True)
    observations = record_observations(scenario, seed, solver=solver)
    if not observations:
        raise ValueError(f"{scenario_name}: the flight recorded no step of cf1 (raise --max-steps)")
    neighbours = float(np.mean([len(o.neighbours) for o in observations]))
    print(f"[bench step] {len(observations)} steps recorded, {neighbours:.1f} neighbours a step on average",
          file=sys.stderr, flush=True)
    head = {"scenario": scenario_name, "seed": seed, "agents": agents, "max_steps": max_steps,
            "solver": solver or base.nmpc.solver, "date": time.strftime("%Y-%m-%d %H:%M:%S"), "load_average": load,
            "neighbours_mean": neighbours}
    times_by_gap: dict[float, np.ndarray] = {}
    for gap in gaps_ms:
        print(f"[bench step] {len(observations)} steps, each after {gap:g} ms idle ...", file=sys.stderr, flush=True)
        times_by_gap[gap] = replay(scenario, observations, gap / 1e3, solver)
        if json_path:  # (after each gap: a bench stopped halfway leaves the rows it has)
            write_json(json_path, {**head, "rows": step_rows(times_by_gap)})
    rows = step_rows(times_by_gap)
    print(format_step_table(rows))
    if json_path:
        print(f"wrote {json_path}")
    return rows


def write_json(path: str, data: dict) -> None:
    """``data`` to ``path`` whole or not at all (written beside it, then moved over it)."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as fh:
        json.dump(data, fh, indent=2, allow_nan=False)
    os.replace(tmp, path)
