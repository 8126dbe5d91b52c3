"""Flying an experiment: one job per (case, model, seed), in parallel, resumable.

Each job flies in-process in a spawn pool and keeps its run record under
``<runs>/<case>-<model>-s<seed>/``. A run whose record is complete and matches its case
(controller, mode, seed and the resolved world) is never flown again, so an interrupted
experiment resumes where it stopped.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

from orchestrator.experiments.sets import MODEL_COST, ExperimentSet
from orchestrator.experiments.sweep import MODELS, flown_by
from swarm_common.cli import ProgressLine
from swarm_common.scenario import Scenario
from swarm_common.world import make_world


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
    controller, mode, scenario = flown_by(job.model, job.scenario)
    if (info.get("controller"), info.get("mode"), info.get("seed")) != (controller, mode, job.seed):
        return False
    return recorded == make_world(scenario, job.seed).resolved_scenario().to_toml()


def fly_job(job: RunJob) -> RunDone:
    """Fly one run in a pool worker; the record appears at ``job.run_dir`` only once complete."""
    from orchestrator.inprocess import run_inprocess

    partial = job.run_dir.parent / ".partial" / job.run_dir.name
    shutil.rmtree(partial, ignore_errors=True)
    controller, mode, scenario = flown_by(job.model, job.scenario)
    started = time.perf_counter()
    try:
        outcome = run_inprocess(scenario, controller, mode, seed=job.seed, runs_root=partial)
    except Exception as exc:  # a failed run is reported, and must not stop the other runs
        shutil.rmtree(partial, ignore_errors=True)
        return RunDone(job, time.perf_counter() - started, f"{type(exc).__name__}: {exc}")
    shutil.rmtree(job.run_dir, ignore_errors=True)
    outcome.run_dir.rename(job.run_dir)
    shutil.rmtree(partial, ignore_errors=True)
    return RunDone(job, time.perf_counter() - started)


def clock_text(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--"
    minutes, secs = divmod(int(round(seconds)), 60)
    return f"{minutes // 60}:{minutes % 60:02d}:{secs:02d}" if minutes >= 60 else f"{minutes}:{secs:02d}"


class ProgressBar:
    """``[#####.....] 12/90 runs  elapsed 1:23  ETA 4:10`` on stderr, redrawn in place."""

    def __init__(self, total: int, reused: int, line: ProgressLine | None = None, width: int = 30) -> None:
        self.total, self.done, self.reused = total, reused, reused
        self.line, self.width = line or ProgressLine(log_every=60.0), width
        self.started = time.perf_counter()

    def update(self, last: str = "") -> None:
        elapsed = time.perf_counter() - self.started
        flown = self.done - self.reused
        remaining = self.total - self.done
        eta = elapsed / flown * remaining if flown else float("nan")
        filled = int(self.width * self.done / max(self.total, 1))
        self.line.show(f"  [{'#' * filled}{'.' * (self.width - filled)}] {self.done}/{self.total} runs  "
                       f"elapsed {clock_text(elapsed)}  ETA {clock_text(eta if remaining else 0.0)}  {last:<32}",
                       final=not remaining)

    def advance(self, last: str) -> None:
        self.done += 1
        self.update(last)

    def close(self) -> None:
        self.line.end()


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
