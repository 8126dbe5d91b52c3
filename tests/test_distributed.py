"""Multi-process runs over real Zenoh sessions on loopback (a fresh hub port per test)."""

import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import alive, children_of, end_processes, wait_until
from orchestrator.distributed import Fault, free_port, run_distributed
from swarm_common.bus import BusConfig, on_zenoh_thread, open_session
from swarm_common.runrecord import load_run, recompute_metrics
from swarm_common.scenario import scenario_from_toml
from swarm_common.wire import Keys

pytestmark = pytest.mark.slow  # processes or closed-loop flights: `make test-fast` skips them

SHORT = """
name = "short"
[region]
length = 3.0
width = 4.0
[swarm]
n_agents = 3
[obstacles]
density = 0.12
x_min = 0.8
[start]
center = [-0.5, 2.0, 1.5]
[mission]
duration = 20.0
"""


@pytest.fixture
def short():
    return scenario_from_toml(SHORT)


def run_under_fire(scenario, tmp_path, swarm_id: str, messages: list[tuple[str, bytes]], period: float):
    """A lockstep run while an outside process puts ``messages`` (key, payload) every ``period`` s."""
    port = free_port()
    stop = threading.Event()

    def fire():
        session = open_session(BusConfig(hub_port=port))
        try:
            while not stop.wait(period):
                for key, payload in messages:
                    session.put(key, payload)
        finally:
            session.close()

    thread = threading.Thread(target=fire, daemon=True)
    thread.start()
    try:
        return run_distributed(scenario, seed=1, runs_root=tmp_path, progress=False,
                               bus=BusConfig(hub_port=port), swarm_id=swarm_id)
    finally:
        stop.set()
        thread.join(5)


def crossed_all(run_dir):
    rec = load_run(run_dir)
    return bool((rec.trajectory.pos[:, :, 0].max(axis=0) >= rec.scenario.arrival).all()), rec


@pytest.mark.parametrize("mode", ["decentralized", "centralized"])
def test_lockstep_run_reaches_the_plane_and_is_reproducible(short, tmp_path, mode):
    first = run_distributed(short, mode, seed=1, runs_root=tmp_path, progress=False)
    done, rec = crossed_all(first.run_dir)
    assert done and first.summary.completed
    assert first.summary.agent_collisions == 0 and first.summary.obstacle_collisions == 0
    assert rec.info["runtime"] == "distributed" and (rec.trajectory.extra["status"][:-1] >= 0).all()
    # Again, every process a client of the run's own router (`swarm run --router`): the same flight.
    second = run_distributed(short, mode, seed=1, runs_root=tmp_path, progress=False,
                             bus=BusConfig(hub_port=free_port(), routed=True))
    again = load_run(second.run_dir)
    assert again.info["transport"] == {"secure": False, "router": "this run's (plain)"}
    assert again.info["exit_codes"]["router"] is not None and "router" in again.info["cpu_fraction"]
    np.testing.assert_array_equal(again.trajectory.pos, rec.trajectory.pos)


def test_killed_agent_hovers_lands_and_the_others_fly_on(short, tmp_path):
    out = run_distributed(short, seed=1, runs_root=tmp_path, faults=[Fault("kill", "cf2", 2.0)], progress=False,
                          view="file")
    rec = load_run(out.run_dir)
    # The recorder logged the bus to Rerun: world, every drone, the plans agents broadcast, events.
    from rerun.chunk import RrdReader

    entities = {chunk.entity_path for chunk in RrdReader(out.run_dir / "run.rrd").stream().to_chunks()}
    assert {"/world/obstacles", "/drones/cf1", "/drones/cf1/trail", "/drones/cf3/plan", "/metrics/order",
            "/solve_time/cf1", "/events"} <= entities
    first = {}
    for e in rec.info["events"]:
        first.setdefault((e["what"], e["drone"]), e["t"])
    # At the exact tick: the simulator held at t = 2.0 until the kill had taken hold.
    assert first[("fault-kill", "cf2")] == first[("controller-lost", "cf2")] == first[("hovering", "cf2")] == 2.0
    assert first[("landing", "cf2")] == pytest.approx(2.0 + 3.0)  # the crazyflies file's hover_timeout
    t, vel, pos = rec.trajectory.t, rec.trajectory.vel, rec.trajectory.pos
    hovering = (t > 3.0) & (t < 5.0)
    assert np.linalg.norm(vel[hovering, 1], axis=1).max() < 0.05  # braked, hovering
    assert pos[-1, 1, 2] < 0.05 and first[("landed", "cf2")] <= t[-1]  # then down on the ground
    assert (pos[:, [0, 2], 0].max(axis=0) >= rec.scenario.arrival).all()  # the others made it
    # The run ended when the drones still controlled had crossed, and is scored over them.
    assert rec.info["lost_drones"] == ["cf2"] and out.summary.lost == ["cf2"]
    assert out.summary.completed and out.summary.T == pytest.approx(t[-1])
    assert out.summary.mean["E_d"] < 0.5 and out.summary.mean["order"] > 0.9
    assert out.summary.agent_collisions == 0 and out.summary.obstacle_collisions == 0
    again = recompute_metrics(out.run_dir)  # swarm metrics reads the lost drones from run.json
    assert again.lost == ["cf2"] and again.T == out.summary.T


def test_faults_at_exact_ticks_reproduce_and_a_thawed_agent_flies_on(short, tmp_path):
    """freeze:cf3@2+1.5 and kill:cf1@4 in lockstep: the same trajectory twice, bit for bit; cf3 comes
    back before its hover timeout and is not lost."""
    faults = [Fault.parse("freeze:cf3@2+1.5"), Fault.parse("kill:cf1@4")]
    first = run_distributed(short, seed=1, runs_root=tmp_path / "a", faults=faults, progress=False)
    second = run_distributed(short, seed=1, runs_root=tmp_path / "b", faults=faults, progress=False)
    one, two = load_run(first.run_dir), load_run(second.run_dir)
    for name in ("pos", "vel", "acc_cmd"):
        np.testing.assert_array_equal(getattr(one.trajectory, name), getattr(two.trajectory, name))
    for name in ("status", "iterations", "violation"):  # (solve times are wall clock)
        np.testing.assert_array_equal(one.trajectory.extra[name], two.trajectory.extra[name])
    whats = [(e["what"], e["drone"], e["t"]) for e in one.info["events"]]
    assert whats == [(e["what"], e["drone"], e["t"]) for e in two.info["events"]]  # no deadline missed either
    assert ("fault-thaw", "cf3", 3.5) in whats and ("controller-recovered", "cf3", 3.5) in whats
    assert ("controller-stale", "cf3", 2.0) in whats and ("hovering", "cf3", 2.0) in whats  # written off at once
    assert first.summary.lost == ["cf1"] and first.summary.completed
    assert one.trajectory.pos[:, 2, 0].max() >= one.scenario.arrival  # the thawed one crossed too


def test_frozen_agent_is_judged_stale_by_time(short, tmp_path):
    """Real time: the simulator finds a frozen agent out by its missing setpoints (3 control periods),
    long before its liveliness lease would say so; then its drone hovers and lands."""
    out = run_distributed(short.with_overrides(mission={"duration": 12.0}), seed=1, runs_root=tmp_path,
                          faults=[Fault("freeze", "cf3", 2.0)], progress=False, lockstep=False)
    rec = load_run(out.run_dir)
    first = {}  # each event of cf3's from the freeze on (under load, an agent slow to make its first
    for e in rec.info["events"]:  # step can be stale for a tick at the start, and recover)
        if e["drone"] == "cf3" and e["t"] >= 2.0:
            first.setdefault(e["what"], e["t"])
    # Its liveliness lease may expire later; the timestamps catch it well before that.
    assert first["controller-stale"] < first.get("controller-lost", np.inf)
    assert first["controller-stale"] <= 2.0 + 1.0
    assert "controller-recovered" not in first
    assert first["landing"] - first["hovering"] == pytest.approx(3.0, abs=0.11)
    assert out.summary.lost == ["cf3"]
    assert (rec.trajectory.pos[:, [0, 1], 0].max(axis=0) >= rec.scenario.arrival).all()
    assert out.summary.agent_collisions == 0 and out.summary.obstacle_collisions == 0


def test_garbage_on_the_bus_is_counted_and_ignored(short, tmp_path):
    import msgpack

    keys = Keys("garbage")
    payloads = [b"\x00\xff garbage", b"\x81\xa1v\x63", b"\x93\x01\x02\x03"]
    nan_state = msgpack.packb({"v": 2, "kind": "state", "seq": 1, "stamp": 0.0, "drone": "cf1", "tick": 0,
                               "t": 0.0, "pos": [float("nan")] * 3, "vel": [0.0] * 3, "in_range": []})
    keyed = [(key, payload) for key in (keys.state("cf1", "c0_5"), keys.setpoint("cf2"), keys.plan("cf3"),
                                        keys.telemetry("cf1")) for payload in payloads + [nan_state]]
    out = run_under_fire(short, tmp_path, "garbage", keyed, 0.05)
    rec = load_run(out.run_dir)
    assert out.summary.completed and out.summary.agent_collisions == 0
    bad = rec.info["bad_messages"]  # the recorder's counts: every key it listens to was hit
    assert all(bad.get(key, 0) > 0 for key in (keys.state("cf1", "c0_5"), keys.setpoint("cf2"),
                                               keys.telemetry("cf1")))


def test_realtime_run_over_lossy_neighbour_links_has_no_collision(short, tmp_path):
    """Wall clock, agents asynchronous; 60 % of neighbour states and plans dropped, 20 % late."""
    out = run_distributed(short, seed=1, lockstep=False, runs_root=tmp_path, progress=False,
                          impair="drop=0.6,delayed=0.2,delay=0.3")
    done, rec = crossed_all(out.run_dir)
    assert rec.info["clock"] == "realtime" and rec.info["impairment"]
    assert done and out.summary.agent_collisions == 0 and out.summary.obstacle_collisions == 0
    stale = rec.trajectory.extra["stale_neighbours"].max(axis=0)
    assert (stale > 0).all()  # every agent flew on extrapolated neighbours for a while
    loop = rec.info["loop_latency"]
    assert loop["steps"] > 0 and "median_ms" in loop


@pytest.mark.parametrize("secure", [False, True], ids=["plain", "secure"])
def test_processes_on_a_router_with_an_agent_started_outside_the_orchestrator(short, tmp_path, secure):
    """The two-machine layout on one machine: `swarm router`, `swarm agent --connect`, `swarm run --external`
    (secure: as docs/security.md has it, `swarm pki init`, then every command with --secure)."""
    import subprocess
    import sys

    from orchestrator.distributed import _child_env
    from swarm_common.world import make_world

    port, swarm_id = free_port(), "routed"
    endpoint = f"{'tls' if secure else 'tcp'}/127.0.0.1:{port}"
    world = tmp_path / "world.toml"
    world.write_text(make_world(short, 1).resolved_scenario().to_toml())
    cli = [sys.executable, "-m", "orchestrator.cli"]
    pki = str(tmp_path / "pki")
    secure_args = ["--secure", "--pki", pki] if secure else []
    if secure:
        subprocess.run([*cli, "pki", "init", "--agents", "3", "--pki", pki], env=_child_env(), check=True,
                       capture_output=True)
    router = subprocess.Popen([*cli, "router", "--listen", endpoint, *secure_args,
                               *(["--swarm-id", swarm_id, "--agents", "3"] if secure else [])], env=_child_env(),
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    agent = None
    try:
        assert "listening" in router.stdout.readline()
        agent = subprocess.Popen([*cli, "agent", "--drone", "cf3", "--scenario", str(world), "--swarm-id", swarm_id,
                                  "--connect", endpoint, *secure_args], env=_child_env(),
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        out = run_distributed(short, seed=1, runs_root=tmp_path, progress=False, swarm_id=swarm_id,
                              bus=BusConfig(connect=(endpoint,), pki=pki if secure else None), external=["cf3"])
        done, rec = crossed_all(out.run_dir)
        assert done and out.summary.agent_collisions == 0
        assert (rec.trajectory.extra["status"][:-1, 2] >= 0).all()  # cf3's telemetry came through the router
        assert agent.wait(10) == 0  # the run's stop reached the outside agent
    finally:
        for proc in (agent, router):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(5)
                except subprocess.TimeoutExpired:
                    proc.kill()


def test_run_from_another_folder_with_relative_paths_and_a_plugin_controller(tmp_path, env_with_repo):
    """Children run in the repository: every path they get (run folder, plug-in file) must be absolute."""
    import shutil
    import subprocess

    from conftest import REPO, SWARM

    (tmp_path / "short.toml").write_text(SHORT)
    shutil.copy(REPO / "examples" / "custom_controller.py", tmp_path / "mine.py")
    done = subprocess.run([*SWARM, "run", "--scenario", "short.toml", "--seed", "1", "--view", "none",
                           "--controller", "mine.py:make", "--runs", "records"], cwd=tmp_path, env=env_with_repo,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    (run_dir,) = (tmp_path / "records").iterdir()
    rec = load_run(run_dir)
    assert rec.info["controller"] == f"{tmp_path / 'mine.py'}:make" and "plugin-make" in run_dir.name
    assert rec.info["exit_codes"] and all(code == 0 for code in rec.info["exit_codes"].values())
    done_all, _ = crossed_all(run_dir)
    assert done_all


def test_well_formed_forgeries_receivers_can_reject_leave_a_lockstep_run_bit_identical(short, tmp_path):
    """Wrong-key, extreme, malformed, far-future and replayed messages on state, plan, telemetry, clock,
    setpoint and cmd change nothing."""
    import msgpack

    from swarm_common.wire import Clock, Command, PlanMsg, Setpoint, State, Telemetry, cell_of, encode

    clean = run_distributed(short, seed=1, runs_root=tmp_path / "clean", progress=False)
    keys = Keys("forged")
    far = State(drone="cf1", tick=0, t=0.0, pos=np.array([0.0, 2.0, 1.5]), vel=np.zeros(3))
    future = State(drone="cf1", tick=10**6, t=1e5, pos=far.pos, vel=np.zeros(3))
    fast = State(drone="cf1", tick=2, t=0.2, pos=far.pos, vel=np.array([40.0, 0.0, 0.0]))
    extreme = msgpack.packb({**msgpack.unpackb(encode(far)), "pos": [1e308, 0.0, 0.0], "tick": 2**40})
    overflow = msgpack.packb({**msgpack.unpackb(encode(Telemetry(drone="cf1", tick=5))), "iterations": 2**63 - 1})
    tiny_dt = msgpack.packb({**msgpack.unpackb(encode(PlanMsg(drone="cf2", tick=0, t0=0.0, dt=0.1,
                                                              states=np.zeros((21, 6))))), "dt": 1e-300})
    mapped = msgpack.packb({**msgpack.unpackb(encode(far)), "vel": {"x": 1.0}})
    cell = cell_of(far.pos)
    forged = [
        (keys.state("cf2", cell), encode(far)),  # cf1's state on cf2's key: would move cf1 in every agent
        (keys.state("cf1", "c9_9"), encode(far)),  # on another cell's key than its position's
        (keys.state("cf1", cell), extreme), (keys.state("cf1", cell), mapped),
        (keys.telemetry("cf1"), overflow), (keys.plan("cf2"), tiny_dt),
        (keys.cmd("cf3"), encode(Command(target="all", command="stop"))),  # a stop for all on one drone's key
        (keys.state("cf1", cell), encode(future)),  # far-future: would pin cf1's state in every agent
        (keys.clock(), encode(Clock(tick=10**6, t=1e5))),  # far-future tick
        (keys.clock(), encode(Clock(tick=0, t=0.0))),  # replayed: tick 0 again and again
        (keys.setpoint("cf2"), encode(Setpoint(drone="cf2", tick=10**6, acc=np.array([3.0, 0.0, 0.0])))),
        (keys.state("cf1", cell), encode(fast)),  # no drone flies at 40 m/s
        (keys.setpoint("cf3"), encode(Setpoint(drone="cf3", tick=2, acc=np.array([0.0, 90.0, 0.0])))),
    ]
    attacked = run_under_fire(short, tmp_path / "attacked", "forged", forged, 0.02)
    a, b = load_run(clean.run_dir), load_run(attacked.run_dir)
    np.testing.assert_array_equal(a.trajectory.pos, b.trajectory.pos)
    np.testing.assert_array_equal(a.trajectory.acc_cmd, b.trajectory.acc_cmd)
    bad = b.info["bad_messages"]
    assert bad.get(keys.state("cf2", cell), 0) > 0 and bad.get(keys.state("cf1", cell), 0) > 0
    assert bad.get(keys.state("cf1", "c9_9"), 0) > 0
    assert bad.get(keys.telemetry("cf1"), 0) > 0
    reasons = b.info["bad_reasons"]
    assert reasons[keys.clock()] == {"tick far ahead": bad[keys.clock()]}  # the replays were not "bad": dropped
    assert reasons[keys.setpoint("cf2")] == {"tick far ahead": bad[keys.setpoint("cf2")]}
    assert reasons[keys.state("cf2", cell)] == {"wrong key": bad[keys.state("cf2", cell)]}
    assert set(reasons[keys.state("cf1", cell)]) == {"malformed", "tick far ahead", "implausible"}
    assert reasons[keys.setpoint("cf3")] == {"implausible": bad[keys.setpoint("cf3")]}
    assert b.trajectory.extra["iterations"].max() < 1000  # the forged 2**63 - 1 never reached the record


def test_one_drones_stop_stops_that_drone_not_the_run(short, tmp_path):
    """``cmd/cf3 stop`` ends cf3's agent (its drone brakes and hovers); the simulation flies the others on."""
    from swarm_common.wire import Command, Sequencer, encode

    port, swarm_id = free_port(), "one-stop"
    keys = Keys(swarm_id)
    sent = threading.Event()

    def stop_cf3():
        session = open_session(BusConfig(hub_port=port))
        got_state = threading.Event()
        sub = session.declare_subscriber(keys.state("cf3"), on_zenoh_thread(lambda s: got_state.set()))
        try:
            if got_state.wait(60):
                session.put(keys.cmd("cf3"), encode(Sequencer().stamp(Command(target="cf3", command="stop"))))
                sent.set()
        finally:
            sub.undeclare()
            session.close()

    thread = threading.Thread(target=stop_cf3, daemon=True)
    thread.start()
    try:
        out = run_distributed(short.with_overrides(mission={"duration": 12.0}), seed=1, runs_root=tmp_path,
                              progress=False, bus=BusConfig(hub_port=port), swarm_id=swarm_id)
    finally:
        thread.join(5)
    assert sent.is_set()
    rec = load_run(out.run_dir)
    lost = [e for e in rec.info["events"] if e["drone"] == "cf3"]
    assert lost and lost[0]["what"].startswith("controller-")
    x = rec.trajectory.pos[:, :, 0]
    assert (x[:, :2].max(axis=0) >= rec.scenario.arrival).all()  # cf1 and cf2 flew on and crossed
    assert x[-1, 2] < rec.scenario.arrival  # cf3 hovers where it was stopped


def test_the_sim_publishes_a_lost_controller_before_the_hovering_it_causes(short):
    """Loss of a controller's token and the step that then hovers its drone run on two threads; the
    events go out in the order they were decided, even when the loss's own put is the slow one."""
    import zenoh

    from simulator.bridge import SimBridge
    from swarm_common.wire import decode
    from swarm_common.world import make_world

    bridge = SimBridge(make_world(short, 1), BusConfig(hub_port=free_port()), "order", lockstep=False)
    session, published = bridge.session, []

    def slow_put(key, payload):
        what = decode(bytes(payload)).what
        if what == "controller-lost":
            time.sleep(0.3)  # the liveliness thread is slow to publish
        published.append(what)
        session.put(key, payload)

    class Gone:  # the liveliness sample of cf1's token dropped
        key_expr, kind = bridge.keys.alive("controller", "cf1"), zenoh.SampleKind.DELETE

    bridge.session = type("Slow", (), {"put": staticmethod(slow_put)})()
    try:
        with bridge.cond:
            bridge.controllers |= set(bridge.ids)
        alive = threading.Thread(target=bridge._on_alive, args=(Gone,))
        alive.start()
        with bridge.cond:
            assert bridge.cond.wait_for(lambda: "cf1" not in bridge.controllers, 5)
        bridge.decide(0)  # cf1 without a controller: it hovers
        alive.join(5)
    finally:
        bridge.session = session
        bridge.close()
    assert published == ["controller-lost", "hovering"]


def _start_run(tmp_path, env, extra: tuple[str, ...] = ()):
    import subprocess

    from conftest import SWARM

    (tmp_path / "short.toml").write_text(SHORT)
    proc = subprocess.Popen([*SWARM, "run", "--scenario", "short.toml", "--seed", "1", "--realtime", "--view",
                             "none", "--runs", "records", *extra], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    records = tmp_path / "records"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # until a checkpoint on disk holds 2 s of flight
        found = list(records.glob("*/trajectory.npz")) if records.is_dir() else []
        if found and proc.poll() is None and len(np.load(found[0])["t"]) >= 20:
            return proc, found[0].parent
        if proc.poll() is not None:
            raise AssertionError(f"swarm run ended before its first checkpoint: {proc.communicate()}")
        time.sleep(0.1)
    proc.kill()
    raise AssertionError("no checkpoint within 60 s")


def test_sigkill_mid_flight_leaves_a_readable_partial_record(tmp_path, env_with_repo):
    import signal

    from swarm_common.runrecord import recompute_metrics

    proc, run_dir = _start_run(tmp_path, env_with_repo)
    children = children_of(proc.pid)
    assert len(children) == 4  # simulator bridge and three agents
    try:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        # Each ends with its run (SIGTERM from the kernel, swarm_common.cli.end_with_launcher): the simulator
        # would fly on to the end of its mission, the agents 10 s on without their states' source.
        assert wait_until(lambda: not any(alive(p) for p in children), timeout=8.0), [p for p in children if alive(p)]
    finally:
        end_processes(children, grace=0.0)  # any left: stopped by PID
    rec = load_run(run_dir)
    assert rec.info["status"] == "flying (partial record)" and rec.info["controller"] == "nmpc"
    assert len(rec.trajectory.t) >= 20 and np.isfinite(rec.trajectory.pos).all()
    summary = recompute_metrics(run_dir)  # what swarm metrics does
    assert summary.samples > 0


def test_sigterm_stops_every_child_and_writes_the_record(tmp_path, env_with_repo):
    import signal

    proc, run_dir = _start_run(tmp_path, env_with_repo)
    children = [pid for pid, _ in children_of(proc.pid)]
    assert len(children) == 4  # simulator bridge and three agents
    proc.send_signal(signal.SIGTERM)
    proc.send_signal(signal.SIGTERM)  # a second one must not cut the clean-up short
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "interrupted" in err
    still = [pid for pid in children if _alive(pid)]
    assert still == []
    rec = load_run(run_dir)
    assert rec.info["status"] == "ended early: KeyboardInterrupt"
    assert all(code is not None for code in rec.info["exit_codes"].values())


def _alive(pid: int) -> bool:
    from pathlib import Path

    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.fixture
def tiny_folder(tmp_path):
    """A 64 KiB filesystem (tmpfs; needs root, which CI has): a runs folder that fills up."""
    import os
    import subprocess

    if os.geteuid() != 0:
        pytest.skip("mounting a tiny tmpfs needs root")
    folder = tmp_path / "tiny"
    folder.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(folder)]).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        (folder / "filler").write_bytes(b"x" * 60 * 1024)  # one page left
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], check=False)


@pytest.mark.parametrize("command", ["sim", "run"])
def test_a_full_runs_folder_is_one_clear_error_and_the_metrics_are_printed(tmp_path, env_with_repo, tiny_folder,
                                                                          command):
    import subprocess

    from conftest import SWARM

    (tmp_path / "short.toml").write_text(SHORT)
    done = subprocess.run([*SWARM, command, "--scenario", "short.toml", "--seed", "1", "--view", "none",
                           "--runs", str(tiny_folder)], cwd=tmp_path, env=env_with_repo, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 2, done.stderr[-2000:]
    assert "Traceback" not in done.stderr
    errors = [line for line in done.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and "No space left on device" in errors[0] and str(tiny_folder) in errors[0], errors
    # The flight is in memory: its metrics are printed all the same. Over the bus, the processes whose
    # logs cannot be written either (the same folder) fly on: they lose log lines, not the drone.
    assert "T   " in done.stdout and "(completed: every drone crossed the arrival plane)" in done.stdout


def test_fuzz_on_every_key_leaves_a_lockstep_run_bit_identical_and_is_counted(short, tmp_path):
    """From an outside session, seeded random bytes and well-formed messages of the wrong kind on
    every key of the wire contract, every 20 ms: the run is bit-identical to the clean one, every
    process exits normally, and the recorder counted what reached its keys."""
    import random

    from swarm_common.wire import Clock, Command, Event, LinkStats, Pose, Setpoint, State, encode

    clean = run_distributed(short, seed=1, runs_root=tmp_path / "clean", progress=False)
    keys = Keys("fuzzed")
    rng = random.Random(7)
    on_every_key = [keys.state("cf1", "c0_2"), keys.plan("cf1"), keys.setpoint("cf2"), keys.telemetry("cf3"),
                    keys.clock(), keys.cmd("all"), keys.cmd("cf1"), keys.event("sim"), keys.mocap("cf1"),
                    keys.mocap_status(), keys.link("cf1")]
    wrong_kind = {keys.state("cf1", "c0_2"): Setpoint(drone="cf1"), keys.plan("cf1"): State(drone="cf1"),
                  keys.setpoint("cf2"): Clock(tick=1), keys.telemetry("cf3"): Command(target="cf3"),
                  keys.clock(): Event(source="sim"), keys.cmd("all"): Pose(name="all"),
                  keys.event("sim"): LinkStats(drone="cf1")}
    messages = [(key, bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 80)))) for key in on_every_key]
    messages += [(key, encode(msg)) for key, msg in wrong_kind.items()]
    messages += [(keys.telemetry("cf1"), b"\x92" + b"\xc0" * 100_000)]  # 100 kB: not even decoded
    attacked = run_under_fire(short, tmp_path / "attacked", "fuzzed", messages, 0.02)
    a, b = load_run(clean.run_dir), load_run(attacked.run_dir)
    np.testing.assert_array_equal(a.trajectory.pos, b.trajectory.pos)
    np.testing.assert_array_equal(a.trajectory.acc_cmd, b.trajectory.acc_cmd)
    assert all(code == 0 for code in b.info["exit_codes"].values()), b.info["exit_codes"]
    bad = b.info["bad_messages"]
    for key in (keys.state("cf1", "c0_2"), keys.setpoint("cf2"), keys.telemetry("cf3"), keys.clock(),
                keys.event("sim")):  # the recorder's keys: random bytes and the wrong kind, both counted
        assert b.info["bad_reasons"][key] == {"malformed": bad[key]} and bad[key] >= 20, (key, bad.get(key))
    assert all(agent["bad_messages"] >= 20 for agent in b.info["intake"].values()), b.info["intake"]
    assert b.info["bad_reasons"][keys.telemetry("cf1")] == {"too large": bad[keys.telemetry("cf1")]}


def test_a_secure_run_whose_router_dies_ends_with_a_clear_error(tmp_path, env_with_repo):
    """The router is every link of a secure run: killed mid-flight, the run ends at once with
    the reason, no child is left running, and the record of what was flown is kept."""
    import signal

    proc, run_dir = _start_run(tmp_path, env_with_repo, ("--secure", "--pki", str(tmp_path / "pki")))
    children = [pid for pid, _ in children_of(proc.pid)]
    routers = [pid for pid in children if b"\0router\0" in open(f"/proc/{pid}/cmdline", "rb").read()]
    assert len(routers) == 1 and len(children) == 5  # the router, the simulator bridge and three agents
    folders = []
    for pid in children:  # each child holds the fleet CA's certificate and its own key, nothing else
        argv = open(f"/proc/{pid}/cmdline", "rb").read().decode().split("\0")
        folder = Path(argv[argv.index("--pki") + 1])
        identity = ("router" if "router" in argv else "sim" if "sim-bridge" in argv
                    else f"agent-{argv[argv.index('--drone') + 1]}")
        assert sorted(p.name for p in folder.iterdir()) == sorted(["ca.pem", f"{identity}.pem", f"{identity}.key"])
        assert folder != tmp_path / "pki" and oct(folder.stat().st_mode & 0o777) == "0o700"
        folders.append(folder)
    os.kill(routers[0], signal.SIGKILL)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "the secure router exited (code -9)" in err, err[-2000:]
    assert [pid for pid in children if _alive(pid)] == []
    rec = load_run(run_dir)
    assert rec.info["status"] == "ended early: RuntimeError" and len(rec.trajectory.t) >= 20
    assert rec.info["transport"]["secure"] is True and rec.info["exit_codes"]["router"] == -9
    assert not any(folder.exists() for folder in folders)  # removed with the run


def test_connecting_to_a_router_of_ones_own_on_the_hub_port_starts_no_second_one(short, tmp_path):
    """A plain ``--connect`` to this machine's own router (``swarm router``) uses it: the run does
    not start a router of its own on that port (which would fail: address in use)."""
    import subprocess
    import sys

    from orchestrator.distributed import _child_env, stop_router
    from test_fly_emulated import wait_for_listener

    port = free_port()
    router = subprocess.Popen([sys.executable, "-m", "orchestrator.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"],
                              env=_child_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for_listener(port, 30)
        out = run_distributed(short, "decentralized", seed=1, runs_root=tmp_path, progress=False,
                              bus=BusConfig(hub_port=port, connect=(f"tcp/127.0.0.1:{port}",)))
        rec = load_run(out.run_dir)
        assert out.summary.completed and "router" not in rec.info["exit_codes"]
        assert rec.info["transport"] == {"secure": False, "router": f"tcp/127.0.0.1:{port}"}
    finally:
        stop_router(router)


def test_with_slots_each_slots_clock_names_the_drones_it_did_not_apply_and_the_recorder_joins_them(tmp_path):
    """A slot's clock names, of the drones not applied, only those of the slots decided so far this tick
    (a later slot's drone still carries the tick before's verdict); the recorder joins a tick's clocks,
    so a drone applied in a later slot is not blanked in the record, nor one not applied forgotten."""
    from orchestrator.recorder import Recorder
    from simulator.bridge import SimBridge
    from swarm_common.scenario import load_scenario
    from swarm_common.wire import Clock
    from swarm_common.world import make_world

    scenario = load_scenario("swarm-50").with_agents(6).with_overrides(mission={"phases": 3})  # cf1, cf4 slot 0 ...
    bridge = SimBridge(make_world(scenario, 1), BusConfig(hub_port=free_port()), "slot-clocks", lockstep=False)
    try:
        bridge.unapplied = ["cf2", "cf3", "cf4"]
        assert [bridge._clock(5, False, slot).unapplied for slot in range(3)] == [["cf4"], ["cf2", "cf4"],
                                                                                   ["cf2", "cf3", "cf4"]]
        assert bridge._clock(5, False, 2).slot == 2 and bridge._clock(5, False, 1).t == pytest.approx(0.5 + 0.1 / 3)
    finally:
        bridge.close()
    session = open_session(BusConfig(hub_port=free_port(), is_hub=True))
    rec = Recorder(session, Keys("slot-clocks"), [f"cf{i}" for i in range(1, 7)], dt=0.1, phases=3)
    try:
        for slot, named in enumerate((["cf4"], [], ["cf3"])):
            rec._on_clock(Clock(tick=6, slot=slot, unapplied=named), "k")
        assert rec.unapplied == {5: frozenset({"cf3", "cf4"})}
    finally:
        session.close()
