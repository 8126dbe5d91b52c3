"""In-process runs: build the policy for (controller, mode), fly, write the run record."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agent.factory import check_kind, controller_label, make_controller
from simulator.flight import DecentralizedPolicy, SwarmPolicy, fly, print_progress
from swarm_common.metrics import Summary
from swarm_common.runrecord import new_run_dir, write_run
from swarm_common.scenario import Scenario
from swarm_common.world import World, make_world

MODES = ("decentralized", "centralized")


def make_policy(world: World, controller: str, mode: str) -> SwarmPolicy:
    """The swarm policy of a run: per-drone PF or local NMPC, or the centralized NMPC."""
    scenario, n = world.scenario, world.scenario.swarm.n_agents
    check_kind(controller)
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; choose one of {', '.join(MODES)}")
    if controller != "nmpc" and mode != "decentralized":
        raise ValueError(f"the centralized mode runs the NMPC; {controller} flies --mode decentralized")
    if mode == "decentralized":
        return DecentralizedPolicy([make_controller(controller, scenario) for _ in range(n)], world)
    from agent.nmpc.central import CentralizedPolicy  # on demand, as in make_controller

    return CentralizedPolicy(world)


@dataclass
class RunOutcome:
    run_dir: Path | None
    summary: Summary
    wall_time: float
    view: Any = None  # a web viewer still serving (the command calls finish_view after its output)


def timing_stats(solve_time: np.ndarray, status: np.ndarray | None = None) -> dict[str, float]:
    """Median, p90, p99 and max of per-step solve times (seconds), over all drones; with ``status``,
    over the steps with a solve on record only (status -1: no telemetry came, or the setpoint did not
    fly; counted as 0 s they made an overloaded run's median 0)."""
    flat = np.asarray(solve_time, dtype=float)[:-1].ravel()
    if status is not None:
        flat = flat[np.asarray(status)[:-1].ravel() >= 0]
    if flat.size == 0:
        return {}
    return {
        "median": float(np.median(flat)),
        "p90": float(np.percentile(flat, 90)),
        "p99": float(np.percentile(flat, 99)),
        "max": float(flat.max()),
    }


def run_inprocess(
    scenario: Scenario,
    controller: str,
    mode: str = "decentralized",
    seed: int | None = None,
    runs_root: Path | str | None = "runs",
    progress: bool = False,
    view: str = "none",
    web_port: int | None = None,
) -> RunOutcome:
    """Fly one in-process run and (unless ``runs_root`` is None) write its run record.

    ``view`` other than none replays the record into Rerun (orchestrator/view/rerun_view.py) afterwards.
    """
    world = make_world(scenario, seed)
    start = time.perf_counter()
    policy = make_policy(world, controller, mode)
    setup = time.perf_counter() - start
    result = fly(world, policy, print_progress() if progress else None)
    status = result.trajectory.extra["status"][:-1]
    info = {
        "controller": controller,
        "solver": scenario.nmpc.solver if controller == "nmpc" else None,
        "mode": mode,
        "runtime": "in-process",
        "seed": world.seed,
        "scenario": scenario.name,
        "completed": result.completed,
        "steps": result.steps,
        "setup_time_s": setup,
        "wall_time_s": result.wall_time,
        "solve_time_s": timing_stats(result.trajectory.extra["solve_time"], result.trajectory.extra["status"]),
        "status_counts": {str(code): int((status == code).sum()) for code in np.unique(status)},
    }
    resolved = world.resolved_scenario()
    if runs_root is None:
        from swarm_common.metrics import MetricParams, summarize

        tr = result.trajectory
        summary = summarize(tr.t, tr.pos, tr.vel, world.obstacles, MetricParams.from_scenario(resolved),
                            acc=tr.acc_cmd, dt=resolved.mission.dt)
        return RunOutcome(None, summary, result.wall_time)
    run_dir = new_run_dir(runs_root, scenario.name, controller_label(controller), mode, world.seed)
    summary = write_run(run_dir, resolved, world.obstacles, result.trajectory, info)
    sink = None
    if view != "none":
        from orchestrator.view.rerun_view import build_recording, end_view

        sink = end_view(build_recording(run_dir, view, web_port))
    return RunOutcome(run_dir, summary, result.wall_time, view=sink)
