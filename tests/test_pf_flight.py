"""The PF swarm end to end: a real flight through forest-a, its run record, and the CLI."""

import json
import subprocess

import numpy as np
import pytest

from agent.pf import braking_curve
from conftest import SWARM
from orchestrator.inprocess import run_inprocess
from swarm_common.runrecord import load_run, recompute_metrics

pytestmark = pytest.mark.slow  # processes or closed-loop flights: `make test-fast` skips them


def test_braking_curve_pieces():
    a, p = 1.0, 2.0
    assert braking_curve(-1.0, a, p) == 0.0
    assert braking_curve(0.1, a, p) == pytest.approx(0.2)  # linear: r p < a / p
    assert braking_curve(2.0, a, p) == pytest.approx(np.sqrt(2 * a * 2.0 - a * a / p**2))


def test_pf_flies_forest_a_safely_and_in_order(forest_a, tmp_path):
    outcome = run_inprocess(forest_a, "pf", seed=3, runs_root=tmp_path)
    s = outcome.summary
    assert s.completed
    assert s.agent_collisions == 0 and s.obstacle_collisions == 0
    assert s.mean["order"] > 0.9
    rec = load_run(outcome.run_dir)
    assert rec.trajectory.pos.shape[1:] == (5, 3)
    assert rec.info["controller"] == "pf" and rec.info["seed"] == 3
    crossed = rec.trajectory.pos[-1, :, 0] >= rec.scenario.arrival
    assert crossed.all()
    assert np.linalg.norm(rec.trajectory.acc_cmd, axis=-1).max() <= forest_a.limits.a_max + 1e-9
    assert recompute_metrics(outcome.run_dir) == s


def test_cli_sim_then_metrics(tmp_path, env_with_repo):
    out = subprocess.run(
        [*SWARM, "sim", "--scenario", "forest-a", "--controller", "pf", "--seed", "2",
         "--runs", str(tmp_path), "--quiet"],
        capture_output=True, text=True, env=env_with_repo, timeout=120, check=True,
    )
    assert "order" in out.stdout and "run record:" in out.stdout
    run_dir = next(line for line in out.stdout.splitlines() if line.startswith("run record: "))[len("run record: "):]
    again = subprocess.run([*SWARM, "metrics", run_dir, "--json"], capture_output=True, text=True,
                           env=env_with_repo, timeout=60, check=True)
    recorded = json.loads((tmp_path / run_dir.split("/")[-1] / "metrics.json").read_text())
    assert json.loads(again.stdout) == recorded


def test_cli_reports_invalid_scenario_and_starts_nothing(tmp_path, env_with_repo):
    bad = tmp_path / "bad.toml"
    bad.write_text("[mission]\nv_ref = 0\n")
    out = subprocess.run([*SWARM, "sim", "--scenario", str(bad), "--runs", str(tmp_path / "runs")],
                         capture_output=True, text=True, env=env_with_repo, timeout=60)
    assert out.returncode == 2
    assert "bad.toml: mission.v_ref = 0: out of range" in out.stderr
    assert not (tmp_path / "runs").exists()


def test_cli_scenario_render_writes_png(tmp_path, env_with_repo):
    png = tmp_path / "forest.png"
    subprocess.run([*SWARM, "scenario", "render", "forest-c", "--seed", "3", "-o", str(png)],
                   check=True, env=env_with_repo, timeout=60, capture_output=True)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
