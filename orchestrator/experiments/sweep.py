"""``swarm sweep``: seeds x scenarios x models (x plants) in-process, aggregated as mean +- std per cell."""

from __future__ import annotations

import sys

import numpy as np

from orchestrator.inprocess import run_inprocess
from swarm_common.metrics import Summary
from swarm_common.runrecord import to_json
from swarm_common.scenario import PLANTS, Scenario, load_scenario
from swarm_common.schema import ConfigError

# model: (controller, mode, NMPC solver; None: the scenario's)
MODELS = {"pf": ("pf", "decentralized", None), "nmpc-decentralized": ("nmpc", "decentralized", None),
          "nmpc-centralized": ("nmpc", "centralized", None),
          "nmpc-decentralized-fatrop": ("nmpc", "decentralized", "fatrop"),
          "nmpc-centralized-fatrop": ("nmpc", "centralized", "fatrop")}
DEFAULT_MODELS = ("pf", "nmpc-decentralized", "nmpc-centralized")


def flown_by(model: str, scenario: Scenario) -> tuple[str, str, Scenario]:
    """(controller, mode, scenario with the model's NMPC solver) of a model name."""
    controller, mode, solver = MODELS[model]
    return controller, mode, scenario.with_overrides(nmpc={"solver": solver}) if solver else scenario


def summary_row(s: Summary) -> dict:
    """One run's metrics as a flat row (mission facts plus the mean of every metric series)."""
    return dict(T=s.T, completed=s.completed, agent_collisions=s.agent_collisions,
                obstacle_collisions=s.obstacle_collisions, min_agent=s.min_agent_distance,
                min_obs=s.min_obstacle_clearance, tracking_median=s.tracking_median, tracking_p99=s.tracking_p99,
                **s.mean)


def sweep(scenarios: list[str], seeds: int, models: list[str], plants: tuple[str, ...] = (PLANTS[0],)) -> list[dict]:
    """One row per scenario, model, plant (``realism.plant``) and seed 0..seeds-1."""
    rows = []
    total, done = len(scenarios) * len(models) * len(plants) * seeds, 0
    for name in scenarios:
        for plant in plants:
            sc = load_scenario(name).with_overrides(realism={"plant": plant})
            for model in models:
                controller, mode, flown = flown_by(model, sc)
                for seed in range(seeds):
                    s = run_inprocess(flown, controller, mode, seed=seed, runs_root=None).summary
                    rows.append(dict(scenario=name, model=model, plant=plant, seed=seed, **summary_row(s)))
                    done += 1
                    print(f"[sweep {done}/{total}] {name} {model} {plant} seed {seed}: T {s.T:.2f} s, "
                          f"order {s.mean['order']:.3f}, collisions {s.agent_collisions}/{s.obstacle_collisions}, "
                          f"tracking p99 {s.tracking_p99 * 100:.1f} cm", file=sys.stderr, flush=True)
    return rows


def table(rows: list[dict]) -> str:
    plants = len({r.get("plant", PLANTS[0]) for r in rows}) > 1
    out = ["| case | model | " + ("plant | " if plants else "") + "T (s) | E_d | E_v | Phi_order | "
           "collisions agent/obstacle | min obstacle clearance (m)" + (" | min inter-agent distance (m) | tracking "
           "median / p99 (cm)" if plants else "") + " |",
           "|---|---|" + ("---|" if plants else "") + "---|---|---|---|---|---|" + ("---|---|" if plants else "")]
    cells = dict.fromkeys((r["scenario"], r["model"], r.get("plant", PLANTS[0])) for r in rows)
    for scenario, model, plant in cells:
        r = [x for x in rows if x["scenario"] == scenario and x["model"] == model and x.get("plant", PLANTS[0]) == plant]
        col = lambda k: np.array([x[k] for x in r], dtype=float)  # noqa: E731
        pm = lambda k: f"{np.nanmean(col(k)):.3f} ± {np.nanstd(col(k)):.3f}"  # noqa: E731
        line = (f"| {scenario} | {model} | " + (f"{plant} | " if plants else "")
                + f"{np.nanmean(col('T')):.2f} ± {np.nanstd(col('T')):.2f} | {pm('E_d')} "
                f"| {pm('E_v')} | {pm('order')} | {int(col('agent_collisions').sum())}/"
                f"{int(col('obstacle_collisions').sum())} | {col('min_obs').min():.3f} |")
        if plants:
            line += (f" {col('min_agent').min():.3f} | {np.nanmedian(col('tracking_median')) * 100:.2f} / "
                     f"{np.nanmax(col('tracking_p99')) * 100:.2f} |")
        out.append(line)
    return "\n".join(out)


def run_sweep(scenarios: list[str], seeds: int, models: list[str], json_path: str | None,
              plants: tuple[str, ...] = (PLANTS[0],)) -> None:
    if "crazyflow" in plants:
        import importlib.util

        if importlib.util.find_spec("crazyflow") is None:  # before a single run: nothing flown is lost
            raise ConfigError("--plants crazyflow needs the physics extra: pip install -e '.[physics]'")
    rows = sweep(scenarios, seeds, models, plants)
    print(table(rows))
    if json_path:
        with open(json_path, "w") as fh:
            fh.write(to_json(rows))
