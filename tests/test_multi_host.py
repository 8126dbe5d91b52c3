"""The swarm across hosts: three network namespaces on a bridge, a Zenoh router on each, the
simulator and orchestrator on one, the agents split over the others (docs/multi-machine.md).

Host ``a`` runs its router, ``swarm run`` (simulator, recorder, agent cf1); hosts ``b`` and ``c``
run a router joined to ``a``'s and the agent of cf2 (cf3), a client of its own host's router.
Needs root (CI has it); elsewhere the tests skip with the reason.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO
from netns import SWARM, Hosts, fly_on_hosts, host_env, usable
from swarm_common.runrecord import load_run
from swarm_common.scenario import scenario_from_toml
from swarm_common.world import make_world
from test_distributed import SHORT, crossed_all

WHY_NOT = usable()
pytestmark = [pytest.mark.slow, pytest.mark.skipif(WHY_NOT is not None, reason=WHY_NOT or "")]


@pytest.fixture
def world(tmp_path) -> Path:
    path = tmp_path / "world.toml"
    path.write_text(make_world(scenario_from_toml(SHORT), 1).resolved_scenario().to_toml())
    return path


@pytest.mark.parametrize("secure", [False, True], ids=["router-per-host", "secure"])
def test_lockstep_across_three_hosts_is_bit_identical_to_one_host(world, tmp_path, secure):
    alone = subprocess.run([*SWARM, "run", "--scenario", str(world), "--seed", "1", "--view", "none", "--runs",
                            str(tmp_path / "alone")], env=host_env(), cwd=REPO, capture_output=True, text=True,
                           timeout=300)
    assert alone.returncode == 0, alone.stderr[-2000:]
    (alone_dir,) = (tmp_path / "alone").iterdir()
    with Hosts(["a", "b", "c"]) as hosts:
        # Secure: b runs cf2's and cf3's agents from one command (a process each under it).
        layout = {"cf1": "a", "cf2": "b", "cf3": "b"} if secure else None
        run_dir, agents = fly_on_hosts(hosts, world, tmp_path, realtime=False, secure=secure, agent_host=layout)
        for host, proc in agents.items():
            assert proc.wait(20) == 0, f"the agent on {host} did not end with the run's stop"
    one, many = load_run(alone_dir), load_run(run_dir)
    np.testing.assert_array_equal(many.trajectory.pos, one.trajectory.pos)
    np.testing.assert_array_equal(many.trajectory.acc_cmd, one.trajectory.acc_cmd)
    done, _ = crossed_all(run_dir)
    assert done
    info = many.info
    owned = {"a": ["cf1"], "b": ["cf2", "cf3"]} if secure else {"a": ["cf1"], "b": ["cf2"], "c": ["cf3"]}
    assert {h: row["drones"] for h, row in info["traffic_per_host"].items()} == owned
    for host, row in info["traffic_per_host"].items():
        n = len(owned[host])
        assert 29 * n <= row["messages_out_per_s"] <= 33 * n  # setpoint, plan, telemetry per step (and resends)
        assert row["messages_in_per_s"] >= 10 * 6 * n  # at least 3 states, 2 plans and the clock per step
        assert row["bytes_in_per_s"] >= 100 * row["messages_in_per_s"] and row["bytes_out_per_s"] > 0
    by_host = info["loop_latency"]["by_host"]
    assert {h: row["local"] for h, row in by_host.items()} == {h: h == "a" for h in owned}
    assert all(row["steps"] == len(owned[h]) * (len(many.trajectory.t) - 1) for h, row in by_host.items())
    printed = (tmp_path / "orchestrator.log").read_text()
    assert many.info["transport"]["secure"] is secure
    assert "per host" in printed and all(f"\n  {h}" in printed for h in ("a (here)", *(f"{h} " for h in owned)))


def test_realtime_across_hosts_whose_clocks_disagree(world, tmp_path):
    """Host a's clock 0.7 s ahead, b's 0.4 s behind, c's right. No drone is judged stale for it;
    the agent on b, frozen mid-flight, is judged stale within the bound of one host (1 s); the
    others fly on and cross. The recorder's estimates of the offsets come out of the traffic."""
    offsets = {"a": 0.7, "b": -0.4, "c": 0.0}
    frozen = {}

    def freeze_cf2_in_flight(runs: Path, agents: dict[str, subprocess.Popen]) -> None:
        def cf2_answered(seconds: float) -> bool:  # (in real time a loaded agent may skip ticks)
            try:
                (run_dir,) = runs.iterdir()
                record = np.load(run_dir / "trajectory.npz")
                return bool((record["t"][record["status"][:, 1] >= 0] >= seconds).any())
            except (OSError, ValueError, KeyError):
                return False  # not yet there, or being replaced this instant

        wait_until(lambda: cf2_answered(2.0), 120, "the flight's checkpoint to hold cf2's answer at 2 s")
        os.kill(agents["b"].pid, signal.SIGSTOP)  # cf2's agent: b's only one, so the command is that process
        frozen["at"] = True

    with Hosts(["a", "b", "c"]) as hosts:
        run_dir, agents = fly_on_hosts(hosts, world, tmp_path, realtime=True, offsets=offsets,
                                       while_flying=freeze_cf2_in_flight)
        assert agents["c"].wait(20) == 0
    assert frozen
    rec = load_run(run_dir)
    info = rec.info
    stale = [e for e in info["events"] if e["what"] == "controller-stale"]
    assert [e["drone"] for e in stale] == ["cf2"], stale  # nobody else, whatever the clocks
    answered = np.flatnonzero(rec.trajectory.extra["status"][:, 1] >= 0)  # cf2's column: ticks it solved
    last_answer = rec.trajectory.t[answered[-1]]
    assert last_answer >= 2.0  # it flew until the freeze
    # Its last setpoint steers 3 periods (FRESH_TICKS), then 3 misses write it off: 0.6 s, as on one host.
    assert stale[0]["t"] - last_answer == pytest.approx(0.6, abs=0.15)
    assert info["lost_drones"] == ["cf2"]
    others = [0, 2]  # cf1, cf3
    assert (rec.trajectory.pos[:, others, 0].max(axis=0) >= rec.scenario.arrival).all()
    summary = json.loads((run_dir / "metrics.json").read_text())
    assert summary["agent_collisions"] == 0 and summary["obstacle_collisions"] == 0
    ahead = info["clock_offsets"]["controller_hosts_ahead_ms"]
    assert ahead["a"] == pytest.approx(0.0, abs=50)
    assert ahead["b"] == pytest.approx(-1100.0, abs=50)  # b's clock -0.4 s against the recorder's +0.7 s
    assert ahead["c"] == pytest.approx(-700.0, abs=50)
    assert info["clock_offsets"]["state_sender_ahead_ms"] == pytest.approx(0.0, abs=50)


def wait_until(predicate, timeout: float, what: str) -> None:
    import time

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"no {what} within {timeout:.0f} s")
