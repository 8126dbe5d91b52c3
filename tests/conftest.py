"""Shared fixtures: scenarios, and small worlds quick enough for closed-loop tests."""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

import pytest

import orchestrator  # noqa: F401 (first, before numpy loads: one BLAS thread, as every swarm process has, so
# that a flight in this process is bit for bit the one its processes fly; the thread count moves the last bits)
from swarm_common.scenario import Scenario, load_scenario

REPO = Path(__file__).resolve().parent.parent
SWARM = [sys.executable, "-m", "orchestrator.cli"]


def _stat(pid: int) -> list[str] | None:
    """The fields of /proc/<pid>/stat after the command name (state, ppid, ...), or None."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def children_of(pid: int) -> list[tuple[int, str]]:
    """(PID, start time) of the processes whose parent is ``pid`` (Linux /proc), read while that
    parent still lives; the start time tells a reused PID from the process seen here."""
    out = []
    for entry in Path("/proc").glob("[0-9]*"):
        fields = _stat(int(entry.name))
        if fields is not None and int(fields[1]) == pid:
            out.append((int(entry.name), fields[19]))
    return out


def alive(proc: tuple[int, str]) -> bool:
    """Whether the process ``(PID, start time)`` (``children_of``) still runs (a zombie has ended)."""
    fields = _stat(proc[0])
    return fields is not None and fields[19] == proc[1] and fields[0] != "Z"


def end_processes(procs: list[tuple[int, str]], grace: float = 5.0) -> None:
    """SIGTERM these processes (only these: by PID and start time), SIGKILL those left after ``grace``."""
    def send(sig: int) -> None:
        for proc in procs:
            if alive(proc):
                try:
                    os.kill(proc[0], sig)
                except (ProcessLookupError, PermissionError):  # ended meanwhile
                    pass

    send(signal.SIGTERM)
    deadline = time.monotonic() + grace
    while any(alive(p) for p in procs) and time.monotonic() < deadline:
        time.sleep(0.1)
    send(signal.SIGKILL)


def wait_until(condition, timeout: float = 10.0) -> bool:
    """Poll ``condition`` every 10 ms until it holds or ``timeout`` s pass; whether it holds."""
    end = time.monotonic() + timeout
    while not condition() and time.monotonic() < end:
        time.sleep(0.01)
    return bool(condition())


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


def _sigterm_is_ctrl_c(signum: int, frame) -> None:
    raise KeyboardInterrupt("SIGTERM")


def pytest_configure(config) -> None:
    """SIGTERM to the test run (a CI timeout, `kill`) unwinds like Ctrl-C, so that every test's
    clean-up (processes, network namespaces) still runs."""
    signal.signal(signal.SIGTERM, _sigterm_is_ctrl_c)
