"""Evolutionary tuning of the PF swarm (CMA-ES), with the paper's fitness.

fitness = 0.1 * Phi_order + Phi_agent_safety + Phi_obs_safety (each a run mean, <= 1 each),
averaged over ``seeds`` random forests that are the same for every candidate (common random
numbers). The optimiser state is pickled after each generation, so an interrupted run resumes.
"""

from __future__ import annotations

import multiprocessing
import pickle
import sys
import time
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import tomli_w

from swarm_common.cli import ProgressLine
from swarm_common.scenario import PfParams, Scenario

# Search box per parameter (lower, upper); CMA-ES works on the unit cube mapped onto it.
BOUNDS: dict[str, tuple[float, float]] = {
    "p_rep": (0.0, 1.5),
    "r0_fric": (0.0, 10.0),
    "c_fric": (0.0, 0.5),
    "v_fric": (0.0, 2.0),
    "p_fric": (0.0, 10.0),
    "a_fric": (0.0, 2.0),
    "r0_shill": (0.0, 1.0),
    "v_shill": (0.0, 3.0),
    "p_shill": (0.0, 10.0),
    "a_shill": (0.0, 5.0),
}
NAMES = tuple(BOUNDS)
EVAL_SEED_BASE = 1000


def to_params(unit: np.ndarray, base: PfParams) -> PfParams:
    values = {n: lo + float(np.clip(u, 0, 1)) * (hi - lo) for n, u, (lo, hi) in zip(NAMES, unit, BOUNDS.values())}
    return replace(base, **values)


def to_unit(params: PfParams) -> np.ndarray:
    return np.array([(getattr(params, n) - lo) / (hi - lo) for n, (lo, hi) in BOUNDS.items()])


def fitness(scenario: Scenario, params: PfParams, seeds: int) -> float:
    """The paper's PF fitness, averaged over ``seeds`` fixed random worlds (higher is better)."""
    from orchestrator.inprocess import run_inprocess

    tuned = replace(scenario, pf=params)
    scores = []
    for k in range(seeds):
        s = run_inprocess(tuned, "pf", seed=EVAL_SEED_BASE + k, runs_root=None).summary
        scores.append(0.1 * s.mean["order"] + s.mean["agent_safety"] + s.mean["obs_safety"])
    return float(np.mean(scores))


def _evaluate(job: tuple[Scenario, np.ndarray, int]) -> float:
    scenario, unit, seeds = job
    return fitness(scenario, to_params(unit, scenario.pf), seeds)


def _bar(done: int, total: int, best: float, started: float) -> str:
    width = 30
    filled = int(width * done / max(total, 1))
    elapsed = time.perf_counter() - started
    return f"  [{'#' * filled}{'.' * (width - filled)}] gen {done}/{total}  best {best:.4f}  {elapsed:5.0f} s"


def write_overlay(params: PfParams, output: Path, comment: str) -> None:
    output.parent.mkdir(parents=True, exist_ok=True)
    table = {f.name: getattr(params, f.name) for f in fields(params) if f.name in NAMES}
    output.write_text(f"# {comment}\n" + tomli_w.dumps({"pf": table}))


def tune_pf(
    scenario: Scenario,
    generations: int,
    population: int,
    seeds: int,
    state_path: Path,
    output: Path,
    workers: int = 2,
    sigma0: float = 0.15,
) -> tuple[PfParams, float]:
    """Run (or resume) CMA-ES; writes the best parameters as a scenario overlay to ``output``."""
    import cma

    key = (scenario.name, NAMES, population, seeds)
    state = None
    if state_path.is_file():
        with state_path.open("rb") as fh:
            state = pickle.load(fh)
        if state.get("key") != key:
            print(f"{state_path}: state of a different tuning problem; starting afresh", file=sys.stderr)
            state = None
    if state is None:
        es = cma.CMAEvolutionStrategy(
            to_unit(scenario.pf), sigma0, {"bounds": [0, 1], "popsize": population, "verbose": -9, "seed": 1}
        )
        state = {"key": key, "es": es, "generation": 0, "best": fitness(scenario, scenario.pf, seeds),
                 "best_unit": to_unit(scenario.pf)}
        print(f"initial parameters: fitness {state['best']:.4f}", file=sys.stderr)
    else:
        print(f"resuming from {state_path} at generation {state['generation']}", file=sys.stderr)
    es = state["es"]
    started = time.perf_counter()
    ctx = multiprocessing.get_context("spawn")
    line = ProgressLine(log_every=60.0)
    with ctx.Pool(max(1, workers)) as pool:
        while state["generation"] < generations:
            candidates = es.ask()
            scores = pool.map(_evaluate, [(scenario, np.asarray(c), seeds) for c in candidates])
            es.tell(candidates, [-s for s in scores])
            best = int(np.argmax(scores))
            if scores[best] > state["best"]:
                state["best"], state["best_unit"] = scores[best], np.asarray(candidates[best])
            state["generation"] += 1
            state_path.parent.mkdir(parents=True, exist_ok=True)
            with state_path.open("wb") as fh:
                pickle.dump(state, fh)
            line.show(_bar(state["generation"], generations, state["best"], started),
                      final=state["generation"] == generations)
    line.end()
    params = to_params(state["best_unit"], scenario.pf)
    write_overlay(
        params, output,
        f"PF parameters tuned by CMA-ES on {scenario.name}: fitness {state['best']:.4f} "
        f"after {state['generation']} generations x {population}, {seeds} forests each",
    )
    print(f"best fitness {state['best']:.4f}; overlay written to {output}")
    return params, state["best"]
