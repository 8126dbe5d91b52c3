"""Every CLI value that cannot work is refused with the rule, before anything starts (in-process:
``main`` returns 2 or argparse exits 2; a run that started would take seconds and write a folder)."""

import numpy as np
import pytest

from orchestrator.cli import main


@pytest.mark.parametrize("argv, expected", [
    (["run", "--agents", "0"], "argument --agents: 0: must be at least 1"),
    (["sim", "--agents", "-3"], "argument --agents: -3: must be at least 1"),
    (["run", "--web-port", "99999"], "argument --web-port: 99999: a port is 1 to 65535"),
    (["sim-bridge", "--hub-port", "0"], "argument --hub-port: 0: must be at least 1"),
    (["compare", "--seeds", "0"], "argument --seeds: 0: must be at least 1"),
    (["sweep", "--seeds", "0"], "argument --seeds: 0: must be at least 1"),
    (["experiment", "density", "--workers", "0"], "argument --workers: 0: must be at least 1"),
    (["tune-pf", "--population", "1"], "argument --population: 1: must be at least 2"),
    (["bench", "loop", "--duration", "nan"], "argument --duration: nan: must be a number of seconds > 0"),
    (["run", "--seed", "-1"], "argument --seed: -1: must be at least 0"),
])
def test_argument_values_are_refused_by_the_parser(capsys, argv, expected):
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert expected in capsys.readouterr().err


@pytest.mark.parametrize("fault, expected", [
    ("kill:cf2@-1", "the time must be a number of seconds >= 0"),
    ("kill:cf9@3", "no drone 'cf9' in this swarm (cf1, cf2, cf3, cf4, cf5)"),
    ("kill:cf2@3+1", "only a freeze has a duration (+SECONDS); a kill is for good"),
    ("freeze:cf2@3+nan", "the freeze's duration must be a number of seconds > 0"),
    ("freeze:cf2@3+-1", "the freeze's duration must be a number of seconds > 0"),
    ("kill:cf2@61", "after the mission's cap of 60 s"),
    ("stop:cf2@3", "action must be kill or freeze"),
    ("kill-cf2-3", "expected ACTION:DRONE@SECONDS[+SECONDS]"),
])
def test_faults_that_cannot_be_injected_are_refused_before_anything_starts(capsys, tmp_path, fault, expected):
    assert main(["run", "--fault", fault, "--runs", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert expected in err and "Fault(" not in err
    assert not any(tmp_path.iterdir())  # no run folder: nothing started


def test_a_fault_after_a_kill_of_the_same_drone_is_refused(capsys, tmp_path):
    assert main(["run", "--fault", "kill:cf2@2", "--fault", "freeze:cf2@3", "--runs", str(tmp_path)]) == 2
    assert "fault 'freeze:cf2@3': cf2 is killed at 2 s already" in capsys.readouterr().err


def test_too_many_drones_for_the_start_box_names_the_flag_and_scenario_without_numpy_reprs(capsys, tmp_path):
    assert main(["sim", "--agents", "200", "--runs", str(tmp_path)]) == 2
    captured = capsys.readouterr()
    assert "--agents 200 with forest-b: scenario 'forest-b': cannot place 200 drones" in captured.err
    assert "np.float64" not in captured.err and "flying" not in captured.err  # refused before it says it flies
    assert main(["sim", "--scenario", "arena", "--agents", "6", "--runs", str(tmp_path)]) == 2
    assert "--agents 6 with arena: start.positions: 5 positions for swarm.n_agents = 6" in capsys.readouterr().err


def test_solver_flag_overrides_the_scenario_and_a_held_input_horizon_is_refused_with_it(capsys, tmp_path):
    held = tmp_path / "held.toml"
    held.write_text('[nmpc]\ncontrol_horizon = 5\nsolver = "fatrop"\n')
    assert main(["sim", "--overlay", str(held), "--solver", "rti", "--runs", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert '--solver rti with forest-b: nmpc.control_horizon = 5 needs solver = "fatrop" or "ipopt"' in err
    assert "flying" not in err  # refused before anything starts
    with pytest.raises(SystemExit):
        main(["run", "--solver", "acados"])
    assert "argument --solver: invalid choice: 'acados'" in capsys.readouterr().err


@pytest.mark.slow  # a short closed-loop flight
def test_a_sim_run_names_its_solver_in_the_title_the_record_and_the_solve_times(capsys, tmp_path):
    import json

    short = tmp_path / "short.toml"
    short.write_text("[mission]\nduration = 1.0\n")
    assert main(["sim", "--overlay", str(short), "--solver", "fatrop", "--quiet", "--view", "none",
                 "--runs", str(tmp_path / "runs")]) == 0
    out = capsys.readouterr().out
    assert "forest-b / nmpc (fatrop) / decentralized" in out
    assert "solve time       median" in out and "per control step (fatrop)" in out
    (run,) = (tmp_path / "runs").iterdir()
    assert json.loads((run / "run.json").read_text())["solver"] == "fatrop"


def test_a_corrupt_trajectory_is_named_with_its_file(capsys, tmp_path):
    from swarm_common.runrecord import Trajectory, write_run
    from swarm_common.scenario import load_scenario
    from swarm_common.world import make_world

    world = make_world(load_scenario("forest-a"))
    steps = np.zeros((3, 5, 3))
    traj = Trajectory(t=np.arange(3) * 0.1, pos=steps + world.start, vel=steps, acc_cmd=steps, extra={})
    run = tmp_path / "run"
    write_run(run, world.resolved_scenario(), world.obstacles, traj, {})
    assert main(["metrics", str(run)]) == 0
    capsys.readouterr()
    (run / "trajectory.npz").write_bytes((run / "trajectory.npz").read_bytes()[:100])  # cut short
    assert main(["metrics", str(run)]) == 2
    err = capsys.readouterr().err
    assert f"{run / 'trajectory.npz'}: not a readable trajectory file" in err and "pickle" not in err


def test_swarm_agent_names_one_drone_or_several():
    from agent.cli import drones_named, without_drone_args

    fleet = ["cf1", "cf2", "cf3", "cf4"]
    assert drones_named(["cf2"], fleet) == ["cf2"]
    assert drones_named(["cf2,cf4", "cf1"], fleet) == ["cf2", "cf4", "cf1"]
    with pytest.raises(ValueError, match="--drone cf9: this swarm's drones are cf1, cf2, cf3, cf4"):
        drones_named(["cf2,cf9"], fleet)
    with pytest.raises(ValueError, match="cf2 named twice"):
        drones_named(["cf2", "cf2,cf3"], fleet)
    with pytest.raises(ValueError, match=r"\(none\)"):
        drones_named([","], fleet)
    argv = ["--drone", "cf2,cf4", "--scenario", "w.toml", "--drone=cf1", "--realtime"]
    assert without_drone_args(argv) == ["--scenario", "w.toml", "--realtime"]


def test_zenoh_endpoints_are_checked_when_given():
    import argparse

    from swarm_common.cli import zenoh_endpoint

    for good in ("tcp/10.0.0.1:7447", "tls/[::1]:7448", "tcp/[fe80::1%eth0]:7447", "tcp/lab-pc:7447#iface=eth0",
                 "unixsock-stream/tmp/zenoh.sock"):
        assert zenoh_endpoint(good) == good
    for bad in ("10.0.0.1:7447", "tcp/10.0.0.1", "tcp/host:0", "tcp/host:70000", "tcp/:7447"):
        with pytest.raises(argparse.ArgumentTypeError, match="<protocol>/<host>:<port>"):
            zenoh_endpoint(bad)


def test_a_world_and_its_written_out_scenario_have_one_fingerprint():
    from swarm_common.scenario import load_scenario, scenario_from_toml
    from swarm_common.world import make_world

    for name, seed in (("forest-b", 3), ("forest-c", 7), ("arena", None)):
        world = make_world(load_scenario(name), seed)
        again = make_world(scenario_from_toml(world.resolved_scenario().to_toml()), seed)
        assert again.fingerprint() == world.fingerprint()
        assert make_world(scenario_from_toml(world.resolved_scenario().to_toml())).fingerprint() == world.fingerprint()
    a, b = make_world(load_scenario("forest-b"), 3), make_world(load_scenario("forest-b"), 4)
    assert a.fingerprint() != b.fingerprint()  # another seed: other cylinders
    assert a.fingerprint() != make_world(load_scenario("forest-b").with_overrides(mission={"v_ref": 0.6}), 3).fingerprint()
    plant = make_world(load_scenario("forest-b").with_overrides(realism={"plant": "crazyflow"}), 3)
    assert plant.fingerprint() == a.fingerprint()  # the simulator's plant is not the agents' business


def test_an_agent_refuses_a_start_for_another_world_or_clock():
    from agent.process import AgentProcess
    from swarm_common.wire import Command

    agent = AgentProcess.__new__(AgentProcess)  # only the start rule, no session
    agent.world_id, agent.lockstep = "abc123abc123", True
    assert agent._refuses(Command(command="start", world="abc123abc123", clock="lockstep")) is None
    assert agent._refuses(Command(command="start")) is None  # a start that names neither (swarm radio, old runs)
    assert "the run flies world ffffffffffff" in agent._refuses(Command(command="start", world="ffffffffffff"))
    assert "the run's clock is realtime, this agent's lockstep" in agent._refuses(Command(command="start",
                                                                                        clock="realtime"))


def test_the_lockstep_verdict_names_missed_deadlines_and_gaps():
    from orchestrator.cli import lockstep_verdict

    assert lockstep_verdict({"events": [], "missing_ticks": []}).startswith("reproducible")
    missed = {"t": 2.3, "source": "sim", "what": "deadline-missed", "drone": "cf2"}
    verdict = lockstep_verdict({"events": [missed, {**missed, "t": 2.4}], "missing_ticks": [7]})
    assert "2 deadline(s) missed, the first at t = 2.3 s" in verdict and "1 tick(s) missing" in verdict


def _options(parser, path=("swarm",)):
    """(command path, option names, help as --help prints it) of every option of every subcommand."""
    import argparse

    formatter = parser._get_formatter()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _options(sub, (*path, name))
        elif not isinstance(action, argparse._HelpAction):
            yield " ".join(path), "/".join(action.option_strings) or action.dest, formatter._expand_help(action) \
                if action.help is not None else None, action.default


@pytest.mark.parametrize("parser", ["swarm", "swarm radio <command>"])
def test_every_option_has_help_that_names_its_default(parser):
    from orchestrator.cli import build_parser, radio_command_parser

    missing = []
    for command, option, text, default in _options(build_parser() if parser == "swarm" else radio_command_parser()):
        if not text:
            missing.append(f"{command} {option}: no help")
        elif default not in (None, False, True, [], "") and "default" not in text:
            missing.append(f"{command} {option}: default {default!r} not shown")
    assert not missing, "\n".join(missing)


def test_swarm_help_lists_every_command_under_exactly_one_role(capsys):
    import argparse

    from orchestrator.cli import COMMAND_ROLES, build_parser

    parser = build_parser()
    (commands,) = [a.choices for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    listed = [name for names in COMMAND_ROLES.values() for name in names]
    assert sorted(listed) == sorted(commands)  # each once, none left out, none that does not exist
    with pytest.raises(SystemExit):
        parser.parse_args(["--help"])
    text = capsys.readouterr().out
    assert text.startswith("usage: swarm [-h] COMMAND ...") and "the emergency stop" in text


def test_help_shows_the_default_of_an_option_whose_text_does_not(capsys):
    with pytest.raises(SystemExit):
        main(["fly", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "mocap server address (default: localhost)" in text
    assert "drones, URIs and flight settings (default: config/crazyflies.toml)" in text


def test_the_progress_line_is_drawn_at_the_last_step_and_says_how_the_flight_ended():
    import io

    from simulator.flight import print_progress
    from swarm_common.cli import ProgressLine

    out = io.StringIO()
    show = print_progress(ProgressLine(out, tty=True))
    show(0, 600, -1.0)
    show(5, 600, 0.0)  # within half a second of the last line: not drawn
    show(218, 600, 10.0, True)
    assert out.getvalue().endswith("\n")  # the line is left at the end
    lines = out.getvalue().split("\r")[1:]
    assert [line.split("(")[0].strip() for line in lines] == ["step     0", "step   218"]
    assert "(every drone has crossed)  rear drone at x =  10.00 m" in lines[-1]
    show(600, 600, 3.0, True)
    assert "step   600 (the step cap)" in out.getvalue().split("\r")[-1]


def test_in_a_log_the_progress_is_plain_lines_now_and_then_and_the_last_one():
    """Redirected to a file (not a terminal), no carriage returns: the first line, then at most
    one per ``log_every`` s, and the final one whatever the time."""
    import io

    from swarm_common.cli import ProgressLine

    out = io.StringIO()
    assert not ProgressLine(out).tty  # a StringIO is no terminal
    line = ProgressLine(out, log_every=3600.0)
    line.show("  step 1")
    line.show("  step 2")  # within the hour: not written
    line.show("  step 3 (done)", final=True)
    line.end()
    assert out.getvalue() == "step 1\nstep 3 (done)\n"
    every = ProgressLine(io.StringIO(), log_every=0.0)
    every.show("a")
    every.show("b")
    assert every.stream.getvalue() == "a\nb\n"


def test_a_real_time_runs_loop_is_said_in_words():
    from orchestrator.cli import loop_line

    loop = {"steps": 669, "missed": 2, "median_ms": 11.84, "p99_ms": 22.4, "max_ms": 34.6}
    line = loop_line(loop)
    assert line == ("2 of 669 control steps missed their period; state to setpoint at the recorder median 11.8 ms, "
                    "p99 22.4 ms, max 34.6 ms")
    split = {"to_setpoint_ms": {"median": 8.04, "p99": 20.0}, "to_recorder_ms": {"median": 3.7, "p99": 9.0}}
    assert loop_line({**loop, "split": split}) == line + " (medians: 8.0 ms to the setpoint's put, 3.7 ms on to the recorder)"
    assert loop_line({"steps": 10, "missed": 10}) == "10 of 10 control steps missed their period"


def test_router_with_routers_of_ones_own_is_refused(capsys, tmp_path):
    assert main(["run", "--router", "--connect", "tcp/127.0.0.1:7447", "--runs", str(tmp_path)]) == 2
    assert "--router starts the run's own router: not with --connect or --zenoh-config" in capsys.readouterr().err


def test_a_large_swarm_runs_through_a_router_unless_told_or_the_bus_is_the_users():
    from orchestrator.cli import ROUTED_FROM, build_parser, routed_run

    def routed(*flags: str, n: int = ROUTED_FROM) -> bool:
        return routed_run(build_parser().parse_args(["run", *flags]), n)

    assert not routed(n=ROUTED_FROM - 1) and routed() and routed(n=50)
    assert routed("--router", n=5)
    assert not routed("--peers") and not routed("--secure") and not routed("--connect", "tcp/10.0.0.1:7447")
    assert not routed("--external", "cf3") and not routed("--zenoh-config", "z.json5")


def test_peers_with_secure_mode_and_an_idle_bench_in_secure_mode_are_refused(capsys, tmp_path):
    assert main(["run", "--peers", "--secure", "--runs", str(tmp_path)]) == 2
    assert "--peers and --secure do not combine" in capsys.readouterr().err
    assert main(["bench", "idle", "--secure"]) == 2
    assert "--secure is for `bench loop`" in capsys.readouterr().err
    assert main(["bench", "loop", "--peers", "--secure"]) == 2
    assert "--peers and --secure do not combine" in capsys.readouterr().err
    for flag in ("--router", "--peers"):  # (the solver bench has no bus)
        assert main(["bench", "solver", flag]) == 2
        assert "--router and --peers are for `bench loop` and `bench idle`" in capsys.readouterr().err


def test_a_large_real_time_run_without_a_display_records_after_the_flight(monkeypatch):
    from orchestrator import cli
    from orchestrator.view import rerun_view

    def after(*flags: str, n: int = cli.ROUTED_FROM, display: bool = False) -> bool:
        monkeypatch.setattr(rerun_view, "has_display", lambda: display)
        return cli.recorded_after(cli.build_parser().parse_args(["run", *flags]), n)

    assert after("--realtime") and after("--realtime", n=50)
    assert not after("--realtime", n=cli.ROUTED_FROM - 1) and not after() and not after("--lockstep")
    assert not after("--realtime", "--view", "file") and not after("--realtime", display=True)
