"""``swarm experiment density|scalability|compare``: the paper's simulation experiments as reports.

Each experiment flies every (case, model, seed) in-process, in parallel (``runner.py``), and
rebuilds ``report.md``, ``results.json`` and the figures from the run records alone
(``report.py``, ``figures.py``). Also here: the other batch jobs' subcommands (``swarm sweep``,
``swarm compare``, ``swarm bench``, ``swarm tune-pf``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from orchestrator.experiments.report import (
    ExperimentResult, collect_cells, this_machine, write_report, write_results_json,
)
from orchestrator.experiments.runner import (
    Invocation, append_log, clock_text, fly_pending, is_finished, plan_jobs, read_log,
)
from orchestrator.experiments.sets import SETS, SWARM_SIZES, ExperimentSet
from orchestrator.experiments.sweep import DEFAULT_MODELS, MODELS
from swarm_common.bus import ROUTED_FROM
from swarm_common.scenario import PLANTS, SOLVERS
from swarm_common.wire import MAX_PHASES
from swarm_common.cli import (
    add_scenario_args, add_secure_args, at_least, end_like_ctrl_c, load_from_args, positive_seconds,
)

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
    from orchestrator.experiments.figures import write_figures  # matplotlib: loaded only when a report is made

    result.figures = write_figures(exp, cells, jobs, out)
    result.wall_time = time.perf_counter() - started
    command = command or f"swarm experiment {exp.name} --seeds {seeds}"
    write_report(exp, seeds, cells, result.figures, result, machine, command)
    write_results_json(exp, seeds, cells, result, machine)
    return result


# ----------------------------------------------------------------------------- CLI


def cmd_experiment(args: argparse.Namespace) -> int:
    command = "swarm experiment " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["experiment"] else None
    if args.set == "swarm-size":
        from orchestrator.experiments.swarm_size import SCENARIO, run_swarm_size

        if args.models:
            raise ValueError("--models does not apply to swarm-size: it flies the decentralized NMPC, one process "
                             "per drone")
        started = time.perf_counter()
        report, failures = run_swarm_size(tuple(args.sizes or SWARM_SIZES), args.seeds or 2, args.out, args.runs,
                                          args.scenario or SCENARIO, command, routed=args.router)
        print(f"report: {report} ({clock_text(time.perf_counter() - started)}"
              f"{f'; {len(failures)} flight(s) failed' if failures else ''})")
        return 1 if failures else 0
    if args.sizes or args.router:
        raise ValueError("--sizes and --router apply to `swarm experiment swarm-size` only")
    models = tuple(args.models) if args.models else None
    kwargs = {"models": models} if models else {}
    if args.set == "compare":
        kwargs["scenario"] = args.scenario or "forest-c"
    elif args.scenario:
        raise ValueError("--scenario applies to `swarm experiment compare` and `swarm-size` only")
    exp = SETS[args.set](**kwargs)
    result = run_experiment(exp, args.seeds or 10, args.out, args.workers, args.runs, command)
    print(f"report: {result.report} ({result.runs_flown} runs flown, {result.runs_reused} "
          f"reused, {clock_text(result.wall_time)})")
    return 1 if result.failures else 0


def cmd_tune_pf(args: argparse.Namespace) -> int:
    from orchestrator.experiments.tune_pf import tune_pf

    scenario = load_from_args(args)
    tune_pf(
        scenario,
        generations=args.generations,
        population=args.population,
        seeds=args.seeds,
        state_path=Path(args.state),
        output=Path(args.output),
        workers=args.workers,
    )
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from orchestrator.experiments.compare import run_compare

    scenario = load_from_args(args)  # with --agents applied
    end_like_ctrl_c(also_sigint=True)  # (SIGTERM stops the run under way as Ctrl-C does: its record kept)
    run_compare(scenario, args.seeds, args.first_seed, not args.realtime, args.runs, args.json)
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from orchestrator.experiments.sweep import run_sweep

    run_sweep(args.scenarios, args.seeds, args.models, args.json, tuple(args.plants))
    return 0


BENCH_AGENTS = [5, 10, 20]  # `swarm bench loop` and `idle`: --agents' default
BENCH_DURATION = 15.0  # ... and --duration's, s


def writable_file(path: str) -> bool:
    """Whether ``path`` can be written as a file (its folder exists and is writable; it is not a
    folder; if it exists, it is writable): checked before a long run, not after it."""
    target = Path(path)
    if not path or target.is_dir() or not target.parent.resolve().is_dir():
        return False
    return os.access(target, os.W_OK) if target.exists() else os.access(target.parent.resolve(), os.W_OK)


def cmd_bench(args: argparse.Namespace) -> int:
    from orchestrator.experiments.bench import bench_solver

    if args.phases is not None and args.what != "loop":
        print(f"swarm bench {args.what}: --phases is for `bench loop` (the slots of a real-time period)", file=sys.stderr)
        return 2
    if args.what == "idle":
        from orchestrator.experiments.idle import bench_idle

        if args.secure:  # (the secure bus is one router's, whose access control the idle sessions have no role in)
            print("swarm bench idle: --secure is for `bench loop` (secure mode runs through one router: measure "
                  "that with --router)", file=sys.stderr)
            return 2
        bench_idle(tuple(args.agents or BENCH_AGENTS), args.duration or BENCH_DURATION, bool(args.router),
                   json_path=args.json)
        return 0
    if args.what == "loop":
        from orchestrator.experiments.bench import bench_loop

        end_like_ctrl_c(also_sigint=True)  # (SIGTERM ends it as Ctrl-C does: the run stopped, its scratch folder removed)
        if args.peers and args.secure:  # (as swarm run: the secure bus is one router's)
            print("swarm bench loop: --peers and --secure do not combine (secure mode flies through one router)",
                  file=sys.stderr)
            return 2

        bench_loop(args.scenario or "swarm-50", tuple(args.agents or BENCH_AGENTS), args.seed, args.duration or BENCH_DURATION,
                   args.json, args.runs,
                   args.pki if args.secure else None, args.solver, True if args.router else False if args.peers else None,
                   args.phases)
        return 0
    if args.router or args.peers:
        print(f"swarm bench {args.what}: --router and --peers are for `bench loop` and `bench idle` (the {args.what} "
              "bench runs in one process, without a bus)", file=sys.stderr)
        return 2
    if args.what == "step":
        from orchestrator.experiments.step import bench_step

        ignored = [flag for flag, given in (("--secure", args.secure), ("--case", args.case), ("--compile", args.compile),
                                            ("--runs", args.runs is not None), ("--duration", args.duration is not None))
                   if given]
        if ignored or (args.agents and len(args.agents) > 1):
            what = ", ".join(ignored) or "more than one --agents"
            print(f"swarm bench step: {what}: not for this bench (one drone's steps in one process, compiled as an "
                  "agent's; --agents: the drones of the flight it records)", file=sys.stderr)
            return 2
        if args.json is not None and not writable_file(args.json):
            print(f"swarm bench step: --json {args.json}: cannot write there (no such folder, a folder, or read-only)",
                  file=sys.stderr)
            return 2
        bench_step(args.scenario or "swarm-50", args.seed, (args.agents or [5])[0], args.max_steps or 150,
                   json_path=args.json, solver=args.solver)
        return 0
    compile = None if args.compile is None else args.compile == "on"
    bench_solver(args.scenario or "forest-c", args.seed, args.case or None, args.max_steps, args.json, compile,
                 args.solver)
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    """Register ``swarm experiment``, ``sweep``, ``compare``, ``bench`` and ``tune-pf``."""
    p = sub.add_parser("experiment", help="the paper's experiments (density, scalability, compare) and the swarm's "
                       "size (swarm-size) as a report")
    p.add_argument("set", choices=(*SETS, "swarm-size"), help="density: forests A/B/C; scalability: dref-*/vref-*; "
                   "compare: PF vs NMPC on one scenario; swarm-size: the decentralized NMPC over N agents, one "
                   "process each, in real time (docs/report/swarm-size)")
    p.add_argument("--seeds", type=at_least(1), default=None,
                   help="seeds 0..N-1 per case and model (default 10; swarm-size: 2 per agent count)")
    p.add_argument("--workers", type=at_least(1), default=os.cpu_count(),
                   help="parallel runs (default: all cores; swarm-size flies one at a time)")
    p.add_argument("--out", default=None, help="report folder (default reports/<set>)")
    p.add_argument("--runs", default=None, help="run records folder (default <out>/runs)")
    p.add_argument("--scenario", default=None, help="compare: the scenario (default forest-c); swarm-size: the "
                   "scenario scaled to each N (default swarm-50)")
    p.add_argument("--sizes", type=at_least(1), nargs="+", default=None,
                   help=f"swarm-size only: the agent counts (default {' '.join(map(str, SWARM_SIZES))})")
    p.add_argument("--router", action="store_true",
                   help="swarm-size only: every process a client of one router on loopback, not a peer of every "
                        "other (default: peers; docs/nmpc.md: cheaper for large swarms)")
    p.add_argument("--models", nargs="+", choices=tuple(MODELS), default=None,
                   help="override the set's models (default: the set's own: PF and both NMPC modes; scalability: PF "
                        "and the centralized NMPC, as the paper)")
    p.set_defaults(func=cmd_experiment)

    p = sub.add_parser("tune-pf", help="tune the PF parameters with CMA-ES on random forests")
    add_scenario_args(p, seed=False)
    p.add_argument("--generations", type=at_least(1), default=8, help="CMA-ES generations (default 8)")
    p.add_argument("--population", type=at_least(2), default=10, help="candidates per generation (default 10)")
    p.add_argument("--seeds", type=at_least(1), default=2, help="random forests per evaluation (default 2)")
    p.add_argument("--workers", type=at_least(1), default=2, help="parallel flights (default 2)")
    p.add_argument("--state", default="runs/tune-pf-state.pkl", help="resumable optimiser state")
    p.add_argument("--output", default="runs/pf-tuned.toml", help="tuned parameters as an overlay")
    p.set_defaults(func=cmd_tune_pf)
    p = sub.add_parser("compare", help="decentralized vs centralized NMPC over Zenoh on the same worlds")
    add_scenario_args(p, seed=False)
    p.add_argument("--seeds", type=at_least(1), default=5, help="worlds flown, each by both modes (default 5)")
    p.add_argument("--first-seed", type=at_least(0), default=0, help="seeds first-seed.. (default 0)")
    p.add_argument("--agents", type=at_least(1), default=None,
                   help="override swarm.n_agents (default: the scenario's)")
    p.add_argument("--realtime", action="store_true", help="wall clock instead of lockstep")
    p.add_argument("--runs", default="runs", help="folder for run records (default: runs)")
    p.add_argument("--json", default=None, help="also write the rows to this JSON file")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("sweep", help="seeds x scenarios x models in-process, as one table")
    p.add_argument("--scenarios", nargs="+", default=["forest-a", "forest-b", "forest-c"],
                   help="scenarios to fly (default: forest-a forest-b forest-c)")
    p.add_argument("--seeds", type=at_least(1), default=10, help="seeds 0..N-1 per scenario and model (default 10)")
    p.add_argument("--models", nargs="+", default=list(DEFAULT_MODELS), choices=tuple(MODELS),
                   help="controllers to fly (default: pf nmpc-decentralized nmpc-centralized, with the scenario's "
                        "NMPC solver; the -fatrop ones with nmpc.solver = fatrop)")
    p.add_argument("--plants", nargs="+", default=[PLANTS[0]], choices=PLANTS,
                   help="what the simulator flies (realism.plant; default double-integrator); several: one row each, "
                        "with the tracking error and the minimum inter-agent distance")
    p.add_argument("--json", default=None, help="also write the rows to this JSON file")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("bench", help="benchmarks: `swarm bench solver`, `swarm bench step`, `swarm bench loop`, "
                                     "`swarm bench idle`")
    p.add_argument("what", choices=("solver", "step", "loop", "idle"),
                   help="solver: one NMPC solve's time over a recorded forest flight; step: one agent's control step "
                        "in CPU time, back to back and after idle gaps as an agent of a 10 Hz loop has them; loop: the "
                        "swarm's processes in real time, per agent count; idle: what a bus session costs doing "
                        "nothing, per number of sessions (docs/nmpc.md)")
    p.add_argument("--agents", type=at_least(1), nargs="+", default=None,
                   help="loop: agent counts; idle: session counts (default: 5 10 20); step: the drones of the "
                        "flight whose first drone's steps are replayed (one value; default 5)")
    p.add_argument("--duration", type=positive_seconds, default=None,
                   help="loop: seconds flown per agent count; idle: seconds measured per count (default 15)")
    p.add_argument("--scenario", default=None,
                   help="solver: the forest flown (default forest-c); loop: the swarm scaled to each agent count "
                        "(default swarm-50: a 1.5 m communication range, the start box widened with N); step: the "
                        "flight recorded (default swarm-50)")
    p.add_argument("--seed", type=at_least(0), default=3, help="world and start seed (default 3)")
    p.add_argument("--case", action="append", default=[],
                   help='solver only: only this case, e.g. "local P=20" or "central N=5 P=20" (repeatable; '
                        'default: every case)')
    p.add_argument("--max-steps", type=at_least(1), default=None,
                   help="solver: cap each flight at this many steps; step: the flight's (default 150)")
    p.add_argument("--compile", choices=("on", "off"), default=None,
                   help="solver only: JIT-compile the solvers (default: local on, centralized off)")
    p.add_argument("--solver", choices=SOLVERS, default=None,
                   help="the NMPC solver flown (default: the scenario's, rti unless it says otherwise); solver: "
                        "IPOPT solves the same problems alongside")
    p.add_argument("--phases", type=at_least(1, MAX_PHASES), default=None,
                   help="loop only: the agents' control steps spread over this many slots of the period (the "
                        "scenario's mission.phases; default: the scenario's, 5 for swarm-50; 1: all at once)")
    p.add_argument("--json", default=None, help="also write the measured numbers to this JSON file")
    p.add_argument("--runs", default=None, help="loop only: keep each flight's run record in this folder "
                                                "(default: not kept)")
    routing = p.add_mutually_exclusive_group()
    routing.add_argument("--router", action="store_true",
                         help="loop and idle: every process a client of one loopback router, not a peer of every "
                              f"other (default: idle peers; loop as swarm run flies, a router from {ROUTED_FROM} "
                              "agents on)")
    routing.add_argument("--peers", action="store_true",
                         help=f"loop: peers of each other even from {ROUTED_FROM} agents on")
    add_secure_args(p)
    p.set_defaults(func=cmd_bench)
