"""Hosts whose wall clocks disagree: the test offset, the recorder's estimates, events placed by
arrival, per-host figures (the flights across hosts are in test_multi_host.py)."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest

import swarm_common.clock as clock
from conftest import REPO, SWARM
from orchestrator.distributed import _child_env, free_port
from orchestrator.recorder import Recorder
from swarm_common.bus import COUNTER_WRAP, BusConfig, Traffic, counter_step, open_session, router_config
from swarm_common.wire import Clock, Event, Keys, Setpoint, State, Telemetry


@pytest.fixture
def offset(monkeypatch):
    """Set this process's test clock offset (s)."""
    def set_to(value: str | None) -> None:
        if value is None:
            monkeypatch.delenv(clock.CLOCK_OFFSET_ENV, raising=False)
        else:
            monkeypatch.setenv(clock.CLOCK_OFFSET_ENV, value)
        monkeypatch.setattr(clock, "_offset", None)

    yield set_to
    monkeypatch.setattr(clock, "_offset", None)


def test_the_offset_shifts_the_wall_clock_and_bad_values_are_refused(offset):
    import time

    offset("0.7")
    assert clock.wall_time() - time.time() == pytest.approx(0.7, abs=0.01)
    offset("-0.4")
    assert clock.wall_time() - time.time() == pytest.approx(-0.4, abs=0.01)
    offset(None)
    assert clock.clock_offset() == 0.0
    for bad in ("soon", "nan", "inf", "1e6"):
        offset(bad)
        with pytest.raises(ValueError, match=clock.CLOCK_OFFSET_ENV):
            clock.clock_offset()


def test_swarm_refuses_a_bad_offset_before_anything_starts():
    env = {**_child_env(), clock.CLOCK_OFFSET_ENV: "tomorrow"}
    done = subprocess.run([*SWARM, "scenario", "list"], env=env, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert "SWARM_CLOCK_OFFSET='tomorrow' is not a number of seconds" in done.stderr
    assert "Traceback" not in done.stderr


@pytest.fixture
def recorder():
    session = open_session(BusConfig(hub_port=free_port(), is_hub=True))
    rec = Recorder(session, Keys("clocks"), ["cf1", "cf2"], dt=0.1, events_on_state_clock=True)
    yield rec
    session.close()


def state(drone: str, tick: int, stamp: float) -> State:
    return State(drone=drone, tick=tick, t=tick * 0.1, pos=np.zeros(3), vel=np.zeros(3), stamp=stamp)


def test_events_are_placed_by_their_arrival_and_offsets_come_from_the_traffic(recorder):
    """The states' sender runs 0.7 s ahead of the recorder; cf2's controller 5 s behind. An event
    from that controller's host lands at the flight time of its arrival, not 5 s off."""
    now = clock.wall_time()
    recorder._on_state(state("cf1", 20, now + 0.7), "k")
    recorder._on_setpoint(Setpoint(drone="cf1", tick=20, t=2.0, acc=np.zeros(3), stamp=now + 0.01), "k")
    recorder._on_setpoint(Setpoint(drone="cf2", tick=20, t=2.0, acc=np.zeros(3), stamp=now - 5.0), "k")
    recorder._on_event(Event(source="radio", what="hovering", drone="cf2", t=123.0, stamp=now - 5.0), "k")
    (event,) = recorder.events
    assert event["t"] == pytest.approx(2.0, abs=0.1)  # by stamps it would be -3.7 s
    recorder._on_telemetry(Telemetry(drone="cf1", tick=20, host="ground"), "k")
    recorder._on_telemetry(Telemetry(drone="cf2", tick=20, host="companion"), "k")
    offsets = recorder.clock_offsets()
    assert offsets["state_sender_ahead_ms"] == pytest.approx(700.0, abs=100)
    ahead = offsets["controller_hosts_ahead_ms"]
    assert ahead["ground"] == pytest.approx(0.0, abs=100)
    assert ahead["companion"] == pytest.approx(-5000.0, abs=100)


def test_a_faster_state_lowers_the_estimates_and_one_slow_state_does_not_raise_them(recorder):
    now = clock.wall_time()
    recorder._on_state(state("cf1", 1, now - 0.3), "k")  # waited 0.3 s somewhere
    recorder._on_state(state("cf1", 2, now), "k")
    recorder._on_state(state("cf1", 3, now - 0.5), "k")
    assert recorder.clock_offsets()["state_sender_ahead_ms"] == pytest.approx(0.0, abs=100)
    # Arriving at once, the newest (t = 0.3 s) came fastest from the simulation's clock: it fixes t = 0
    assert recorder.state_clock_origin == pytest.approx(now - 0.3, abs=0.05)


def test_traffic_and_latency_per_controller_host(recorder):
    now = clock.wall_time()
    for tick in range(11):
        for drone, host, lag in (("cf1", "ground", 0.01), ("cf2", "companion", 0.03)):
            recorder._on_state(state(drone, tick, now + tick * 0.1), "k")
            recorder.setpoint_arrival[(tick, drone)] = now + tick * 0.1 + lag
            recorder._on_telemetry(Telemetry(drone=drone, tick=tick, host=host, messages_in=20 * tick,
                                             bytes_in=1000 * tick, messages_out=3 * tick, bytes_out=900 * tick), "k")
    traffic = recorder.traffic_per_host()
    assert traffic["ground"]["drones"] == ["cf1"] and traffic["companion"]["drones"] == ["cf2"]
    assert traffic["ground"]["messages_in_per_s"] == pytest.approx(200.0)
    assert traffic["companion"]["bytes_out_per_s"] == pytest.approx(9000.0)
    latency = recorder.loop_latency(0.1)
    assert latency["by_host"]["ground"]["median_ms"] == pytest.approx(10.0, abs=1)
    assert latency["by_host"]["companion"]["median_ms"] == pytest.approx(30.0, abs=1)
    assert latency["by_host"]["ground"]["steps"] == 10  # the last tick is the end of the run
    assert latency["median_ms"] == pytest.approx(20.0, abs=11)


def test_the_latency_splits_at_the_setpoint_stamp_for_the_controllers_on_this_host(recorder):
    """cf1's controller runs on the recorder's host: its setpoints' stamps split the latency into the
    way to the setpoint's put and the way back. cf2's runs elsewhere (another clock): not in the split."""
    for tick in range(11):
        for drone, host in (("cf1", recorder.host), ("cf2", "companion")):
            sent = clock.wall_time() - 0.05
            recorder._on_state(state(drone, tick, sent), "k")
            answer = Setpoint(drone=drone, tick=tick, t=tick * 0.1, acc=np.zeros(3), stamp=sent + 0.03)
            recorder._on_setpoint(answer, "k")
            recorder._on_telemetry(Telemetry(drone=drone, tick=tick, host=host), "k")
    split = recorder.loop_latency(0.1)["split"]
    assert split["steps"] == 10  # cf1's, the last tick being the end of the run
    assert split["to_setpoint_ms"]["median"] == pytest.approx(30.0, abs=0.01)
    assert split["to_recorder_ms"]["median"] == pytest.approx(20.0, abs=5)
    assert split["to_recorder_ms"]["p99"] >= split["to_recorder_ms"]["median"]


def test_with_slots_a_drones_latency_counts_from_its_slots_clock():
    """mission.phases = 2: cf2's Nearby goes out half a period after the tick's states, with the clock
    of slot 1; its latency counts from that clock's stamp (from the states' stamp it would read 50 ms
    more, and each of its steps would miss the period). A slot whose clock never came counts from the
    states' stamp (never less than the latency was)."""
    session = open_session(BusConfig(hub_port=free_port(), is_hub=True))
    rec = Recorder(session, Keys("slots"), ["cf1", "cf2"], dt=0.1, phases=2)
    try:
        starts = {}
        for tick in range(11):
            start = starts[tick] = clock.wall_time() - 0.2
            rec._on_clock(Clock(tick=tick, t=tick * 0.1, stamp=start), "k")
            if tick != 4:  # slot 1's clock of tick 4 is lost
                if tick == 6:  # a clock of slot 1 stamped later comes first: it does not shorten the latency
                    rec._on_clock(Clock(tick=tick, t=tick * 0.1 + 0.05, slot=1, stamp=start + 0.159), "k")
                rec._on_clock(Clock(tick=tick, t=tick * 0.1 + 0.05, slot=1, stamp=start + 0.15), "k")
            for drone in ("cf1", "cf2"):
                rec._on_state(state(drone, tick, start), "k")
            rec.setpoint_arrival[(tick, "cf1")] = start + 0.01
            rec.setpoint_arrival[(tick, "cf2")] = start + 0.16
        latency = rec.loop_latency(0.1)
        assert latency["steps"] == 20 and latency["missed"] == 1  # cf2 at tick 4: 160 ms from the states
        assert latency["median_ms"] == pytest.approx(10.0, abs=0.01)
        assert latency["max_ms"] == pytest.approx(160.0, abs=0.01)
        assert rec.slot_stamps[(6, 1)] == starts[6] + 0.15  # (the earlier of the two)
    finally:
        session.close()


def test_traffic_counts_each_way_and_wraps_as_the_wire_needs():
    traffic = Traffic()
    traffic.took_in(100)
    traffic.took_in(20)
    traffic.put_out(7)
    assert traffic.counters() == {"messages_in": 2, "bytes_in": 120, "messages_out": 1, "bytes_out": 7}
    traffic.bytes_in = COUNTER_WRAP + 5
    assert traffic.counters()["bytes_in"] == 5
    assert counter_step(COUNTER_WRAP - 10, 5) == 15  # across the wrap
    assert counter_step(1000, 40) == 40  # gone back a little: its sender restarted from 0
    assert counter_step(40, 1000) == 960


def test_wrapping_and_restarting_counters_add_up_over_the_flight(recorder):
    """Counters past 2^31 wrap on the wire; an agent that restarts begins again from 0: the rates
    stay the traffic that flowed, never negative."""
    for tick, bytes_in in ((0, COUNTER_WRAP - 1000), (10, 500), (20, 300), (30, 1300)):  # wrap, then restart
        recorder._on_telemetry(Telemetry(drone="cf1", tick=tick, host="ground", bytes_in=bytes_in), "k")
    recorder._on_telemetry(Telemetry(drone="cf1", tick=15, host="ground", bytes_in=10**9), "k")  # late: ignored
    row = recorder.traffic_per_host()["ground"]
    assert row["bytes_in_per_s"] == pytest.approx((1500 + 300 + 1000) / 3.0)


def test_one_far_off_stamp_does_not_move_the_offset_estimate(recorder):
    now = clock.wall_time()
    for second in range(5):
        recorder.setpoint_lag["cf1"].add(now + second, 0.002)
    recorder.setpoint_lag["cf1"].add(now + 2.5, -1e12)  # one stamp a forger (or a glitch) set far ahead
    recorder._on_telemetry(Telemetry(drone="cf1", tick=1, host="ground"), "k")
    assert recorder.clock_offsets()["controller_hosts_ahead_ms"]["ground"] == pytest.approx(-2.0, abs=0.01)


def test_host_names_on_the_wire_are_plain():
    from swarm_common.wire import WireError, decode, encode

    assert decode(encode(Telemetry(drone="cf1", host="lab-pc.local"))).host == "lab-pc.local"
    for bad in ("\x1b[2Jhost", "two\nlines", "x" * 65, "-leading"):
        with pytest.raises(WireError, match="telemetry.host"):
            decode(encode(Telemetry(drone="cf1", host=bad)))


def test_a_router_joins_other_routers_but_not_in_secure_mode(capsys):
    from orchestrator.cli import main

    conf = router_config(["tcp/127.0.0.1:7447"], connect=["tcp/10.0.0.1:7447"])
    assert '"tcp/10.0.0.1:7447"' in conf.get_json("connect/endpoints")
    assert main(["router", "--secure", "--connect", "tcp/10.0.0.1:7447", "--swarm-id", "x", "--agents", "2"]) == 2
    assert "--connect to another router does not combine with it" in capsys.readouterr().err


def test_the_hosts_table_survives_partial_and_edited_records():
    from orchestrator.recorder import hosts_table

    good = {"traffic_per_host": {"a": {"drones": ["cf1"], "messages_in_per_s": 110.0, "bytes_in_per_s": 68000.0,
                                       "messages_out_per_s": 30.0, "bytes_out_per_s": 15700.0},
                                 "b": {"drones": ["cf2"], "messages_in_per_s": 110.0, "bytes_in_per_s": 68000.0,
                                       "messages_out_per_s": 30.0, "bytes_out_per_s": 15700.0}},
            "loop_latency": {"by_host": {"a": {"steps": 10, "missed": 0, "median_ms": 39.4, "p99_ms": 67.8,
                                               "local": True}}},
            "clock_offsets": {"controller_hosts_ahead_ms": {"a": -0.8, "b": -1100.0}}}
    text = hosts_table(good)
    assert "a (here)" in text and "39.4 / 67.8" in text and "-1100.0" in text and "68.0 / 15.7" in text
    assert hosts_table({}) is None and hosts_table({"traffic_per_host": good["traffic_per_host"]}) is not None
    for broken in ({**good, "loop_latency": {"by_host": None}}, {**good, "clock_offsets": {"controller_hosts_ahead_ms": None}},
                   {**good, "traffic_per_host": {"a": {"messages_in_per_s": None}, "b": {}}},
                   {**good, "traffic_per_host": {"a": None, "b": "x"}}, {**good, "loop_latency": [1, 2]}):
        assert "per host" in hosts_table(broken)


def test_a_checkpoints_arrays_are_built_outside_the_lock_the_handlers_wait_on(recorder):
    """The handlers take each message's arrival time (the loop's latency) and then the recorder's
    lock; a checkpoint (the whole record, every second) holds that lock only to copy what it
    reads, never while it builds the arrays, or every arrival behind it would be measured late."""
    now = clock.wall_time()
    for tick in range(3):
        for d in ("cf1", "cf2"):
            recorder._on_state(state(d, tick, now), "k")
            recorder._on_setpoint(Setpoint(drone=d, tick=tick, t=tick * 0.1, acc=np.ones(3), stamp=now), "k")
            recorder._on_telemetry(Telemetry(drone=d, tick=tick, solve_time=0.001 * (tick + 1)), "k")
    lock = recorder.lock

    class Watched(dict):
        def items(self):
            assert not lock.locked(), "the arrays are built under the handlers' lock"
            return super().items()

    recorder.index = Watched(recorder.index)
    traj = recorder.trajectory(0.1)
    assert traj.pos.shape == (3, 2, 3) and traj.acc_cmd.sum() == 3 * 2 * 3
    assert traj.extra["solve_time"][:, 0].tolist() == pytest.approx([0.001, 0.002, 0.003])
