"""Shared fixtures: scenarios, and small worlds quick enough for closed-loop tests."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from swarm_common.scenario import Scenario, load_scenario

REPO = Path(__file__).resolve().parent.parent
SWARM = [sys.executable, "-m", "orchestrator.cli"]


@pytest.fixture
def forest_a() -> Scenario:
    return load_scenario("forest-a")


@pytest.fixture
def env_with_repo() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


# Tests build NMPC solvers uncompiled (0.05 s each) unless a test asks for compilation.
os.environ.setdefault("SWARM_NMPC_COMPILE", "0")
