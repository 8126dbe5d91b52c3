"""``swarm experiment density|scalability|compare``: the paper's simulation experiments as reports.

Each experiment flies every (case, model, seed) in-process, in parallel over a spawn pool, and
keeps every run record under ``<runs>/<case>-<model>-s<seed>/``. A run whose record is complete
and matches its case (controller, mode, seed and the resolved world) is never flown again, so an
interrupted experiment resumes where it stopped. The report (``report.md``, ``results.json`` and
figures) is rebuilt from the run records alone.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import platform
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Mapping, Sequence, TextIO

import numpy as np

from orchestrator.sweep import MODELS, summary_row
from swarm_common.metrics import Summary
from swarm_common.scenario import Scenario, load_scenario
from swarm_common.world import make_world

MODEL_LABELS: dict[str, str] = {
    "pf": "PF",
    "nmpc-centralized": "NMPC centralized",
    "nmpc-decentralized": "NMPC decentralized",
}
# Rough relative cost of one run, to start the slow ones first (shorter tail on the pool).
PAPER_LABELS = {"pf": "paper PF", "nmpc-centralized": "paper NMPC (centralized)"}
MODEL_COST = {"nmpc-centralized": 3, "nmpc-decentralized": 2, "pf": 1}

# Every metric of swarm_common.metrics.Summary, as flattened by orchestrator.sweep.summary_row:
# (key, column title, decimals).
METRICS: tuple[tuple[str, str, int], ...] = (
    ("T", "T (s)", 2),
    ("E_d", "E_d", 3),
    ("R_d", "R_d", 3),
    ("E_v", "E_v", 3),
    ("R_v", "R_v", 3),
    ("order", "Phi_order", 3),
    ("agent_safety", "Phi_agent_safety", 4),
    ("obs_safety", "Phi_obs_safety", 4),
    ("agent_collisions", "agent collisions", 1),
    ("obstacle_collisions", "obstacle collisions", 1),
    ("min_agent", "min agent distance (m)", 3),
    ("min_obs", "min obstacle clearance (m)", 3),
)
FLIGHT_METRICS = ("T", "E_d", "R_d", "E_v", "R_v", "order")
SAFETY_METRICS = ("agent_safety", "obs_safety", "agent_collisions", "obstacle_collisions",
                  "min_agent", "min_obs")

GROUP_AXES = {"density": "obstacle density (1/m²)", "d_ref": "d_ref (m)", "v_ref": "v_ref (m/s)",
              "compare": "scenario"}

# A paper value: (mean, std), a mean alone, or a qualitative statement.
PaperValue = tuple[float, float] | float | str

# The paper's numbers, keyed by (experiment set, case, model). The paper's NMPC is centralized
# ("We formulated a centralized version of the model", Methods), so it is filed under
# nmpc-centralized; the paper has no decentralized NMPC. Sources:
# - density: ../shared/reference/model-notes.md, "Paper results to reproduce (simulation,
#   mean +- std)" (T, E_v, Phi_order, collisions); Phi_obs_safety of PF from the preprint,
#   section 2.2.
# - compare: model-notes.md, same section, "Single comparison run (density 0.20)" (one run);
#   Phi_order, the safeties and the minimum obstacle distance of that run from preprint section 2.1.
# - scalability: the notes give none; preprint section 2.3 (NMPC only; the PF results are in
#   Supplementary Tables 6 and 7, which the preprint text does not contain).
PAPER_VALUES: dict[tuple[str, str, str], dict[str, PaperValue]] = {
    ("density", "forest-a", "pf"): {"T": (21.56, 0.81), "E_v": (0.08, 0.07), "order": (0.98, 0.03),
                                    "obs_safety": (1.0, 0.0), "agent_collisions": "none",
                                    "obstacle_collisions": "none"},
    ("density", "forest-b", "pf"): {"T": (25.35, 2.46), "E_v": (0.21, 0.11), "order": (0.92, 0.08),
                                    "obs_safety": (0.9998, 0.0006), "obstacle_collisions": "few hits"},
    ("density", "forest-c", "pf"): {"T": (27.48, 2.43), "E_v": (0.25, 0.11), "order": (0.81, 0.08),
                                    "obs_safety": (0.9999, 0.0002), "obstacle_collisions": "few hits"},
    ("density", "forest-a", "nmpc-centralized"): {"T": (20.47, 0.22), "E_v": (0.01, 0.01),
                                                  "order": (0.99, 0.01), "agent_collisions": "none",
                                                  "obstacle_collisions": "none"},
    ("density", "forest-b", "nmpc-centralized"): {"T": (20.54, 0.21), "E_v": (0.01, 0.01),
                                                  "order": (0.98, 0.02), "agent_collisions": "none",
                                                  "obstacle_collisions": "none"},
    ("density", "forest-c", "nmpc-centralized"): {"T": (20.72, 0.28), "E_v": (0.01, 0.01),
                                                  "order": (0.98, 0.02), "agent_collisions": "none",
                                                  "obstacle_collisions": "none"},
    ("compare", "forest-c", "pf"): {"T": 34.1, "E_d": 0.27, "R_d": 0.90, "E_v": 0.39, "R_v": 0.47,
                                    "order": (0.78, 0.17), "agent_safety": (1.0, 0.0), "obs_safety": (1.0, 0.0),
                                    "min_obs": 0.14},
    ("compare", "forest-c", "nmpc-centralized"): {"T": 21.5, "E_d": 0.11, "R_d": 0.56, "E_v": 0.03,
                                                  "R_v": 0.08, "order": (0.98, 0.02), "agent_safety": (1.0, 0.0),
                                                  "obs_safety": (1.0, 0.0), "min_obs": 0.03},
    ("scalability", "dref-0.5", "nmpc-centralized"): {"T": 20.0, "E_d": (0.05, 0.06), "agent_collisions": "none",
                                                      "obstacle_collisions": "none"},
    ("scalability", "dref-1.0", "nmpc-centralized"): {"T": 21.0, "E_d": (0.01, 0.02), "agent_collisions": "none",
                                                      "obstacle_collisions": "none"},
    ("scalability", "dref-1.5", "nmpc-centralized"): {"T": 21.2, "E_d": (0.02, 0.03), "agent_collisions": "none",
                                                      "obstacle_collisions": "none"},
    ("scalability", "vref-0.5", "nmpc-centralized"): {"R_d": (0.13, 0.11), "agent_collisions": "none",
                                                      "obstacle_collisions": "none"},
    ("scalability", "vref-1.0", "nmpc-centralized"): {"R_d": (0.19, 0.03), "agent_collisions": "none",
                                                      "obstacle_collisions": "none"},
    ("scalability", "vref-1.5", "nmpc-centralized"): {"R_d": (0.46, 0.05), "agent_collisions": "none",
                                                      "obstacle_collisions": "none"},
}

PAPER_SOURCES = {
    "density": "`../shared/reference/model-notes.md`, *Paper results to reproduce* (T, E_v, Phi_order, "
               "collisions; 10 runs per case); PF Phi_obs_safety: preprint section 2.2.",
    "compare": "`../shared/reference/model-notes.md`, *Single comparison run (density 0.20)*: one run on "
               "forest C, not an average over seeds (T, E_d, R_d, E_v, R_v); Phi_order (mean ± std over time), "
               "the safeties and the minimum obstacle distance of that run: preprint section 2.1.",
    "scalability": "Preprint section 2.3 (NMPC only; the notes give none, and the paper's PF numbers are in "
                   "its Supplementary Tables 6 and 7, which the preprint text does not contain).",
}


@dataclass(frozen=True)
class Case:
    """One world of an experiment: ``group`` names the swept quantity, ``value`` its value."""

    name: str
    scenario: Scenario
    group: str
    value: float | None = None


@dataclass(frozen=True)
class ExperimentSet:
    """What an experiment flies: cases x models, with the paper's values looked up by ``name``."""

    name: str
    title: str
    cases: tuple[Case, ...]
    models: tuple[str, ...]

    def groups(self) -> dict[str, list[Case]]:
        out: dict[str, list[Case]] = {}
        for case in self.cases:
            out.setdefault(case.group, []).append(case)
        return out

    def paper(self, case: str, model: str) -> dict[str, PaperValue]:
        return PAPER_VALUES.get((self.name, case, model), {})


ALL_MODELS = ("pf", "nmpc-centralized", "nmpc-decentralized")
# The paper ran its sweeps with PF and its (centralized) NMPC (section 2.3, Supplementary Fig. 2).
SCALABILITY_MODELS = ("pf", "nmpc-centralized")


def density_set(models: Sequence[str] = ALL_MODELS) -> ExperimentSet:
    """Paper section 2.2 / Fig. 3: forests A, B, C (0.06, 0.12, 0.20 cylinders per m²)."""
    cases = []
    for name in ("forest-a", "forest-b", "forest-c"):
        sc = load_scenario(name)
        cases.append(Case(name, sc, "density", sc.obstacles.density))
    return ExperimentSet("density", "Obstacle density (paper section 2.2, Fig. 3)", tuple(cases), tuple(models))


def scalability_set(models: Sequence[str] = SCALABILITY_MODELS) -> ExperimentSet:
    """Paper section 2.3 / Fig. 4: d_ref in {0.5, 1.0, 1.5} m and v_ref in {0.5, 1.0, 1.5} m/s."""
    cases = []
    for value in ("0.5", "1.0", "1.5"):
        sc = load_scenario(f"dref-{value}")
        cases.append(Case(sc.name, sc, "d_ref", sc.mission.d_ref))
    for value in ("0.5", "1.0", "1.5"):
        sc = load_scenario(f"vref-{value}")
        cases.append(Case(sc.name, sc, "v_ref", sc.mission.v_ref))
    return ExperimentSet("scalability", "Scalability in d_ref and v_ref (paper section 2.3, Fig. 4)",
                         tuple(cases), tuple(models))


def compare_set(scenario: str = "forest-c", models: Sequence[str] = ALL_MODELS) -> ExperimentSet:
    """Paper section 2.1 / Fig. 2: PF vs NMPC (centralized and decentralized) on one scenario."""
    sc = load_scenario(scenario)
    return ExperimentSet("compare", f"PF vs NMPC on {sc.name} (paper section 2.1, Fig. 2)",
                         (Case(sc.name, sc, "compare"),), tuple(models))


SETS: dict[str, Callable[..., ExperimentSet]] = {
    "density": density_set, "scalability": scalability_set, "compare": compare_set,
}


# ----------------------------------------------------------------------------- runs


@dataclass(frozen=True)
class RunJob:
    """One run of an experiment and the folder its record lives in."""

    case: str
    model: str
    seed: int
    scenario: Scenario
    run_dir: Path

    @property
    def label(self) -> str:
        return f"{self.case} {self.model} s{self.seed}"


@dataclass(frozen=True)
class RunDone:
    job: RunJob
    wall_time: float
    error: str | None = None


def plan_jobs(exp: ExperimentSet, seeds: int, runs_dir: Path) -> list[RunJob]:
    """Every (case, model, seed) of the experiment, slowest models first."""
    for model in exp.models:
        if model not in MODELS:
            raise ValueError(f"unknown model {model!r}; choose from {', '.join(MODELS)}")
    jobs = [RunJob(case.name, model, seed, case.scenario, runs_dir / f"{case.name}-{model}-s{seed}")
            for case in exp.cases for model in exp.models for seed in range(seeds)]
    return sorted(jobs, key=lambda j: -MODEL_COST.get(j.model, 0))


def is_finished(job: RunJob) -> bool:
    """True if the job's run record is complete and was flown for exactly this case."""
    run = job.run_dir
    try:
        json.loads((run / "metrics.json").read_text())
        info = json.loads((run / "run.json").read_text())
        recorded = (run / "scenario.toml").read_text()
    except (OSError, ValueError):  # missing, torn or not text (UnicodeDecodeError, JSONDecodeError)
        return False
    controller, mode = MODELS[job.model]
    if (info.get("controller"), info.get("mode"), info.get("seed")) != (controller, mode, job.seed):
        return False
    return recorded == make_world(job.scenario, job.seed).resolved_scenario().to_toml()


def fly_job(job: RunJob) -> RunDone:
    """Fly one run in a pool worker; the record appears at ``job.run_dir`` only once complete."""
    from orchestrator.inprocess import run_inprocess

    partial = job.run_dir.parent / ".partial" / job.run_dir.name
    shutil.rmtree(partial, ignore_errors=True)
    controller, mode = MODELS[job.model]
    started = time.perf_counter()
    try:
        outcome = run_inprocess(job.scenario, controller, mode, seed=job.seed, runs_root=partial)
    except Exception as exc:  # a failed run is reported, and must not stop the other runs
        shutil.rmtree(partial, ignore_errors=True)
        return RunDone(job, time.perf_counter() - started, f"{type(exc).__name__}: {exc}")
    shutil.rmtree(job.run_dir, ignore_errors=True)
    outcome.run_dir.rename(job.run_dir)
    shutil.rmtree(partial, ignore_errors=True)
    return RunDone(job, time.perf_counter() - started)


def _clock(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--"
    minutes, secs = divmod(int(round(seconds)), 60)
    return f"{minutes // 60}:{minutes % 60:02d}:{secs:02d}" if minutes >= 60 else f"{minutes}:{secs:02d}"


class ProgressBar:
    """``[#####.....] 12/90 runs  elapsed 1:23  ETA 4:10`` on stderr, redrawn in place."""

    def __init__(self, total: int, reused: int, stream: TextIO | None = None, width: int = 30) -> None:
        self.total, self.done, self.reused = total, reused, reused
        self.stream, self.width = stream or sys.stderr, width
        self.started = time.perf_counter()

    def update(self, last: str = "") -> None:
        elapsed = time.perf_counter() - self.started
        flown = self.done - self.reused
        remaining = self.total - self.done
        eta = elapsed / flown * remaining if flown else float("nan")
        filled = int(self.width * self.done / max(self.total, 1))
        self.stream.write(f"\r  [{'#' * filled}{'.' * (self.width - filled)}] {self.done}/{self.total} runs  "
                          f"elapsed {_clock(elapsed)}  ETA {_clock(eta if remaining else 0.0)}  {last:<32}")
        self.stream.flush()

    def advance(self, last: str) -> None:
        self.done += 1
        self.update(last)

    def close(self) -> None:
        self.stream.write("\n")
        self.stream.flush()


def fly_pending(pending: Sequence[RunJob], total: int, workers: int, progress: bool = True) -> list[RunDone]:
    """Fly the pending jobs (of ``total``) on a spawn pool; returns the failed runs."""
    bar = ProgressBar(total, total - len(pending)) if progress else None
    if bar:
        print(f"{total} runs: {total - len(pending)} already done, {len(pending)} to fly "
              f"on {min(workers, max(len(pending), 1))} workers", file=sys.stderr)
        bar.update()
    failures: list[RunDone] = []
    if pending:
        ctx = multiprocessing.get_context("spawn")
        try:
            with ctx.Pool(max(1, min(workers, len(pending)))) as pool:
                for done in pool.imap_unordered(fly_job, pending):
                    if done.error:
                        failures.append(done)
                    if bar:
                        bar.advance(("FAILED " if done.error else "") + done.job.label)
        except KeyboardInterrupt:
            if bar:
                bar.close()
            print("interrupted: finished runs are kept; run the same command again to resume", file=sys.stderr)
            raise
    if bar:
        bar.close()
    for done in failures:
        print(f"run {done.job.label} failed: {done.error}", file=sys.stderr)
    return failures


@dataclass(frozen=True)
class Invocation:
    """One invocation that flew runs, as kept in ``<runs>/experiment-log.json``."""

    started: str
    wall_time_s: float
    runs_flown: int
    workers: int
    cores: int
    load_at_start: float


LOG_NAME = "experiment-log.json"


def read_log(runs_dir: Path) -> list[Invocation]:
    """The invocations that flew runs into ``runs_dir`` (empty if there is no readable log)."""
    path = runs_dir / LOG_NAME
    if not path.is_file():
        return []
    try:
        return [Invocation(**entry) for entry in json.loads(path.read_text())]
    except (json.JSONDecodeError, TypeError):
        return []


def append_log(runs_dir: Path, entry: Invocation) -> list[Invocation]:
    """Add an invocation to the flying log: the report's record of how long the runs took."""
    log = [*read_log(runs_dir), entry]
    (runs_dir / LOG_NAME).write_text(json.dumps([asdict(e) for e in log], indent=1))
    return log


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
    runs_shown = os.path.relpath(result.runs_dir, out)
    flown_total = sum(c.run_wall_time.total for c in cells if c.run_wall_time.count)
    drones = "/".join(sorted({str(c.scenario.swarm.n_agents) for c in exp.cases}))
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
        f"({result.runs_total} in-process runs, {drones} drones)",
        f"- flying time: {_clock(log_wall)} wall time ({log_wall:.0f} s) for {log_runs} runs in {len(result.log)} "
        f"invocation(s) on {log_workers} worker(s), load average at their start {log_load} "
        f"(from `{runs_shown}/{LOG_NAME}`; the cores may be shared with other jobs)",
        f"- this invocation: {_clock(result.wall_time)} ({result.runs_flown} runs flown, "
        f"{result.runs_reused} reused from `{runs_shown}/`)"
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
    path.write_text(json.dumps(data, indent=1, allow_nan=True))
    return path


def run_experiment(
    exp: ExperimentSet,
    seeds: int = 10,
    out: Path | str | None = None,
    workers: int | None = None,
    runs_dir: Path | str | None = None,
    command: str | None = None,
    progress: bool = True,
) -> ExperimentResult:
    """Fly what is missing of ``exp`` and (re)write its report folder from the run records."""
    if seeds < 1:
        raise ValueError(f"--seeds {seeds}: need at least one seed")
    out = Path(out) if out is not None else Path("reports") / exp.name
    runs = Path(runs_dir) if runs_dir is not None else out / "runs"
    workers = workers or os.cpu_count() or 1
    out.mkdir(parents=True, exist_ok=True)
    runs.mkdir(parents=True, exist_ok=True)
    machine = this_machine(workers)
    started, stamp = time.perf_counter(), time.strftime("%Y-%m-%d %H:%M:%S")
    jobs = plan_jobs(exp, seeds, runs)
    pending = [job for job in jobs if not is_finished(job)]
    try:
        failures = fly_pending(pending, len(jobs), workers, progress)
    finally:
        flown = sum(is_finished(job) for job in pending)
        partial = runs / ".partial"
        if partial.is_dir() and not any(partial.iterdir()):
            partial.rmdir()
        if flown:
            append_log(runs, Invocation(stamp, time.perf_counter() - started, flown, workers, machine.cores,
                                        machine.load_at_start[0]))
    cells = collect_cells(exp, jobs)
    result = ExperimentResult(out, out / "report.md", runs, len(jobs), flown, len(jobs) - len(pending), failures, 0.0,
                              cells, read_log(runs))
    from orchestrator.figures import write_figures

    result.figures = write_figures(exp, cells, jobs, out)
    result.wall_time = time.perf_counter() - started
    command = command or f"swarm experiment {exp.name} --seeds {seeds}"
    write_report(exp, seeds, cells, result.figures, result, machine, command)
    write_results_json(exp, seeds, cells, result, machine)
    return result


# ----------------------------------------------------------------------------- CLI


def cmd_experiment(args: argparse.Namespace) -> int:
    models = tuple(args.models) if args.models else None
    kwargs = {"models": models} if models else {}
    if args.set == "compare":
        kwargs["scenario"] = args.scenario or "forest-c"
    elif args.scenario:
        raise ValueError("--scenario applies to `swarm experiment compare` only")
    exp = SETS[args.set](**kwargs)
    command = "swarm experiment " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["experiment"] else None
    result = run_experiment(exp, args.seeds, args.out, args.workers, args.runs, command)
    print(f"report: {result.report} ({result.runs_flown} runs flown, {result.runs_reused} "
          f"reused, {_clock(result.wall_time)})")
    return 1 if result.failures else 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    """Register ``swarm experiment``."""
    p = sub.add_parser("experiment", help="the paper's experiments (density, scalability, compare) as a report")
    p.add_argument("set", choices=tuple(SETS), help="density: forests A/B/C; scalability: dref-*/vref-*; "
                   "compare: PF vs NMPC on one scenario")
    p.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1 per case and model (default 10)")
    p.add_argument("--workers", type=int, default=os.cpu_count(), help="parallel runs (default: all cores)")
    p.add_argument("--out", default=None, help="report folder (default reports/<set>)")
    p.add_argument("--runs", default=None, help="run records folder (default <out>/runs)")
    p.add_argument("--scenario", default=None, help="compare: the scenario (default forest-c)")
    p.add_argument("--models", nargs="+", choices=tuple(MODELS), default=None,
                   help="override the set's models")
    p.set_defaults(func=cmd_experiment)
