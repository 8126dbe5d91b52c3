"""`swarm agent --drone cf1,cf2`: one command per host, one agent process per drone under it."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time

import pytest
import zenoh

from conftest import REPO, SWARM, children_of, end_processes
from orchestrator.distributed import _child_env, free_port
from swarm_common.bus import BusConfig, open_session
from swarm_common.wire import Keys

pytestmark = pytest.mark.slow  # processes

SHORT = "forest-b"


@pytest.fixture
def hub():
    port = free_port()
    session = open_session(BusConfig(hub_port=port, is_hub=True))
    yield session, port
    session.close()


def start_agents(port: int, swarm_id: str, drones: str) -> subprocess.Popen:
    return subprocess.Popen([*SWARM, "agent", "--drone", drones, "--scenario", SHORT, "--swarm-id", swarm_id,
                             "--hub-port", str(port)], env=_child_env(), cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def wait_tokens(session: zenoh.Session, swarm_id: str, drones: set[str], timeout: float = 60.0) -> None:
    alive, cond = set(), threading.Condition()

    def on_alive(sample: zenoh.Sample) -> None:
        with cond:
            (alive.add if sample.kind == zenoh.SampleKind.PUT else alive.discard)(str(sample.key_expr).rsplit("/", 1)[-1])
            cond.notify_all()

    sub = session.liveliness().declare_subscriber(Keys(swarm_id).alive("controller"), on_alive, history=True)
    try:
        with cond:
            assert cond.wait_for(lambda: drones <= alive, timeout), f"agents up: {sorted(alive)}"
    finally:
        sub.undeclare()


def gone(pids: list[tuple[int, str]], timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if not any(os.path.exists(f"/proc/{pid}") and open(f"/proc/{pid}/stat").read().split()[2] != "Z"
                   for pid, _ in pids):
            return True
        time.sleep(0.1)
    return False


def test_sigterm_stops_every_agent_and_the_command_ends_cleanly(hub):
    session, port = hub
    proc = start_agents(port, "many1", "cf1,cf2")
    kids = []
    try:
        wait_tokens(session, "many1", {"cf1", "cf2"})
        kids = children_of(proc.pid)
        assert len(kids) == 2  # one process per drone
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0, proc.stderr.read()[-2000:]
        assert gone(kids, 10)
    finally:
        if proc.poll() is None:
            proc.kill()
        end_processes(kids)


def test_the_agents_die_with_their_command(hub):
    session, port = hub
    proc = start_agents(port, "many2", "cf1,cf3")
    kids = []
    try:
        wait_tokens(session, "many2", {"cf1", "cf3"})
        kids = children_of(proc.pid)
        proc.kill()  # no clean-up in the parent at all
        proc.wait(10)
        assert gone(kids, 15)  # PR_SET_PDEATHSIG: no orphaned agent keeps commanding its drone
    finally:
        end_processes(kids)


def test_an_abbreviated_drone_option_is_refused_not_misread(hub):
    _, port = hub
    done = subprocess.run([*SWARM, "agent", "--dron", "cf1,cf2", "--scenario", SHORT, "--hub-port", str(port)],
                          env=_child_env(), cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "--drone" in done.stderr and "named twice" not in done.stderr
