"""The run record's JSON files are strict JSON: null where a value is undefined, never NaN."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO
from orchestrator.inprocess import run_inprocess
from swarm_common.metrics import Summary
from swarm_common.runrecord import json_safe, to_json

pytestmark = pytest.mark.slow  # processes or closed-loop flights: `make test-fast` skips them


def strict(text: str):
    def refuse(name: str):
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def test_a_run_that_never_arrives_is_recorded_with_null_not_nan(forest_a, tmp_path):
    short = forest_a.with_overrides(mission={"duration": 2.0})  # nobody crosses in 2 s
    out = run_inprocess(short, "pf", seed=1, runs_root=tmp_path)
    assert math.isnan(out.summary.T) and not out.summary.completed
    metrics = strict((out.run_dir / "metrics.json").read_text())
    strict((out.run_dir / "run.json").read_text())
    assert metrics["T"] is None and metrics["completed"] is False
    again = Summary.from_dict(metrics)
    assert math.isnan(again.T) and again.mean == pytest.approx(out.summary.mean, nan_ok=True)
    read = subprocess.run([sys.executable, str(REPO / "examples" / "read_run.py"), str(out.run_dir)],
                          capture_output=True, text=True, timeout=60)
    assert read.returncode == 0 and "T never (not every drone crossed)" in read.stdout


def test_json_safe_turns_every_non_finite_number_into_null():
    value = {"a": float("nan"), "b": [1.0, float("inf"), np.float64(-np.inf)], "c": np.array([np.nan, 2.0]),
             "d": {"e": np.int64(3), "f": (float("nan"),)}, "g": "nan"}
    assert json_safe(value) == {"a": None, "b": [1.0, None, None], "c": [None, 2.0],
                                "d": {"e": 3, "f": [None]}, "g": "nan"}
    assert strict(to_json(value))["c"] == [None, 2.0]


def test_a_record_written_before_the_safety_margin_still_loads_as_it_flew(tmp_path):
    """Old records carry safety.d_obs and no margin; they are history: read, translated, not re-checked."""
    from swarm_common.scenario import scenario_of_record

    old = scenario_of_record('[obstacles]\nradius = 0.30\n[safety]\nd_agent = 0.2\nd_obs = 0.65\n', "old.toml")
    assert old.safety.margin == 0.0 and old.d_agent == 0.2
    assert old.obstacles.radius + old.obstacle_clearance == pytest.approx(0.65)
    inside = scenario_of_record('[start]\nkind = "explicit"\npositions = [[0.0, 5.0, 1.5], [0.0, 5.0, 1.5], '
                                '[1.0, 5.0, 1.5], [2.0, 5.0, 1.5], [3.0, 5.0, 1.5]]\n[safety]\nd_agent = 0.2\n', "x")
    assert inside.safety.margin == 0.0  # two drones at one point: refused as a plan, read as a record


def test_a_checkpoints_trajectory_is_stored_uncompressed_and_reads_as_the_final_one(tmp_path):
    """While a run flies its checkpoints write trajectory.npz uncompressed (cheap in the process that
    records the flight); the final record is compressed. Both read back the same arrays."""
    import zipfile
    from swarm_common.runrecord import Trajectory, write_trajectory

    rng = np.random.default_rng(2)
    traj = Trajectory(t=np.arange(4) * 0.1, pos=rng.random((4, 2, 3)), vel=rng.random((4, 2, 3)),
                      acc_cmd=rng.random((4, 2, 3)), extra={"solve_time": rng.random((4, 2))})
    read = {}
    for compressed in (False, True):
        folder = tmp_path / str(compressed)
        folder.mkdir()
        write_trajectory(folder, traj, compressed=compressed)
        with zipfile.ZipFile(folder / "trajectory.npz") as z:
            assert {i.compress_type for i in z.infolist()} == {zipfile.ZIP_DEFLATED if compressed else zipfile.ZIP_STORED}
        with np.load(folder / "trajectory.npz") as f:
            read[compressed] = {k: f[k] for k in f.files}
    assert read[False].keys() == read[True].keys() and all(
        np.array_equal(read[False][k], read[True][k]) for k in read[True])
    np.testing.assert_array_equal(read[True]["pos"], traj.pos)


def test_run_json_names_the_git_commit_the_code_ran_from(tmp_path):
    """``versions.code``: this checkout's HEAD (``+dirty`` when tracked files differ), so a report
    built from run records can say what code flew them; none outside a git checkout."""
    import subprocess
    from pathlib import Path

    from swarm_common.runrecord import versions

    top = Path(__file__).resolve().parent.parent
    head = subprocess.run(["git", "-C", str(top), "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True)
    if head.returncode != 0:
        assert "code" not in versions()
        return
    code = versions()["code"]
    assert code.split("+")[0] == head.stdout.strip() and code in (head.stdout.strip(), head.stdout.strip() + "+dirty")
