"""``swarm sweep``: seeds x scenarios x models in-process, aggregated as mean +- std per cell."""

from __future__ import annotations

import json
import sys

import numpy as np

from orchestrator.inprocess import run_inprocess
from swarm_common.metrics import Summary
from swarm_common.scenario import load_scenario

MODELS = {"pf": ("pf", "decentralized"), "nmpc-decentralized": ("nmpc", "decentralized"),
          "nmpc-centralized": ("nmpc", "centralized")}


def summary_row(s: Summary) -> dict:
    """One run's metrics as a flat row (mission facts plus the mean of every metric series)."""
    return dict(T=s.T, completed=s.completed, agent_collisions=s.agent_collisions,
                obstacle_collisions=s.obstacle_collisions, min_agent=s.min_agent_distance,
                min_obs=s.min_obstacle_clearance, **s.mean)


def sweep(scenarios: list[str], seeds: int, models: list[str]) -> list[dict]:
    rows = []
    for name in scenarios:
        sc = load_scenario(name)
        for model in models:
            controller, mode = MODELS[model]
            for seed in range(seeds):
                s = run_inprocess(sc, controller, mode, seed=seed, runs_root=None).summary
                rows.append(dict(scenario=name, model=model, seed=seed, **summary_row(s)))
                print(f"[sweep] {name} {model} seed {seed}: T {s.T:.2f} s, order {s.mean['order']:.3f}, "
                      f"collisions {s.agent_collisions}/{s.obstacle_collisions}", file=sys.stderr, flush=True)
    return rows


def table(rows: list[dict]) -> str:
    out = ["| case | model | T (s) | E_d | E_v | Phi_order | collisions agent/obstacle | min obstacle clearance (m) |",
           "|---|---|---|---|---|---|---|---|"]
    cells = dict.fromkeys((r["scenario"], r["model"]) for r in rows)
    for scenario, model in cells:
        r = [x for x in rows if x["scenario"] == scenario and x["model"] == model]
        col = lambda k: np.array([x[k] for x in r], dtype=float)  # noqa: E731
        pm = lambda k: f"{np.nanmean(col(k)):.3f} ± {np.nanstd(col(k)):.3f}"  # noqa: E731
        out.append(f"| {scenario} | {model} | {np.nanmean(col('T')):.2f} ± {np.nanstd(col('T')):.2f} | {pm('E_d')} "
                   f"| {pm('E_v')} | {pm('order')} | {int(col('agent_collisions').sum())}/"
                   f"{int(col('obstacle_collisions').sum())} | {col('min_obs').min():.3f} |")
    return "\n".join(out)


def run_sweep(scenarios: list[str], seeds: int, models: list[str], json_path: str | None) -> None:
    rows = sweep(scenarios, seeds, models)
    print(table(rows))
    if json_path:
        with open(json_path, "w") as fh:
            json.dump(rows, fh, indent=1)
