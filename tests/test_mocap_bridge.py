"""The mocap bridge: filter, outlier and timeout logic by hand, then the bridge on a real bus."""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from mocap_bridge.bridge import MocapBridge, MocapConfig, body_map
from mocap_bridge.filter import BodyTrack, FilterConfig, Outcome
from mocap_bridge.sources import BodyFrame
from orchestrator.distributed import _child_env, free_port
from swarm_common.bus import BusConfig, on_zenoh_thread, open_session
from swarm_common.schema import ConfigError, build
from swarm_common.wire import Event, Keys, MocapStatus, Nearby, PlanMsg, Pose, Sequencer, State, WireError, decode, encode

pytestmark = pytest.mark.slow  # processes or closed-loop flights: `make test-fast` skips them

REPO = Path(__file__).resolve().parent.parent
CFG = FilterConfig(cutoff_hz=2.0, max_speed=5.0, reinit_after=3, timeout=0.3)
U = np.array([0.5, -0.2, 0.1])  # m/s
P0 = np.array([1.0, 2.0, 1.0])


def fly(track: BodyTrack, times, u=U, p0=P0) -> list[Outcome]:
    """Constant-velocity frames at the given source times (the local clock equals them here)."""
    return [track.update(t, p0 + u * t, now=t) for t in times]


# --- filter, outliers, timeout (pure) ---------------------------------------------------------

def test_first_frame_sets_the_position_with_zero_velocity():
    track = BodyTrack(CFG)
    assert track.update(0.0, P0, now=0.0) is Outcome.INITIALISED
    np.testing.assert_array_equal(track.estimate.pos, P0)
    np.testing.assert_array_equal(track.estimate.vel, np.zeros(3))
    assert track.tracked


def test_one_frame_gives_alpha_times_the_finite_difference():
    track = BodyTrack(CFG)
    fly(track, [0.0, 0.01])
    alpha = 1 - math.exp(-0.01 / CFG.tau)  # tau = 1 / (2 pi 2 Hz)
    np.testing.assert_allclose(track.estimate.vel, alpha * U, rtol=1e-12)


def test_constant_velocity_reads_the_closed_form_however_the_frames_are_spaced():
    regular = np.arange(0.0, 1.0 + 1e-9, 0.01)
    gaps = np.random.default_rng(0).uniform(0.002, 0.05, 60)
    irregular = np.concatenate([[0.0], np.cumsum(gaps)])
    for times in (regular, irregular):
        track = BodyTrack(CFG)
        assert set(fly(track, times)[1:]) == {Outcome.ACCEPTED}
        elapsed = times[-1] - times[0]
        np.testing.assert_allclose(track.estimate.vel, U * (1 - math.exp(-elapsed / CFG.tau)), rtol=1e-9)
    settled = BodyTrack(CFG)
    fly(settled, np.arange(0.0, 2.0, 0.01))  # 25 time constants
    np.testing.assert_allclose(settled.estimate.vel, U, atol=1e-9)


def test_a_one_metre_jump_in_one_frame_is_rejected_and_the_estimate_kept():
    track = BodyTrack(CFG)
    fly(track, np.arange(0.0, 0.5, 0.01))
    before = track.estimate
    t = 0.5
    assert track.update(t, P0 + U * t + [1.0, 0.0, 0.0], now=t) is Outcome.REJECTED_SPEED
    assert track.estimate is before
    assert fly(track, [0.51]) == [Outcome.ACCEPTED]  # the next good frame continues the track
    assert track.outlier_streak == 0


def test_the_track_restarts_where_agreeing_outliers_say_after_reinit_after_of_them():
    track = BodyTrack(CFG)
    fly(track, np.arange(0.0, 0.5, 0.01))
    moved = P0 + [1.0, 0.0, 0.0]  # the body really is 1 m away now, moving on at U
    times = [0.50, 0.51, 0.52, 0.53]
    outcomes = [track.update(t, moved + U * t, now=t) for t in times]
    assert outcomes == [Outcome.REJECTED_SPEED] * 3 + [Outcome.REINITIALISED]
    np.testing.assert_array_equal(track.estimate.pos, moved + U * 0.53)
    np.testing.assert_array_equal(track.estimate.vel, np.zeros(3))
    assert track.update(0.54, moved + U * 0.54, now=0.54) is Outcome.ACCEPTED


def test_outliers_that_disagree_with_each_other_never_restart_the_track():
    track = BodyTrack(CFG)
    fly(track, [0.0, 0.01])
    far = [P0 + [3.0, 0, 0], P0 - [3.0, 0, 0]]
    outcomes = [track.update(0.02 + 0.01 * k, far[k % 2], now=0.02 + 0.01 * k) for k in range(20)]
    assert set(outcomes) == {Outcome.REJECTED_SPEED}
    assert track.estimate.t == 0.01


def test_non_finite_positions_and_stale_time_stamps_are_rejected():
    track = BodyTrack(CFG)
    fly(track, [0.0, 0.01])
    before = track.estimate
    assert track.update(0.02, [np.nan, 0.0, 1.0], now=0.02) is Outcome.REJECTED_NONFINITE
    assert track.update(0.02, [np.inf, 0.0, 1.0], now=0.02) is Outcome.REJECTED_NONFINITE
    assert track.update(math.nan, P0, now=0.02) is Outcome.REJECTED_NONFINITE
    assert track.update(0.02, [1.0, 2.0], now=0.02) is Outcome.REJECTED_NONFINITE
    assert track.update(0.01, P0 + U * 0.01, now=0.02) is Outcome.REJECTED_ORDER
    assert track.update(0.005, P0, now=0.02) is Outcome.REJECTED_ORDER
    assert track.estimate is before


def test_a_body_unseen_past_the_timeout_is_lost_once_and_recovers_reinitialised():
    track = BodyTrack(CFG)
    fly(track, [0.0, 0.01, 0.02])
    assert not track.expire(now=0.02 + 0.3)  # exactly the timeout: still tracked
    assert track.expire(now=0.02 + 0.31)
    assert not track.tracked and not track.expire(now=5.0)  # flagged once
    t = 5.0
    assert track.update(t, P0 + [2.0, 0.0, 0.0], now=t) is Outcome.RECOVERED  # anywhere: the body was lost
    assert track.tracked
    np.testing.assert_array_equal(track.estimate.vel, np.zeros(3))


def test_rejected_frames_do_not_keep_a_body_alive():
    track = BodyTrack(CFG)
    fly(track, [0.0])
    for k in range(1, 40):  # garbage every 10 ms, never two alike
        track.update(0.01 * k, P0 + [10.0 * (-1) ** k, 0, 0], now=0.01 * k)
    assert track.expire(now=0.39)


def test_bodies_come_from_the_crazyflies_file_and_flags_override_it():
    emulator = REPO / "config" / "crazyflies-emulator.toml"
    assert body_map(emulator) == (("cf1", "cf1"), ("cf2", "cf2"), ("cf3", "cf3"))
    pairs = dict(body_map(emulator, ["marker_a=cf2", "extra=cf9"]))
    assert pairs == {"cf1": "cf1", "marker_a": "cf2", "cf3": "cf3", "extra": "cf9"}
    with pytest.raises(ConfigError, match="NAME=DRONE"):
        body_map(None, ["cf1"])
    with pytest.raises(ConfigError, match="no rigid bodies"):
        build(MocapConfig, {}, "mocap")
    with pytest.raises(ConfigError, match="mapped twice: cf1"):
        build(MocapConfig, {"bodies": [("a", "cf1"), ("b", "cf1")]}, "mocap")
    with pytest.raises(ConfigError, match="max_speed"):
        build(MocapConfig, {"bodies": [("a", "cf1")], "filter": {"max_speed": -1.0}}, "mocap")


# --- the bridge on a real bus ----------------------------------------------------------------

class BusWatch:
    """What the bridge publishes, as seen from the hub, with a condition to wait on."""

    def __init__(self, session, keys: Keys) -> None:
        self.cond = threading.Condition()
        self.states: dict[str, list[State]] = {}
        self.events: list[Event] = []
        self.statuses: list[MocapStatus] = []
        self._subs = [session.declare_subscriber(key, on_zenoh_thread(self._on_sample))
                      for key in (keys.state(), keys.event(), keys.mocap_status())]

    def _on_sample(self, sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes())
        except WireError:
            return
        with self.cond:
            if isinstance(msg, State):
                self.states.setdefault(msg.drone, []).append(msg)
            elif isinstance(msg, Event):
                self.events.append(msg)
            elif isinstance(msg, MocapStatus):
                self.statuses.append(msg)
            self.cond.notify_all()

    def wait(self, predicate, timeout: float, what: str) -> None:
        with self.cond:
            assert self.cond.wait_for(predicate, timeout), f"timed out waiting for {what}"

    def count(self, drone: str) -> int:
        return len(self.states.get(drone, []))

    def event(self, what: str, drone: str) -> Event | None:
        return next((e for e in self.events if e.what == what and e.drone == drone), None)

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


class PosePublisher:
    """Bodies moving at constant velocity, one Pose each every 20 ms, on the source's own clock."""

    def __init__(self, session, keys: Keys, bodies: dict[str, np.ndarray], u: np.ndarray) -> None:
        self.session, self.keys, self.bodies, self.u = session, keys, bodies, u
        self.active = frozenset(bodies)  # replaced, never mutated, while the thread reads it
        self.glitch = threading.Event()  # next frame of cf1 jumps 1 m, once
        self.seq = Sequencer()
        self.t0 = time.monotonic()
        self.frame = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.wait(0.02):  # pacing of a 50 Hz source, not synchronisation
            self.frame += 1
            t = time.monotonic() - self.t0
            for name in sorted(self.active):
                pos = self.bodies[name] + self.u * t
                if name == "cf1" and self.glitch.is_set():
                    self.glitch.clear()
                    pos = pos + [1.0, 0.0, 0.0]
                msg = Pose(name=name, frame=self.frame, t=t, pos=pos)
                self.session.put(self.keys.mocap(name), encode(self.seq.stamp(msg)))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)


@pytest.fixture
def hub():
    port = free_port()
    session = open_session(BusConfig(hub_port=port, is_hub=True))
    try:
        yield port, session
    finally:
        session.close()


@pytest.fixture
def start_process(tmp_path):
    procs: list[tuple[subprocess.Popen, Path]] = []

    def start(args: list[str]) -> subprocess.Popen:
        log_path = tmp_path / f"proc{len(procs)}.log"
        with open(log_path, "w") as log_file:
            proc = subprocess.Popen([sys.executable, "-m", "orchestrator.cli", *args], env=_child_env(),
                                    stdout=log_file, stderr=subprocess.STDOUT, cwd=str(REPO))
        procs.append((proc, log_path))
        return proc

    try:
        yield start
    finally:
        for proc, log_path in procs:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(5)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            print(f"--- {log_path.name} ---\n{log_path.read_text()[-3000:]}")


def tick_of(t: float, dt: float = 0.1) -> int:
    return int((t + 1e-6) / dt)


def test_bridge_process_turns_bus_poses_into_states(hub, start_process):
    port, session = hub
    keys = Keys("mocaptest")
    watch = BusWatch(session, keys)
    proc = start_process(["mocap", "--source", "bus", "--crazyflies", str(REPO / "config" / "crazyflies-emulator.toml"),
                          "--swarm-id", "mocaptest", "--hub-port", str(port), "--cutoff", "5", "--max-speed", "5"])
    bodies = {"cf1": np.array([0.0, 0.0, 1.0]), "cf2": np.array([1.0, 0.0, 1.0]), "ghost": np.zeros(3)}
    poses = PosePublisher(session, keys, bodies, U)
    try:
        watch.wait(lambda: watch.count("cf1") >= 10 and watch.count("cf2") >= 10 or proc.poll() is not None,
                   30, "the first states")
        assert proc.poll() is None
        for payload in (b"\x00\xff garbage", msgpack.packb({"v": 2, "kind": "pose", "name": "cf1"}),
                        msgpack.packb({"v": 2, "kind": "pose", "seq": 1, "stamp": 0.0, "name": "cf1", "frame": 1,
                                       "t": 1.0, "pos": [float("nan")] * 3})):
            session.put(keys.mocap("cf1"), payload)
        poses.glitch.set()
        after_garbage = watch.count("cf1")
        watch.wait(lambda: watch.count("cf1") >= after_garbage + 10, 10, "states after the garbage")
        assert proc.poll() is None

        with watch.cond:
            cf1 = list(watch.states["cf1"])
        ticks = [s.tick for s in cf1]
        assert all(b > a for a, b in zip(ticks, ticks[1:])), ticks
        for s in cf1[5:]:  # settled: the estimate is the true velocity, the glitch did not leak in
            np.testing.assert_allclose(s.vel, U, atol=0.02)
            along = np.dot(s.pos - bodies["cf1"], U) / np.dot(U, U)  # on the straight line it flies
            np.testing.assert_allclose(s.pos, bodies["cf1"] + U * along, atol=1e-9)
        assert set(watch.states) == {"cf1", "cf2"}

        poses.active = poses.active - {"cf2"}
        watch.wait(lambda: watch.event("body-lost", "cf2") is not None, 10, "body-lost cf2")
        lost_tick = tick_of(watch.event("body-lost", "cf2").t)
        watch.wait(lambda: watch.states["cf1"][-1].tick >= lost_tick + 3, 10, "cf1 states after the loss")
        with watch.cond:
            assert [s.tick for s in watch.states["cf2"] if s.tick >= lost_tick] == []
        watch.wait(lambda: any("cf2" in st.lost for st in watch.statuses), 10, "a status listing cf2 as lost")
        with watch.cond:
            status = next(st for st in watch.statuses if "cf2" in st.lost)
        assert "cf3" in status.lost and "cf1" not in status.lost  # cf3 was never seen
        assert status.frame_rate > 0 and status.frames > 0 and status.rejected >= 1  # the 1 m glitch

        poses.active = poses.active | {"cf2"}
        watch.wait(lambda: watch.event("body-recovered", "cf2") is not None, 10, "body-recovered cf2")
        recovered_tick = tick_of(watch.event("body-recovered", "cf2").t)
        watch.wait(lambda: watch.states["cf2"][-1].tick >= recovered_tick, 10, "cf2 states again")
        assert proc.poll() is None
    finally:
        poses.close()
        watch.close()
    proc.terminate()
    assert proc.wait(10) == 0  # SIGTERM is a clean stop


def test_bridge_reads_the_motioncapture_mock_in_process(hub):
    port, session = hub
    keys = Keys("mocapmock")
    watch = BusWatch(session, keys)
    config = MocapConfig(bodies=(("cf1", "cf1"), ("cf2", "cf2")), source="mock", status_period=0.2,
                         options=(("rigid_bodies", "cf1(1,2,3,1,0,0,0);ghost(0,0,0,1,0,0,0)"),))
    bridge = MocapBridge(config, BusConfig(hub_port=port), "mocapmock")
    frames = threading.Condition()
    estimates: list = []

    def on_estimate(drone, estimate) -> None:
        with frames:
            estimates.append((drone, estimate))
            frames.notify_all()

    bridge.add_listener(on_estimate)
    runner = threading.Thread(target=bridge.run, daemon=True)
    runner.start()
    try:
        with frames:
            assert frames.wait_for(lambda: len(estimates) >= 20, 10), "no full-rate estimates"
        watch.wait(lambda: watch.count("cf1") >= 3 and len(watch.statuses) >= 2, 10, "states and statuses")
        with watch.cond:
            state, status = watch.states["cf1"][-1], watch.statuses[-1]
        np.testing.assert_array_equal(state.pos, [1.0, 2.0, 3.0])
        np.testing.assert_array_equal(state.vel, np.zeros(3))
        assert status.lost == ["cf2"] and status.frame_rate > 0 and status.rejected == 0
        assert {drone for drone, _ in estimates} == {"cf1"}
        assert bridge.ingest(BodyFrame("cf1", 1e9, "not a position"), time.monotonic()) is Outcome.REJECTED_NONFINITE
        assert bridge.ingest(BodyFrame("cf1", 1e9, None), time.monotonic()) is Outcome.REJECTED_NONFINITE
        assert bridge.stats.unknown["ghost"] > 0
    finally:
        bridge.stop()
        runner.join(5)
        bridge.close()
        watch.close()
    assert not runner.is_alive()


def test_with_a_range_the_bridge_relays_one_nearby_message_per_drone_and_tick(hub):
    """``--comm-radius``: at 50 states a second, each drone's Nearby still goes once per tick, with
    the drones within range and a plan its agent put on ``plan/<drone>``."""
    port, session = hub
    keys = Keys("mocaprelay")
    got: dict[str, list[Nearby]] = {}
    cond = threading.Condition()

    def on_nearby(sample) -> None:
        msg = decode(sample.payload.to_bytes(), Nearby)
        with cond:
            got.setdefault(msg.drone, []).append(msg)
            cond.notify_all()

    sub = session.declare_subscriber(keys.nearby(), on_zenoh_thread(on_nearby))
    config = MocapConfig(bodies=(("cf1", "cf1"), ("cf2", "cf2"), ("cf3", "cf3")), source="mock", rate=50.0,
                         comm_radius=1.0, neighbours=2,
                         options=(("rigid_bodies", "cf1(0,0,1,1,0,0,0);cf2(0.5,0,1,1,0,0,0);cf3(5,0,1,1,0,0,0)"),))
    bridge = MocapBridge(config, BusConfig(hub_port=port), "mocaprelay")
    runner = threading.Thread(target=bridge.run, daemon=True)
    runner.start()
    try:
        with cond:
            assert cond.wait_for(lambda: len(got.get("cf1", [])) >= 3, 10), "no Nearby messages"
            tick = got["cf1"][-1].tick
        planned = PlanMsg(drone="cf2", tick=tick, t0=tick * 0.1, dt=0.1, states=np.zeros((21, 6)))
        session.put(keys.plan("cf2"), encode(Sequencer().stamp(planned)))
        with cond:
            assert cond.wait_for(lambda: any(p.tick == tick for m in got["cf1"] for p in m.plans), 10), \
                "cf2's plan never relayed to cf1"
            cf1, cf3 = list(got["cf1"]), list(got["cf3"])
        ticks = [m.tick for m in cf1]
        assert ticks == sorted(set(ticks))  # one message per tick, though 5 states per tick went out
        assert all(m.heard() == ["cf1", "cf2"] for m in cf1) and all(m.heard() == ["cf3"] for m in cf3)
        assert all(p.drone == "cf2" and p.tick < m.tick for m in cf1 for p in m.plans)
        assert bridge.relay.sent >= len(cf1) + len(cf3) and bridge.bad.total == 0
    finally:
        bridge.stop()
        runner.join(5)
        bridge.close()
        sub.undeclare()
