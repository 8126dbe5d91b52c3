"""``swarm bench solver``: NMPC solve times over closed-loop flights through forest-c.

For each case the swarm flies with the fast solver (fatrop); IPOPT solves exactly the same
problems (same parameters, bounds and warm start) alongside, without being applied, so the
two columns compare like with like. Times are wall-clock per solve, one thread.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass

import numpy as np

from agent.nmpc.solver import make_solver
from simulator.flight import DecentralizedPolicy, fly
from swarm_common.scenario import Scenario, load_scenario
from swarm_common.world import make_world


@dataclass
class Case:
    name: str
    mode: str
    agents: int
    horizon: int
    default_steps: int | None = None  # cap for the cases whose every solve is expensive


DEFAULT_CASES = [
    Case("local P=20", "decentralized", 5, 20),
    Case("local P=40", "decentralized", 5, 40),
    Case("central N=5 P=20", "centralized", 5, 20),
    Case("central N=10 P=20", "centralized", 10, 20, 100),
    Case("central N=20 P=20", "centralized", 20, 20, 40),
]


def percentiles(times: list[float]) -> dict[str, float]:
    arr = np.asarray(times) * 1e3
    return {"median_ms": float(np.median(arr)), "p90_ms": float(np.percentile(arr, 90)),
            "p99_ms": float(np.percentile(arr, 99)), "max_ms": float(arr.max()), "solves": int(arr.size)}


def case_scenario(base: Scenario, case: Case, max_steps: int | None) -> Scenario:
    side = (case.agents / 5) ** (1 / 3)
    duration = base.mission.duration if max_steps is None else max_steps * base.mission.dt
    return base.with_overrides(
        swarm={"n_agents": case.agents},
        start={"size": [side, max(1.0, side * 2), side]},
        nmpc={"horizon": case.horizon},
        mission={"duration": duration},
    )


def run_case(base: Scenario, case: Case, seed: int, max_steps: int | None, compile: bool | None) -> dict:
    from agent.nmpc.local import LocalNmpcController
    from orchestrator.central import CentralizedPolicy

    scenario = case_scenario(base, case, max_steps)
    world = make_world(scenario, seed)
    prm = scenario.nmpc
    if case.mode == "decentralized":
        controllers = [LocalNmpcController(scenario, "fatrop", compile) for _ in range(case.agents)]
        shadow = make_solver(controllers[0].shape, "ipopt", prm.max_iter, compile)
        cores = [c.core for c in controllers]
        policy = DecentralizedPolicy(controllers, world)
    else:
        policy = CentralizedPolicy(world, "fatrop", compile)
        shadow = make_solver(policy.solver.shape, "ipopt", prm.max_iter, compile)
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
    out = {"case": case.name, "mode": case.mode, "agents": case.agents, "horizon": case.horizon,
           "steps": result.steps, "completed": result.completed,
           "fatrop": percentiles(fast), "ipopt": percentiles(ref),
           "fatrop_iterations_median": float(np.median(fast_iters)),
           "ipopt_failures": int(sum(not r.success for core in cores for r in core.shadow_results))}
    out["ratio_median"] = out["ipopt"]["median_ms"] / out["fatrop"]["median_ms"]
    return out


def format_table(rows: list[dict]) -> str:
    head = (f"{'case':<20}{'steps':>6}  {'solver':<7}{'median':>8}{'p90':>8}{'p99':>8}{'max':>8}  ms"
            f"   ipopt/fatrop (median)")
    lines = [head, "-" * len(head)]
    for r in rows:
        for solver in ("fatrop", "ipopt"):
            s = r[solver]
            ratio = f"   {r['ratio_median']:.1f}x" if solver == "fatrop" else ""
            label = r["case"] if solver == "fatrop" else ""
            steps = str(r["steps"]) if solver == "fatrop" else ""
            lines.append(f"{label:<20}{steps:>6}  {solver:<7}{s['median_ms']:8.2f}{s['p90_ms']:8.2f}"
                         f"{s['p99_ms']:8.2f}{s['max_ms']:8.2f}{ratio}")
    return "\n".join(lines)


def bench_solver(scenario_name: str = "forest-c", seed: int = 3, cases: list[str] | None = None,
                 max_steps: int | None = None, json_path: str | None = None,
                 compile: bool | None = None) -> list[dict]:
    base = load_scenario(scenario_name)
    selected = [c for c in DEFAULT_CASES if cases is None or c.name in cases]
    if cases and not selected:
        raise ValueError(f"no such case; known: {', '.join(c.name for c in DEFAULT_CASES)}")
    rows = []
    for case in selected:
        print(f"[bench] {case.name}: flying {scenario_name} seed {seed} ...", file=sys.stderr, flush=True)
        rows.append(run_case(base, case, seed, max_steps or case.default_steps, compile))
        print(format_table(rows[-1:]).splitlines()[-2], file=sys.stderr)
    print(format_table(rows))
    if json_path:
        with open(json_path, "w") as fh:
            json.dump({"scenario": scenario_name, "seed": seed, "results": rows}, fh, indent=2)
        print(f"wrote {json_path}")
    return rows
