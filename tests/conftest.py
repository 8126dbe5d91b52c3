"""Shared fixtures: scenarios, and small worlds quick enough for closed-loop tests."""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

import pytest

from swarm_common.scenario import Scenario, load_scenario

REPO = Path(__file__).resolve().parent.parent
SWARM = [sys.executable, "-m", "orchestrator.cli"]


def children_of(pid: int) -> list[int]:
    """The PIDs whose parent is ``pid`` (Linux /proc), read while that parent still lives."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def end_processes(pids: list[int], grace: float = 5.0) -> None:
    """SIGTERM these processes (only these: by PID), SIGKILL those left after ``grace``."""
    def alive(pid: int) -> bool:
        try:
            os.kill(pid, 0)
            with open(f"/proc/{pid}/stat") as stat:
                return stat.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has ended
        except (ProcessLookupError, FileNotFoundError):
            return False

    def send(sig: int) -> None:
        for pid in pids:
            if alive(pid):
                try:
                    os.kill(pid, sig)
                except ProcessLookupError:  # ended meanwhile
                    pass

    send(signal.SIGTERM)
    deadline = time.monotonic() + grace
    while any(alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    send(signal.SIGKILL)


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
