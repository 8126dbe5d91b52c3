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
from swarm_common.bus import BusConfig, open_session, watch_liveliness
from swarm_common.wire import Keys

pytestmark = pytest.mark.slow  # processes

SCENARIO = "forest-b"  # (the agents here never fly: they only come up)


@pytest.fixture
def hub():
    port = free_port()
    session = open_session(BusConfig(hub_port=port, is_hub=True))
    yield session, port
    session.close()


def start_agents(port: int, swarm_id: str, drones: str) -> subprocess.Popen:
    return subprocess.Popen([*SWARM, "agent", "--drone", drones, "--scenario", SCENARIO, "--swarm-id", swarm_id,
                             "--hub-port", str(port)], env=_child_env(), cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def wait_tokens(session: zenoh.Session, swarm_id: str, drones: set[str], timeout: float = 60.0) -> None:
    alive, cond = set(), threading.Condition()

    def on_alive(sample: zenoh.Sample) -> None:
        with cond:
            (alive.add if sample.kind == zenoh.SampleKind.PUT else alive.discard)(str(sample.key_expr).rsplit("/", 1)[-1])
            cond.notify_all()

    sub = watch_liveliness(session, Keys(swarm_id).alive("controller"), on_alive, history=True)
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
    done = subprocess.run([*SWARM, "agent", "--dron", "cf1,cf2", "--scenario", SCENARIO, "--hub-port", str(port)],
                          env=_child_env(), cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "--drone" in done.stderr and "named twice" not in done.stderr


def test_an_agent_of_another_world_or_clock_refuses_the_start_and_its_drone_lands(tmp_path):
    """Started with another seed's world, or on the other clock: the agent refuses the run's start,
    says why and ends; the run writes its drone off (it hovers, lands) and the others fly on."""
    from orchestrator.distributed import run_distributed
    from swarm_common.scenario import scenario_from_toml
    from swarm_common.world import make_world
    from test_distributed import SHORT

    short = scenario_from_toml(SHORT)
    port, swarm_id = free_port(), "refuse"
    other = tmp_path / "other.toml"
    other.write_text(make_world(short, 2).resolved_scenario().to_toml())  # the run flies seed 1
    agent = subprocess.Popen([*SWARM, "agent", "--drone", "cf3", "--scenario", str(other), "--swarm-id", swarm_id,
                              "--hub-port", str(port)], env=_child_env(), cwd=REPO, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
    try:
        out = run_distributed(short, seed=1, runs_root=tmp_path, progress=False, swarm_id=swarm_id,
                              bus=BusConfig(hub_port=port), external=["cf3"])
        assert agent.wait(30) == 2
        assert "refused the run's start: the run flies world" in agent.stderr.read()
        assert out.summary.lost == ["cf3"] and out.summary.agent_collisions == 0
        assert out.summary.obstacle_collisions == 0
    finally:
        if agent.poll() is None:
            agent.kill()


def test_a_run_refuses_to_spawn_an_agent_for_a_drone_already_flown_from_elsewhere(tmp_path):
    """Through a router, as across machines: cf2's agent is up elsewhere; a run on the same swarm id
    that forgot --external cf2 stops before it spawns a second controller for cf2."""
    from orchestrator.distributed import run_distributed
    from swarm_common.scenario import scenario_from_toml
    from test_distributed import SHORT as SHORT_TOML

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([*SWARM, "router", "--listen", endpoint], env=_child_env(), cwd=REPO,
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    agent = session = None
    try:
        assert "listening" in router.stdout.readline()
        session = open_session(BusConfig(connect=(endpoint,)))
        agent = subprocess.Popen([*SWARM, "agent", "--drone", "cf2", "--scenario", "forest-b", "--swarm-id", "doubled",
                                  "--connect", endpoint], env=_child_env(), cwd=REPO, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.PIPE, text=True)
        wait_tokens(session, "doubled", {"cf2"})
        with pytest.raises(ValueError, match="an agent for cf2 is already on swarm 'doubled'.*--external cf2"):
            run_distributed(scenario_from_toml(SHORT_TOML), seed=1, runs_root=tmp_path, progress=False,
                            swarm_id="doubled", bus=BusConfig(connect=(endpoint,)))
        agent.send_signal(signal.SIGTERM)
        assert agent.wait(30) == 0  # SIGTERM ends a single agent cleanly too
    finally:
        if session is not None:
            session.close()
        for proc in (agent, router):
            if proc is not None and proc.poll() is None:
                proc.kill()


def test_a_started_agent_whose_simulator_is_gone_ends(hub):
    """A run that died (its router, its orchestrator) leaves no agent behind for the next run."""
    from swarm_common.wire import Command, Sequencer, encode

    session, port = hub
    keys = Keys("orphan")
    sim = session.liveliness().declare_token(keys.alive("sim", "bridge"))
    proc = start_agents(port, "orphan", "cf1")
    try:
        wait_tokens(session, "orphan", {"cf1"})
        session.put(keys.cmd("all"), encode(Sequencer().stamp(Command(target="all", command="start"))))
        time.sleep(0.5)  # (the start must reach it before the token goes; nothing here waits on timing beyond)
        sim.undeclare()
        assert proc.wait(40) == 1
        assert "the states' source (simulator or mocap bridge) has been gone" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
