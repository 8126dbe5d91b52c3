"""The examples run as their docstrings say: a plug-in controller under `swarm sim`, a run read with numpy."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO, SWARM
from swarm_common.runrecord import load_run

pytestmark = pytest.mark.slow  # processes or closed-loop flights: `make test-fast` skips them

EXAMPLES = REPO / "examples"
SHORT = ["--scenario", "forest-a", "--seed", "1", "--view", "none", "--quiet"]


def sim(tmp_path, env, *args):
    return subprocess.run([*SWARM, "sim", *SHORT, "--runs", str(tmp_path), *args], capture_output=True,
                          text=True, env=env, timeout=300)


def test_custom_controller_flies_through_swarm_sim_and_its_record_reads_with_numpy(tmp_path, env_with_repo):
    done = sim(tmp_path, env_with_repo, "--controller", f"{EXAMPLES / 'custom_controller.py'}:make")
    assert done.returncode == 0, done.stderr
    (run_dir,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    assert "plugin-make" in run_dir.name
    run = load_run(run_dir)
    assert run.info["controller"].endswith("custom_controller.py:make")
    assert np.isfinite(run.trajectory.pos).all()
    assert json.loads((run_dir / "metrics.json").read_text())["completed"]
    forward = run.trajectory.vel[:, :, 0].mean(axis=0)  # it migrates along x at about v_ref = 0.5 m/s
    assert np.all((forward > 0.4) & (forward <= 0.5))

    read = subprocess.run([sys.executable, str(EXAMPLES / "read_run.py"), str(run_dir)], capture_output=True,
                          text=True, timeout=60)
    assert read.returncode == 0, read.stderr
    recorded = json.loads((run_dir / "metrics.json").read_text())["min_agent_distance"]
    assert f"closest approach {recorded:.3f} m (recorded: {recorded:.3f} m)" in read.stdout
    assert f"drones 5, steps {len(run.trajectory.t)}" in read.stdout


@pytest.mark.parametrize("spec, message", [
    ("nosuch", "unknown controller 'nosuch'"),
    ("examples/missing.py:make", "no file examples/missing.py"),
    ("examples/custom_controller.py:nothing", "has no callable 'nothing'"),
    ("no_such_module_here:make", "cannot load no_such_module_here: ModuleNotFoundError"),
    ("examples/custom_controller.py", "name the factory too, e.g. examples/custom_controller.py:make"),
])
def test_a_bad_plugin_is_one_clear_error(tmp_path, env_with_repo, spec, message):
    done = subprocess.run([*SWARM, "sim", *SHORT, "--runs", str(tmp_path), "--controller", spec],
                          capture_output=True, text=True, env=env_with_repo, timeout=120, cwd=REPO)
    assert done.returncode == 2
    assert message in done.stderr and "Traceback" not in done.stderr
    assert not any(tmp_path.iterdir())  # nothing flown, nothing written


def test_a_plugin_that_breaks_the_interface_is_named(tmp_path, env_with_repo):
    plugin = tmp_path / "bad.py"
    plugin.write_text("class Bad:\n    def compute(self, obs):\n        return [0.0, 0.0, 0.0]\n\n"
                      "def make(scenario):\n    return Bad()\n")
    runs = tmp_path / "runs"
    done = sim(runs, env_with_repo, "--controller", f"{plugin}:make")
    assert done.returncode == 2
    assert "compute returned list, expected agent.controller.ControlOutput" in done.stderr


PLUGIN_BASE = """
from __future__ import annotations
from dataclasses import dataclass
import numpy as np
from agent.controller import ControlOutput

LOADS = []
LOADS.append(1)
print("plug-in loaded", len(LOADS), flush=True)

@dataclass
class Steady:
    acc: tuple = (0.0, 0.0, 0.0)

    def compute(self, obs):
        return ControlOutput(acc=np.array(ACC))

def make(scenario):
    return Steady()

def broken(scenario):
    raise KeyError("no such gain")

def no_args():
    return Steady()
"""


@pytest.mark.parametrize("acc, factory, rc, message", [
    ("(0.1, 0.0, 0.0)", "make", 0, None),
    ("(float('nan'), 0.0, 0.0)", "make", 2, "acc must be 3 finite numbers"),
    ("(0.1, 0.0)", "make", 2, "acc must be 3 finite numbers"),
    ("(0.0, 0.0, 0.0)", "broken", 2, "the factory failed: KeyError"),
    ("(0.0, 0.0, 0.0)", "no_args", 2, "the factory failed: TypeError"),
])
def test_plugin_files_load_once_and_their_faults_are_named(tmp_path, env_with_repo, acc, factory, rc, message):
    plugin = tmp_path / "steady.py"
    plugin.write_text(PLUGIN_BASE.replace("ACC", acc))
    done = sim(tmp_path / "runs", env_with_repo, "--controller", f"{plugin}:{factory}",
               "--overlay", str(write_overlay(tmp_path)))
    assert done.returncode == rc, done.stderr
    assert done.stdout.count("plug-in loaded") == 1  # one module for every drone, dataclasses work
    if message:
        assert message in done.stderr and "Traceback" not in done.stderr


def write_overlay(tmp_path):
    overlay = tmp_path / "short.toml"
    overlay.write_text("[mission]\nduration = 2.0\n")
    return overlay


def test_a_plugin_file_that_fails_to_import_is_named(tmp_path, env_with_repo):
    plugin = tmp_path / "needs.py"
    plugin.write_text("import no_such_dependency_here\n")
    done = sim(tmp_path / "runs", env_with_repo, "--controller", f"{plugin}:make")
    assert done.returncode == 2
    assert "cannot load" in done.stderr and "ModuleNotFoundError" in done.stderr
    assert "Traceback" not in done.stderr and "flying" not in done.stderr
