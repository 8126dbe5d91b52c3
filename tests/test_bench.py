"""``swarm bench``: the scaled scenarios and the loop table (the timings themselves are never asserted)."""

import json

import numpy as np
import pytest

from orchestrator.experiments.bench import (
    BenchCase, agent_threads, case_scenario, format_loop_table, format_split, format_threads, through_router,
)
from swarm_common.bus import ROUTED_FROM
from swarm_common.scenario import load_scenario


def test_a_swarm_with_a_range_is_widened_at_constant_density():
    base = load_scenario("swarm-50")
    for n in (5, 20, 50):
        sc = case_scenario(base, BenchCase("loop", "decentralized", n, 20), 300)
        assert sc.swarm.n_agents == n and sc.swarm.comm_radius == base.swarm.comm_radius
        assert sc.start.size[1] == pytest.approx(max(1.0, base.start.size[1] * n / 50))
        assert sc.start.size[0] == base.start.size[0] and sc.mission.duration == pytest.approx(30.0)


def test_a_swarm_hearing_everyone_grows_its_box_as_the_cube_root():
    sc = case_scenario(load_scenario("forest-c"), BenchCase("loop", "decentralized", 40, 20), None)
    assert sc.start.size == pytest.approx((2.0, 4.0, 2.0)) and sc.swarm.comm_radius is None


def test_loop_table_columns_stay_apart_with_large_numbers():
    row = {"agents": 50, "steps": 5775, "missed": 5775, "median_ms": 5945.5, "p99_ms": 30279.3, "max_ms": 39417.0,
           "solve_median_ms": 122.8, "solve_p99_ms": 1020.3, "cpu_ms_per_step": 3.8, "rss_mb_per_agent": 86.0,
           "pss_mb_per_agent": 41.0, "startup_s": 34.4, "received_per_agent_per_s": 95.0, "cpu_sim": 1.016, "orchestrator_percent": 118.0,
           "router_percent": 123.4, "collisions": 0, "routed": True, "load_at_start": 47.25}
    head, _, line, peers = format_loop_table([row, {**row, "routed": False, "router_percent": 0.0}]).splitlines()
    assert line.split() == ["50", "5775", "5775", "5945.5", "30279.3", "39417.0", "122.8", "1020.3", "3.8",
                            "86", "41", "34.4", "95", "102", "118", "123", "0", "47.25"]
    assert peers.split()[-3] == "peers" and len(line) == len(head) == len(peers)


def test_an_agents_cpu_by_thread_is_the_mean_over_the_agents_in_ms_per_step():
    by_thread = {"cf1": {"python": 0.02, "rx": 0.008}, "cf2": {"python": 0.01, "tx": 0.002},
                 "sim": {"python": 0.5}, "router": {"rx": 0.3}}  # (shares of one core; not agents)
    threads = agent_threads(by_thread, dt=0.1)
    assert list(threads) == ["python", "rx", "tx"]  # most first
    assert threads["python"] == pytest.approx(1.5) and threads["rx"] == pytest.approx(0.4)
    assert threads["tx"] == pytest.approx(0.1)  # (cf1 had none: 0 in its mean)
    line = format_threads({"agents": 2, "agent_threads_ms_per_step": threads})
    assert line == "  2 agents, CPU per step by thread (ms): python 1.50, rx 0.40, tx 0.10"
    assert format_threads({"agents": 2}).endswith("not measured")  # (a record from before the field)


def test_the_latency_split_line_reads_the_run_records_split():
    split = {"steps": 9, "to_setpoint_ms": {"median": 31.04, "p99": 61.0},
             "to_recorder_ms": {"median": 22.1, "p99": 50.2}}
    assert format_split({"agents": 50, "split": split}) == (
        "  50 agents, latency in two parts (ms, median / p99): state to setpoint put 31.0 / 61.0, "
        "put to the recorder 22.1 / 50.2")
    assert format_split({"agents": 50}) == ""  # (no controller on the recorder's host, or an older record)


def test_bench_loop_flies_as_swarm_run_does_unless_told():
    """Peers below ROUTED_FROM agents, a router from there on (swarm run's default); --router and
    --peers say otherwise, and not both at once."""
    from orchestrator.cli import build_parser

    assert [through_router(n, None) for n in (5, ROUTED_FROM - 1, ROUTED_FROM, 50)] == [False, False, True, True]
    assert through_router(5, True) and not through_router(50, False)
    parser = build_parser()
    assert parser.parse_args(["bench", "loop", "--peers"]).peers
    with pytest.raises(SystemExit):
        parser.parse_args(["bench", "loop", "--peers", "--router"])


@pytest.mark.slow  # starts 3 (and then 3 more and a router) processes, each with a bus session
def test_bench_idle_measures_every_session_it_started_as_peers_and_through_a_router(capsys, tmp_path):
    """`swarm bench idle`: N real processes, each an idle session of the bus as an agent declares
    it; each one's CPU comes back (a session that never reports is an error, not a smaller mean)."""
    from orchestrator.experiments.idle import bench_idle

    rows = bench_idle((3,), duration=0.5, settle=0.5, json_path=str(tmp_path / "idle.json")) + \
        bench_idle((3,), duration=0.5, routed=True, settle=0.5)
    assert [(r["sessions"], r["routed"]) for r in rows] == [(3, False), (3, True)]
    for row in rows:
        assert 0.0 <= row["cpu_ms_per_s_mean"] <= row["cpu_ms_per_s_max"] < 1000.0
    out = capsys.readouterr().out
    assert "peers" in out and "clients of one router" in out
    import json
    assert json.loads((tmp_path / "idle.json").read_text())["results"] == rows[:1]


def test_solve_time_figures_leave_out_the_steps_with_no_solve_on_record():
    """A step without telemetry (or whose setpoint did not fly) has status -1 and solve time 0 in
    the record: counted, an overloaded run's median came out 0.0 ms."""
    from orchestrator.inprocess import timing_stats

    solve = np.array([[0.002, 0.0], [0.004, 0.0], [0.0, 0.0], [9.9, 9.9]])  # (the last row: no step after it)
    status = np.array([[0, -1], [1, -1], [-1, -1], [0, 0]])
    assert timing_stats(solve, status) == pytest.approx({"median": 0.003, "p90": 0.0038, "p99": 0.00398,
                                                         "max": 0.004})
    assert timing_stats(solve)["median"] == 0.0  # (every step, as it was)
    assert timing_stats(solve[:, 1:], status[:, 1:]) == {}


def test_bench_step_replays_one_drones_recorded_steps_after_each_idle_gap(capsys, tmp_path):
    """`swarm bench step`: cf1's observations of a short lockstep flight, each replayed through a
    fresh controller after each gap; a row per gap, the back-to-back one the ratios' base."""
    from orchestrator.experiments.step import bench_step, record_observations

    scenario = load_scenario("swarm-50").with_agents(3).with_overrides(mission={"duration": 0.4})
    seen = record_observations(scenario, 3)
    assert len(seen) == 4 and all(o.t == pytest.approx(0.1 * k) for k, o in enumerate(seen))
    rows = bench_step("swarm-50", 3, agents=3, max_steps=4, gaps_ms=(0.0, 2.0), json_path=str(tmp_path / "step.json"))
    assert [(r["gap_ms"], r["steps"]) for r in rows] == [(0.0, 4), (2.0, 4)]
    assert all(0 < r["median_ms"] <= r["p90_ms"] for r in rows) and rows[0]["vs_back_to_back"] == 1.0
    assert rows[1]["vs_back_to_back"] == pytest.approx(rows[1]["median_ms"] / rows[0]["median_ms"])
    written = json.loads((tmp_path / "step.json").read_text())
    assert written["rows"] == rows and written["agents"] == 3 and written["solver"] == "rti"
    assert "idle gap ms" in capsys.readouterr().out
    without_base = bench_step("swarm-50", 3, agents=3, max_steps=2, gaps_ms=(5.0,), json_path=str(tmp_path / "b.json"))
    assert without_base[0]["vs_back_to_back"] is None  # (no back-to-back row: no ratio, JSON null)
    assert json.loads((tmp_path / "b.json").read_text())["rows"][0]["vs_back_to_back"] is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.json", "step.json"]  # (no temporary file left)


def test_bench_step_takes_its_options_and_refuses_the_bus_ones(tmp_path):
    from orchestrator.cli import build_parser

    parser = build_parser()
    args = parser.parse_args(["bench", "step", "--agents", "8", "--max-steps", "50", "--solver", "fatrop"])
    assert (args.what, args.agents, args.max_steps, args.solver) == ("step", [8], 50, "fatrop")
    for refused in (["--router"], ["--secure"], ["--compile", "on"], ["--case", "local P=20"], ["--runs", "x"],
                    ["--duration", "3"], ["--agents", "3", "5"], ["--agents", "5", "10", "20"],
                    ["--json", "/nonexistent-folder/step.json"], ["--json", str(tmp_path)], ["--json", ""]):
        assert args.func(parser.parse_args(["bench", "step", *refused])) == 2, refused  # (before any flight)
    loop = parser.parse_args(["bench", "loop"])  # (loop's and idle's defaults, resolved where they are used)
    assert loop.agents is None and loop.duration is None
    for what in ("step", "solver", "idle"):  # (slots are a real-time flight's)
        assert args.func(parser.parse_args(["bench", what, "--phases", "5"])) == 2, what


def test_bench_loop_refuses_slots_its_scenario_cannot_fly_and_a_flight_under_a_period(capsys):
    """Before the first flight's progress line, naming the flag."""
    from orchestrator.cli import main

    for argv, said in ((["--scenario", "forest-c", "--phases", "5"], "--phases 5: mission.phases = 5 needs swarm.comm_radius"),
                       (["--scenario", "forest-c", "--phases", "5"], "(or --phases 1)"),  # (the flag, not the field)
                       (["--duration", "0.01"], "--duration 0.01: at least one control period (0.1 s)")):
        assert main(["bench", "loop", "--agents", "5", *argv]) == 2, argv
        err = capsys.readouterr().err
        assert said in err and "[bench loop]" not in err, err


def test_slots_are_refused_where_every_drone_steps_at_once(tmp_path):
    """The centralized solve in real time (also swarm compare's) and the mocap bridge (swarm fly) step
    every drone at once, and the slots step the plain plant only: refused before anything starts."""
    from orchestrator.distributed import run_distributed
    from orchestrator.experiments.compare import compare
    from orchestrator.fly import run_fly

    slotted = load_scenario("swarm-50").with_agents(5).with_overrides(mission={"phases": 5})
    with pytest.raises(ValueError, match="centralized solve steps every drone at once"):
        run_distributed(slotted, "centralized", lockstep=False, runs_root=tmp_path, progress=False)
    with pytest.raises(ValueError, match="the mocap bridge relays every drone's Nearby message at once"):
        run_fly(tmp_path / "crazyflies.yaml", slotted, runs_root=tmp_path)
    with pytest.raises(ValueError, match="centralized solve that swarm compare also flies"):
        compare(slotted, 1, lockstep=False, runs_root=tmp_path)  # (before its decentralized flight)
    from orchestrator.cli import build_parser

    central = build_parser().parse_args(["central", "--realtime", "--scenario", "swarm-50"])  # (started by hand)
    with pytest.raises(ValueError, match="the centralized solve steps every drone at once"):
        central.func(central)
    lagging = slotted.with_overrides(realism={"acc_lag_tau": 0.05})  # slots step the plain plant only
    with pytest.raises(ValueError, match="slot by slot only as the double integrator"):
        run_distributed(lagging, lockstep=False, runs_root=tmp_path, progress=False)
    assert not any(tmp_path.iterdir())  # (nothing started, nothing written)


def test_bench_step_stopped_halfway_leaves_the_rows_it_has(tmp_path, monkeypatch):
    """The JSON is written after each gap, whole: a bench stopped in its second gap leaves the first."""
    from orchestrator.experiments import step

    real = step.replay
    calls = []

    def replay_then_stop(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(step, "replay", replay_then_stop)
    with pytest.raises(KeyboardInterrupt):
        step.bench_step("swarm-50", 3, agents=2, max_steps=2, gaps_ms=(0.0, 1.0), json_path=str(tmp_path / "s.json"))
    written = json.loads((tmp_path / "s.json").read_text())
    assert [r["gap_ms"] for r in written["rows"]] == [0.0] and written["max_steps"] == 2
