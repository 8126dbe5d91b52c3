"""``swarm experiment``: report contents, aggregation, figures, resumability (tiny worlds)."""

from __future__ import annotations

import json
import shutil
import sys
from dataclasses import fields, replace
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from orchestrator.cli import build_parser
from orchestrator.experiments.cli import run_experiment
from orchestrator.experiments.report import Aggregate, format_aggregate
from orchestrator.experiments.runner import ProgressBar, is_finished, plan_jobs
from swarm_common.cli import ProgressLine
from orchestrator.experiments.sets import METRICS, MODEL_LABELS, PAPER_VALUES, SETS, ExperimentCase, ExperimentSet
from orchestrator.experiments.sweep import DEFAULT_MODELS, MODELS, summary_row
from swarm_common.metrics import SERIES, Summary
from swarm_common.scenario import Scenario, load_scenario

pytestmark = pytest.mark.slow  # processes or closed-loop flights: `make test-fast` skips them

SEEDS = 2
MODELS_UNDER_TEST = ("pf", "nmpc-centralized", "nmpc-decentralized")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def tiny(name: str) -> Scenario:
    """A 3 m stretch of the forest: a run of ~8 s simulated, a few cylinders in the way."""
    return load_scenario(name).with_overrides(region={"length": 3.0}, obstacles={"x_min": 0.5},
                                              mission={"duration": 10.0})


def tiny_set() -> ExperimentSet:
    cases = tuple(ExperimentCase(n, tiny(n), "density", tiny(n).obstacles.density) for n in ("forest-a", "forest-c"))
    return ExperimentSet("tiny", "tiny forests", cases, MODELS_UNDER_TEST)


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    out = tmp_path_factory.mktemp("experiment")
    result = run_experiment(tiny_set(), seeds=SEEDS, out=out, workers=2, progress=False)
    return tiny_set(), out, result


def run_metrics(out: Path, case: str, model: str) -> list[dict]:
    return [summary_row(Summary.from_dict(json.loads((out / "runs" / f"{case}-{model}-s{seed}" /
                                                      "metrics.json").read_text()))) for seed in range(SEEDS)]


def test_report_has_a_row_per_case_and_model_and_valid_figures(experiment):
    exp, out, result = experiment
    assert result.runs_total == result.runs_flown == 2 * 3 * SEEDS and not result.failures
    report = (out / "report.md").read_text()
    for case in exp.cases:
        for model in exp.models:
            assert report.count(f"| {case.name} | {MODEL_LABELS[model]} |") == 3  # flight, safety, compute
    assert "Phi_order" in report and "min obstacle clearance (m)" in report
    assert f"; NMPC solver {exp.cases[0].scenario.nmpc.solver})" in report
    assert "cores" in report and "wall time" in report
    names = {p.name for p in result.figures}
    assert names == {"trajectories-density.png", "timeseries-forest-a.png", "timeseries-forest-c.png",
                     "bars-density.png"}
    for fig in result.figures:
        assert fig.read_bytes()[:8] == PNG_SIGNATURE
        assert matplotlib.image.imread(fig).shape[0] > 100
        assert f"]({fig.relative_to(out)})" in report


def test_aggregates_are_the_means_of_the_runs_metrics_json(experiment):
    exp, out, _ = experiment
    cells = json.loads((out / "results.json").read_text())["cells"]
    report = (out / "report.md").read_text()
    assert len(cells) == len(exp.cases) * len(exp.models)
    for cell in cells:
        runs = run_metrics(out, cell["case"], cell["model"])
        for key, _, _ in METRICS:
            values = np.array([r[key] for r in runs], dtype=float)
            assert cell["metrics"][key]["mean"] == pytest.approx(np.nanmean(values))
            assert cell["metrics"][key]["std"] == pytest.approx(np.nanstd(values))
    pf_a = next(c for c in cells if c["case"] == "forest-a" and c["model"] == "pf")
    assert format_aggregate(Aggregate(**pf_a["metrics"]["E_v"]), 3) in report


def test_second_invocation_flies_nothing_and_a_deleted_run_is_flown_again(experiment):
    exp, out, _ = experiment
    metrics_files = sorted((out / "runs").glob("*/metrics.json"))
    stamps = {p: p.stat().st_mtime_ns for p in metrics_files}
    again = run_experiment(exp, seeds=SEEDS, out=out, workers=2, progress=False)
    assert again.runs_flown == 0 and again.runs_total == 2 * 3 * SEEDS
    assert {p: p.stat().st_mtime_ns for p in metrics_files} == stamps
    assert [e.runs_flown for e in again.log] == [2 * 3 * SEEDS]
    assert f"for {2 * 3 * SEEDS} runs in 1 invocation(s)" in (out / "report.md").read_text()

    shutil.rmtree(out / "runs" / "forest-c-pf-s1")
    healed = run_experiment(exp, seeds=SEEDS, out=out, workers=2, progress=False)
    assert healed.runs_flown == 1
    assert [e.runs_flown for e in healed.log] == [2 * 3 * SEEDS, 1]
    assert (out / "runs" / "forest-c-pf-s1" / "metrics.json").is_file()
    assert all(p.stat().st_mtime_ns == stamps[p] for p in metrics_files if "forest-c-pf-s1" not in str(p))


def test_a_run_of_another_case_is_not_taken_for_finished(experiment):
    exp, out, _ = experiment
    job = next(j for j in plan_jobs(exp, SEEDS, out / "runs") if j.case == "forest-a" and j.model == "pf")
    assert is_finished(job)
    assert not is_finished(replace(job, seed=job.seed + 1))
    assert not is_finished(replace(job, model="nmpc-decentralized"))
    assert not is_finished(replace(job, scenario=job.scenario.with_overrides(mission={"d_ref": 1.0})))


def test_every_summary_metric_is_reported_and_paper_values_name_real_cells():
    keys = {key for key, _, _ in METRICS}
    assert set(SERIES) <= keys
    assert {"T", "agent_collisions", "obstacle_collisions", "min_agent", "min_obs"} <= keys
    assert {f.name for f in fields(Summary)} >= {"T", "mean", "min_agent_distance", "min_obstacle_clearance"}
    sets = {name: build() for name, build in SETS.items()}
    for (set_name, case, model), values in PAPER_VALUES.items():
        assert model in MODELS and set(values) <= keys
        assert case in {c.name for c in sets[set_name].cases} and model in sets[set_name].models


def test_sets_follow_the_paper():
    density, scalability, compare = SETS["density"](), SETS["scalability"](), SETS["compare"]()
    assert [c.value for c in density.cases] == [0.06, 0.12, 0.20]
    assert [(c.group, c.value) for c in scalability.cases] == [
        ("d_ref", 0.5), ("d_ref", 1.0), ("d_ref", 1.5), ("v_ref", 0.5), ("v_ref", 1.0), ("v_ref", 1.5)]
    assert set(density.models) == set(compare.models) == set(DEFAULT_MODELS)  # the paper's three
    assert scalability.models == ("pf", "nmpc-centralized")
    assert [c.name for c in compare.cases] == ["forest-c"]


def test_cli_registers_experiment(tmp_path):
    args = build_parser().parse_args(["experiment", "compare", "--seeds", "3", "--workers", "1",
                                      "--out", str(tmp_path), "--scenario", "forest-a"])
    assert (args.set, args.seeds, args.workers, args.scenario) == ("compare", 3, 1, "forest-a")
    assert args.func.__module__ == "orchestrator.experiments.cli"


def test_progress_bar_shows_runs_elapsed_and_eta(capsys):
    bar = ProgressBar(total=10, reused=4, line=ProgressLine(sys.stderr, tty=True))
    bar.update()
    bar.advance("forest-a pf s0")
    bar.close()
    err = capsys.readouterr().err
    assert "4/10 runs" in err and "5/10 runs" in err and "elapsed" in err and "ETA" in err


TINY = """
name = "tiny"
[region]
length = 2.0
width = 6.0
[swarm]
n_agents = 3
comm_radius = 1.5
[obstacles]
density = 0.0
[start]
center = [-0.5, 3.0, 1.5]
size = [0.6, 2.0, 0.6]
min_separation = 0.5
[mission]
duration = 12.0
"""


@pytest.mark.slow
def test_swarm_size_flies_each_n_in_real_time_reports_it_and_resumes(tmp_path):
    """``swarm experiment swarm-size``: one real-time flight per N (processes over Zenoh), a report
    row each with its cost, JSON without NaN; run again, it flies nothing and rebuilds the same."""
    from orchestrator.experiments.swarm_size import LOG_NAME, run_swarm_size

    (tmp_path / "tiny.toml").write_text(TINY)
    scenario = str(tmp_path / "tiny.toml")
    report, failures = run_swarm_size((2, 3, 2), 1, tmp_path / "out", scenario=scenario, progress=False)
    assert failures == []
    results = json.loads((tmp_path / "out" / "results.json").read_text())
    flights = {f["agents"]: f for f in results["flights"]}
    assert sorted(flights) == [2, 3] and all(f["completed"] and f["collisions"] == 0 for f in flights.values())
    assert all(f["steps"] > 0 and f["cpu_ms_per_step"] > 0 and f["load_at_start"] is not None
               for f in flights.values())
    text = report.read_text()
    assert "| 2 | 0 |" in text and "| 3 | 0 |" in text and "swarm-size.png" in text
    from swarm_common.runrecord import code_revision

    if code_revision():  # (a git checkout: each flight's run.json names the commit, and the report says it)
        assert all(f["code"] == code_revision() for f in flights.values()) and f"Code: `{code_revision()}`" in text
    assert matplotlib.image.imread(tmp_path / "out" / "swarm-size.png").shape[0] > 100
    assert len(results["flights"]) == 2  # N = 2 named twice: flown once
    log = (tmp_path / "out" / "runs" / LOG_NAME).read_text()
    run_swarm_size((2, 3), 1, tmp_path / "out", scenario=scenario, progress=False)
    assert (tmp_path / "out" / "runs" / LOG_NAME).read_text() == log  # nothing flown again
    assert json.loads((tmp_path / "out" / "results.json").read_text())["flights"] == results["flights"]
    # Through a router the same world is another flight: flown (next to the peers' record), not taken from it.
    report, _ = run_swarm_size((2,), 1, tmp_path / "routed", runs_dir=tmp_path / "out" / "runs", scenario=scenario,
                               progress=False, routed=True)
    routed = json.loads((tmp_path / "routed" / "results.json").read_text())
    assert routed["routed"] and routed["flights"][0]["router_percent"] > 0 and "client of one Zenoh router" in \
        report.read_text()
    assert (tmp_path / "out" / "runs" / LOG_NAME).read_text() != log and (tmp_path / "out" / "runs" / "n2-s0").is_dir()
    assert routed["flights"][0]["run"] == "n2-s0-router"


def test_swarm_size_reports_a_failed_flight_and_makes_no_report_of_none(tmp_path, monkeypatch):
    import orchestrator.experiments.swarm_size as swarm_size

    def broken(scenario, seed, run_dir, routed):
        raise RuntimeError("the simulator bridge exited (code 1)")

    monkeypatch.setattr(swarm_size, "fly_one", broken)
    (tmp_path / "tiny.toml").write_text(TINY)
    (tmp_path / "out" / "runs").mkdir(parents=True)
    (tmp_path / "out" / "runs" / swarm_size.LOG_NAME).write_text("{torn")  # a log cut short: read as empty
    with pytest.raises(RuntimeError, match="no flight recorded, no report: 2 agents, seed 0: RuntimeError: the "
                                           "simulator bridge exited"):
        swarm_size.run_swarm_size((2,), 1, tmp_path / "out", scenario=str(tmp_path / "tiny.toml"), progress=False)
    assert not (tmp_path / "out" / "report.md").exists()
