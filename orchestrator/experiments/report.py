"""An experiment's report, rebuilt from its run records alone: aggregates, ``report.md``, ``results.json``."""

from __future__ import annotations

import json
import os
import platform
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np

from orchestrator.experiments.runner import LOG_NAME, Invocation, RunDone, RunJob, clock_text, is_finished
from orchestrator.experiments.sets import (
    FLIGHT_METRICS, METRICS, MODEL_LABELS, PAPER_LABELS, PAPER_SOURCES, SAFETY_METRICS,
    ExperimentSet, PaperValue,
)
from orchestrator.experiments.sweep import MODELS, flown_by, summary_row
from swarm_common.metrics import Summary
from swarm_common.runrecord import to_json

# ----------------------------------------------------------------------------- aggregation


@dataclass(frozen=True)
class Aggregate:
    """Mean and (population) std over seeds of one metric, plus its range, sum and sample count."""

    mean: float
    std: float
    min: float
    max: float
    total: float
    count: int


def aggregate(values: Iterable[float]) -> Aggregate:
    """Statistics over the finite values (a T of a run that never arrived is NaN and left out)."""
    arr = np.asarray(list(values), dtype=float)
    finite = arr[np.isfinite(arr)]
    if finite.size == 0:
        nan = float("nan")
        return Aggregate(nan, nan, nan, nan, nan, 0)
    return Aggregate(float(finite.mean()), float(finite.std()), float(finite.min()), float(finite.max()),
                     float(finite.sum()), int(finite.size))


@dataclass(frozen=True)
class CellResult:
    """One (case, model) cell over its seeds."""

    case: str
    model: str
    seeds: tuple[int, ...]
    completed: int
    metrics: dict[str, Aggregate]
    run_wall_time: Aggregate
    solve_time_median: Aggregate


def collect_cells(exp: ExperimentSet, jobs: Sequence[RunJob]) -> list[CellResult]:
    """Aggregate the finished runs' metrics.json (and run.json timings) per (case, model)."""
    cells = []
    for case in exp.cases:
        for model in exp.models:
            runs = [j for j in jobs if j.case == case.name and j.model == model and is_finished(j)]
            summaries = [Summary.from_dict(json.loads((j.run_dir / "metrics.json").read_text())) for j in runs]
            infos = [json.loads((j.run_dir / "run.json").read_text()) for j in runs]
            values = [summary_row(s) for s in summaries]
            cells.append(CellResult(
                case=case.name,
                model=model,
                seeds=tuple(j.seed for j in runs),
                completed=sum(s.completed for s in summaries),
                metrics={key: aggregate(v[key] for v in values) for key, _, _ in METRICS},
                run_wall_time=aggregate(i.get("setup_time_s", 0.0) + i.get("wall_time_s", 0.0) for i in infos),
                solve_time_median=aggregate(i.get("solve_time_s", {}).get("median", float("nan")) for i in infos),
            ))
    return cells


# ----------------------------------------------------------------------------- report


def format_aggregate(agg: Aggregate, decimals: int) -> str:
    if agg.count == 0:
        return "n/a"
    return f"{agg.mean:.{decimals}f} ± {agg.std:.{decimals}f}"


def format_paper(value: PaperValue | None) -> str:
    """A paper value as printed there: ``21.56 ± 0.81``, ``20``, or its words."""
    if value is None:
        return "n/a"
    if isinstance(value, str):
        return value
    if isinstance(value, tuple):
        return f"{value[0]:g} ± {value[1]:g}"
    return f"{value:g}"


def metric_table(exp: ExperimentSet, cells: Sequence[CellResult], keys: Sequence[str],
                 extra: Mapping[str, Callable[[CellResult], str]] | None = None) -> list[str]:
    """A markdown table: one row per (case, model), each followed by the paper's row if it has one."""
    spec = {key: (title, decimals) for key, title, decimals in METRICS}
    extra = dict(extra or {})
    header = ["case", "model", *[spec[k][0] for k in keys], *extra]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for cell in cells:
        row = [cell.case, MODEL_LABELS.get(cell.model, cell.model),
               *[format_aggregate(cell.metrics[k], spec[k][1]) for k in keys], *[f(cell) for f in extra.values()]]
        lines.append("| " + " | ".join(row) + " |")
        paper = exp.paper(cell.case, cell.model)
        if paper:
            row = [cell.case, PAPER_LABELS.get(cell.model, f"paper {cell.model}"),
                   *[format_paper(paper.get(k)) for k in keys],
                   *["n/a" for _ in extra]]
            lines.append("| " + " | ".join(f"*{c}*" for c in row) + " |")
    return lines


@dataclass(frozen=True)
class Machine:
    cores: int
    workers: int
    platform: str
    processor: str
    load_at_start: tuple[float, float, float]


def this_machine(workers: int) -> Machine:
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return Machine(os.cpu_count() or 1, workers, platform.platform(), platform.processor() or platform.machine(),
                   tuple(round(x, 2) for x in load))


@dataclass
class ExperimentResult:
    """What an experiment produced, and how much of it this invocation flew."""

    out: Path
    report: Path
    runs_dir: Path
    runs_total: int
    runs_flown: int
    runs_reused: int  # finished before this invocation started
    failures: list[RunDone]
    wall_time: float
    cells: list[CellResult]
    log: list[Invocation] = field(default_factory=list)
    figures: list[Path] = field(default_factory=list)


def write_report(exp: ExperimentSet, seeds: int, cells: Sequence[CellResult], figures: Sequence[Path],
                 result: ExperimentResult, machine: Machine, command: str) -> Path:
    """``report.md``: aggregated tables next to the paper's values, figures, timing, machine."""
    out = result.out
    flown_total = sum(c.run_wall_time.total for c in cells if c.run_wall_time.count)
    drones = "/".join(sorted({str(c.scenario.swarm.n_agents) for c in exp.cases}))
    solvers = "/".join(sorted({flown_by(m, c.scenario)[2].nmpc.solver for c in exp.cases for m in exp.models
                               if MODELS[m][0] == "nmpc"})) or "none"
    log_wall = sum(e.wall_time_s for e in result.log)
    log_runs = sum(e.runs_flown for e in result.log)
    log_workers = "/".join(sorted({str(e.workers) for e in result.log})) or "no"
    log_load = ", ".join(f"{e.load_at_start:.2f}" for e in result.log) or "n/a"
    lines = [
        f"# Experiment `{exp.name}`: {exp.title}",
        "",
        f"Command: `{command}`",
        "",
        f"- cases: {', '.join(c.name for c in exp.cases)}; models: "
        f"{', '.join(MODEL_LABELS.get(m, m) for m in exp.models)}; seeds 0..{seeds - 1} "
        f"({result.runs_total} in-process runs, {drones} drones; NMPC solver {solvers})",
        f"- flying time: {clock_text(log_wall)} wall time ({log_wall:.0f} s) for {log_runs} runs in {len(result.log)} "
        f"invocation(s) on {log_workers} worker(s), load average at their start {log_load} "
        f"(`flying_log` in `results.json` beside this report, a copy of `{LOG_NAME}` in the runs folder; "
        "the cores may be shared with other jobs)",
        f"- this invocation: {clock_text(result.wall_time)} ({result.runs_flown} runs flown, "
        f"{result.runs_reused} reused from the runs folder)"
        + (f", **{len(result.failures)} failed**" if result.failures else ""),
        f"- sum of the per-run wall times (setup + flight, all runs): {flown_total:.0f} s",
        f"- machine: {machine.cores} cores ({machine.processor}, {machine.platform})",
        "",
        "Every cell is mean ± std over seeds (population std) of the per-run values in each run's "
        "`metrics.json` (swarm_common.metrics: series means over [transient, T]; collisions are contact "
        "episodes per run; minimum distances per run). T averages the runs that arrived "
        "(column `arrived`). *Italic* rows are the paper's values (n/a: the paper gives none); the "
        "paper's NMPC is centralized, and it has no decentralized NMPC.",
        "",
        "## Flight quality",
        "",
        *metric_table(exp, cells, FLIGHT_METRICS,
                      {"arrived": lambda c: f"{c.completed}/{len(c.seeds)}"}),
        "",
        "## Safety",
        "",
        *metric_table(exp, cells, SAFETY_METRICS),
        "",
        "## Compute per run",
        "",
        "Solve time: per drone and step for PF and decentralized NMPC, per step for the whole swarm for "
        "centralized NMPC (run.json, median per run).",
        "",
        "| case | model | wall time per run (s) | median solve time per step (ms) |",
        "|---|---|---|---|",
    ]
    for c in cells:
        solve = c.solve_time_median
        solve_text = "n/a" if solve.count == 0 else f"{1e3 * solve.mean:.2f} ± {1e3 * solve.std:.2f}"
        lines.append(f"| {c.case} | {MODEL_LABELS.get(c.model, c.model)} | "
                     f"{format_aggregate(c.run_wall_time, 1)} | {solve_text} |")
    lines += ["", "## Figures", "",
              "Per-tick series recomputed from each run's `trajectory.npz` with "
              "`swarm_common.metrics.series` (inter-agent distances over each drone's K nearest "
              "neighbours, speeds, order, minimum clearance to a cylinder surface); one seed per "
              "controller (the lowest). Bars: mean ± std over seeds, black diamonds the paper's means.", ""]
    for fig in figures:
        rel = os.path.relpath(fig, out)
        lines += [f"![{fig.stem}]({rel})", ""]
    if result.failures:
        lines += ["## Failed runs", ""]
        lines += [f"- {d.job.label}: {d.error}" for d in result.failures]
        lines.append("")
    if exp.name in PAPER_SOURCES:
        lines += ["## Source of the paper's values", "", PAPER_SOURCES[exp.name], ""]
    path = out / "report.md"
    path.write_text("\n".join(lines).rstrip() + "\n")
    return path


def write_results_json(exp: ExperimentSet, seeds: int, cells: Sequence[CellResult], result: ExperimentResult,
                       machine: Machine) -> Path:
    """``results.json``: the same aggregates as report.md, machine-readable."""
    data = {
        "experiment": exp.name,
        "seeds": seeds,
        "cases": [{"name": c.name, "group": c.group, "value": c.value} for c in exp.cases],
        "models": list(exp.models),
        "wall_time_s": result.wall_time,
        "runs_total": result.runs_total,
        "runs_flown": result.runs_flown,
        "failures": [{"run": d.job.label, "error": d.error} for d in result.failures],
        "flying_log": [asdict(e) for e in result.log],
        "machine": asdict(machine),
        "cells": [asdict(c) for c in cells],
        "paper": {f"{case}/{model}": exp.paper(case, model) for case in (c.name for c in exp.cases)
                  for model in exp.models if exp.paper(case, model)},
    }
    path = result.out / "results.json"
    path.write_text(to_json(data))
    return path
