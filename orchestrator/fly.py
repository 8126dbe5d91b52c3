"""``swarm fly``: a flight with Crazyflies (real ones, or the emulator's) from take-off to landing.

Processes, each a separate program on the bus::

    [emulator]  ->  mocap bridge  ->  agents (real time, one per drone)  ->  radio bridge  ->  cflib
    (--emulate)     (states)          (setpoints, plans)                     (extpos, setpoints)

Sequence: everything up (liveliness), every drone seen by the mocap, take off (high-level
commander), hand over to the agents, and as each drone crosses the arrival plane it is told to
stop: its agent exits and the radio bridge lands it. The run ends when every drone is on the
ground (or stopped, or lost); the run record is written as for simulated runs, from the
mocap states, plus the radio bridge's phase events and link statistics.
"""

from __future__ import annotations

import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agent.nmpc.local import compile_notice
from orchestrator.distributed import (
    Fault, FaultPlan, check_faults, controllers_on_bus, keep_partial_record, open_bus_run,
)
from orchestrator.recorder import Checkpoint, Recorder
from orchestrator.view.rerun_view import end_view
from radio_bridge.phases import LANDING_GRACE, PHASES
from swarm_common.fleet import load_crazyflies
from swarm_common.wire import drone_ids
from swarm_common.bus import CONTROL, BadMessages, BusConfig, subscribe
from swarm_common.metrics import Summary
from swarm_common.runrecord import new_run_dir, write_run
from swarm_common.scenario import Scenario
from swarm_common.security import agent_identity
from swarm_common.wire import Command, LinkStats, Sequencer, encode
from swarm_common.world import make_world

GROUNDED = ("landed", "stopped", "lost", "ready")
STATUS_EVERY = 5.0  # s: the phases line is printed again this often while nothing changes


@dataclass
class FlyOutcome:
    run_dir: Path
    summary: Summary
    phases: dict[str, str]
    events: list[dict] = field(default_factory=list)
    wall_time: float = 0.0
    view: Any = None  # a web viewer still serving (the command calls finish_view after its output)


class RadioPhases:
    """The latest radio-bridge phase of every drone, read incrementally from the recorded events."""

    def __init__(self, events: list[dict]) -> None:
        self.events, self.seen, self.phases = events, 0, {}

    def __call__(self) -> dict[str, str]:
        for e in self.events[self.seen:]:
            phase = e["what"].split(":", 1)[0]
            if e["source"] == "radio" and e["drone"] and phase in PHASES:
                self.phases[e["drone"]] = phase
        self.seen = len(self.events)
        return self.phases


def landing_pads(drones: list[str], recorder: Recorder, scenario: Scenario, flight) -> dict[str, list[float]]:
    """A row of pads ``pad_offset`` past the arrival plane, ``pad_spacing`` apart, across the
    flight direction and centred on the swarm; drones are matched to pads in their lateral order,
    so that their paths to the pads do not cross. No pads (land in place) if the spacing is 0."""
    if flight.pad_spacing <= 0:
        return {}
    u = np.asarray(scenario.mission.direction, float)
    side = np.array([-u[1], u[0], 0.0]) / max(np.linalg.norm(u[:2]), 1e-9)
    pos = {d: recorder.latest_state(d).pos for d in drones}
    lateral = {d: float(p @ side) for d, p in pos.items()}
    order = sorted(drones, key=lateral.get)
    centre = float(np.mean(list(lateral.values())))
    forward = scenario.arrival + flight.pad_offset
    pads = {}
    for j, d in enumerate(order):
        offset = centre + (j - (len(order) - 1) / 2) * flight.pad_spacing
        xy = forward * u[:2] + offset * side[:2]
        pads[d] = [float(xy[0]), float(xy[1])]
    return pads


def run_fly(
    crazyflies: str | Path,
    scenario: Scenario,
    seed: int | None = None,
    emulate: bool = False,
    mocap_source: str = "optitrack",
    mocap_host: str = "localhost",
    runs_root: Path | str = "runs",
    faults: list[Fault] | None = None,
    hide_mocap: list[str] | None = None,
    emergency_at: float | None = None,
    bus: BusConfig | None = None,
    progress: bool = True,
    start_timeout: float = 120.0,
    swarm_id: str | None = None,
    view: str = "none",
    web_port: int | None = None,
    physics: str = "point-mass",
) -> FlyOutcome:
    """Fly the drones of ``crazyflies`` through ``scenario``; ``emulate`` starts the emulator too.

    ``physics`` (with ``emulate``): what flies under the emulated firmware (point-mass, crazyflow).
    Test hooks: ``faults`` (kill/freeze an agent at t s after hand-over), ``hide_mocap``
    (``cf2@3.0``: the emulator stops showing that body 3 s after its take-off), ``emergency_at``.
    """
    if scenario.mission.phases > 1:
        raise ValueError(f"{scenario.name}: mission.phases = {scenario.mission.phases}, but the mocap bridge relays "
                         "every drone's Nearby message at once (slots are the simulator's): phases = 1 to fly it")
    config = load_crazyflies(crazyflies)  # refused before anything starts
    crazyflies = Path(crazyflies).resolve()  # the file checked is the file every child reads
    drones = drone_ids(len(config.drone))
    if config.ids != drones:
        raise ValueError(f"{crazyflies}: drone ids must be {', '.join(drones)} in order (got {', '.join(config.ids)})")
    if hide_mocap and not emulate:
        raise ValueError("hiding a mocap body is an emulator fault: add --emulate")
    if physics != "point-mass" and not emulate:
        raise ValueError(f"--physics {physics} is the emulator's plant: add --emulate")
    n = len(drones)
    positions = scenario.start.positions
    if scenario.start.kind == "explicit" and len(positions) < n:
        raise ValueError(f"{scenario.name}: {len(positions)} start positions for {n} drones")
    scenario = scenario.with_overrides(swarm={"n_agents": n}, start={"positions": [list(p) for p in positions[:n]]})
    world = make_world(scenario, seed)
    check_faults(list(faults or []), drones, set(drones), scenario)
    spawned = ["mocap", "radio", *(["emulator"] if emulate else []), *(agent_identity(d) for d in drones)]
    run = open_bus_run(new_run_dir(runs_root, scenario.name, "nmpc", "fly" + ("-emulated" if emulate else ""),
                                   world.seed), world, drones, bus, swarm_id, view, web_port, wall_clock_events=True,
                       spawned=spawned, roles=["operator", "mocap", "radio", *(["emulator"] if emulate else [])],
                       ends_with_run=False)  # (if this process dies, the radio bridge lands every drone)
    run_dir, logs, swarm_id, keys = run.run_dir, run.logs, run.swarm_id, run.keys
    session, recorder, children = run.session, run.recorder, run.children
    shutil.copyfile(crazyflies, run_dir / "crazyflies.toml")
    links: dict[str, LinkStats] = {}
    link_sub = subscribe(session, keys.link(), LinkStats, lambda msg, key: links.__setitem__(msg.drone, msg),
                         BadMessages("fly"), set(drones))
    phases = RadioPhases(recorder.events)
    common = ["--swarm-id", swarm_id]
    world_file = str(run_dir / "scenario.toml")
    wanted = {"mocap/bridge", "radio/bridge"} | {f"controller/{d}" for d in drones}
    seq = Sequencer()
    started = time.perf_counter()
    flight = config.flight

    def command(target: str, what: str, pos: list[float] | None = None, **fields: str) -> None:
        session.put(keys.cmd(target), encode(seq.stamp(Command(target=target, command=what, pos=pos or [],
                                                               **fields))), **CONTROL)

    def say(text: str) -> None:
        if progress:
            print(text, file=sys.stderr, flush=True)

    def wait_until(ok, timeout: float, what: str) -> None:
        """Until ``ok()`` holds (re-checked on every state and event); a child that dies fails it."""
        end = time.perf_counter() + timeout
        while not recorder.wait_for(ok, 0.5):
            children.check()
            run.check_router()
            if time.perf_counter() > end:
                raise TimeoutError(f"{what} not reached after {timeout:.0f} s: phases {phases()}; logs in {logs}")

    def phases_are(allowed: tuple[str, ...]):
        return lambda: all(phases().get(d) in allowed for d in drones)

    arrival, u_ref = scenario.arrival, np.asarray(scenario.mission.direction)
    token = session.liveliness().declare_token(keys.alive("orchestrator", "fly"))
    about = {"controller": "nmpc", "mode": "decentralized", "runtime": "fly", "emulated": emulate,
             **({"physics": physics} if emulate else {}),
             "seed": world.seed, "scenario": scenario.name, "swarm_id": swarm_id, "transport": run.transport()}
    checkpoint = Checkpoint(recorder, run_dir, scenario.mission.dt,
                            lambda: {**about, "events": list(recorder.events), "phases": dict(phases())},
                            hold_missing=True).start()
    flight_wall, cpu = 0.0, {}
    failure: BaseException | None = None
    try:
        try:
            if emulate:
                children.spawn("emulator", ["emulator", "--crazyflies", str(crazyflies), "--scenario", world_file,
                                            "--record", str(run_dir / "emulator.jsonl"), "--end-with-flight", *common,
                                            *run.child_bus("emulator"), "--physics", physics,
                                            *[a for h in hide_mocap or [] for a in ("--hide-mocap", h)]])
                wanted |= {f"emulator/{d}" for d in drones}
                # cflib gets "connection refused" from a port not yet bound: the radio starts after.
                children.wait_alive({f"emulator/{d}" for d in drones}, start_timeout)
            radius = scenario.swarm.comm_radius  # with a range, the agents hear what the mocap bridge relays
            relayed = [] if radius is None else ["--comm-radius", repr(radius), "--neighbours",
                                                 str(scenario.swarm.neighbours)]
            # The mocap bridge holds a body's last estimate until its own timeout; half the radio
            # bridge's keeps a lost body from landing later than 1.5 x mocap_timeout.
            children.spawn("mocap", ["mocap", "--source", "bus" if emulate else mocap_source, "--host", mocap_host,
                                     "--crazyflies", str(crazyflies), "--rate", "50",
                                     "--timeout", f"{flight.mocap_timeout / 2:g}",
                                     "--dt", str(scenario.mission.dt), "--end-with-flight", *relayed, *common,
                                     *run.child_bus("mocap")])
            doubled = sorted(controllers_on_bus(session, keys) & set(drones))
            if doubled:  # another agent for one of these drones (left over, another terminal): never two
                raise ValueError(f"an agent for {', '.join(doubled)} is already on swarm {swarm_id!r}: stop it first")
            for d in drones:
                children.spawn(d, ["agent", "--drone", d, "--realtime", "--scenario", world_file, *common,
                                   *run.child_bus(agent_identity(d))])
            children.spawn("radio", ["radio", "--crazyflies", str(crazyflies), "--scenario", world_file, *common,
                                     *run.child_bus("radio")])
            say(f"emergency stop from any terminal: swarm radio stop --swarm-id {swarm_id} {' '.join(run.bus.args())}")
            notice = compile_notice(scenario)
            if notice:
                say(notice)
            children.wait_alive(wanted, start_timeout)
            lost = [d for d, p in phases().items() if p == "lost"]
            if lost:
                raise RuntimeError(f"not connected: {', '.join(lost)}; see {logs}/radio.log")
            wait_until(phases_are(("ready",)), 10.0, "every drone connected")
            wait_until(lambda: all(d in recorder.latest for d in drones), 10.0, "every drone seen by the mocap")
            say(f"{len(children.procs)} processes up in {time.perf_counter() - started:.1f} s; taking off")
            command("all", "takeoff")
            wait_until(phases_are(("airborne", "landing", "landed", "stopped", "lost")),
                       flight.estimator_settle + flight.takeoff_duration + 10.0, "take-off")
            say("airborne; handing over to the agents")
            with recorder.lock:  # the record's flight starts here (``Recorder.first_tick``)
                recorder.first_tick = max(st.tick for st in recorder.latest.values())
            command("all", "start", world=world.fingerprint(), clock="realtime")
            children.start_cpu_clock()
            t0 = time.perf_counter()
            fault_plan = FaultPlan(list(faults or []), scenario.mission.dt, lockstep=False)
            told_to_land: set[str] = set()
            pads: dict[str, list[float]] = {}
            cap = scenario.mission.duration
            shown, shown_at = None, -np.inf
            while not all(phases().get(d) in GROUNDED for d in drones):
                t = time.perf_counter() - t0
                now = "  ".join(f"{d} {phases().get(d, '?')}" for d in drones)
                if now != shown or t - shown_at >= STATUS_EVERY:  # each drone's radio-bridge phase, as it changes
                    say(f"t={t:5.1f} s  {now}")
                    shown, shown_at = now, t
                for step in fault_plan.due(t):
                    recorder.add_event(children.inject(step, t))
                if emergency_at is not None and t >= emergency_at:
                    command("all", "emergency")
                    emergency_at = None
                for d in drones:
                    state = recorder.latest_state(d)
                    if d not in told_to_land and state is not None and state.pos @ u_ref >= arrival:
                        pads = pads or landing_pads(drones, recorder, scenario, flight)
                        command(d, "land", pads.get(d))  # past the plane: to its pad, then down
                        command(d, "stop")  # and its agent exits (neighbours now avoid it as an obstacle)
                        told_to_land.add(d)
                if t > cap:
                    say(f"time cap {cap:.0f} s reached: landing every drone")
                    command("all", "land")
                    cap = np.inf
                if children.procs["radio"].poll() is not None:
                    raise RuntimeError(f"radio bridge exited (code {children.procs['radio'].returncode}); "
                                       f"see {logs}/radio.log")
                run.check_router()
                children.sample_cpu()
                recorder.wait_change(0.1)  # react to the next state or event
            flight_wall, cpu = children.cpu_fractions()
            say(f"all on the ground after {flight_wall:.1f} s: "
                + ", ".join(f"{d} {p}" for d, p in sorted(phases().items())))
        finally:  # the drones land (to their pads or in place) before anything else stops
            command("all", "land")
            command("all", "stop")
            if "radio" in children.procs:
                longest_pad_trip = 2.0 * scenario.region.length / flight.pad_speed
                children.wait_exit("radio", longest_pad_trip + flight.land_duration + LANDING_GRACE + 5.0)
            children.stop(terminate=("mocap", "emulator"))  # the drones are down: their sources may go
            link_sub.undeclare()
            token.undeclare()
    except BaseException as exc:  # Ctrl-C, SIGTERM, SIGHUP, a failed start: the drones are down; keep the record
        failure = exc
    finally:
        checkpoint.stop()
        run.close()
    wall = time.perf_counter() - started
    trajectory = recorder.trajectory(scenario.mission.dt, hold_missing=True)
    info = {
        **about, "wall_time_s": wall,
        "flight_wall_time_s": flight_wall, "cpu_fraction": cpu, "phases": dict(phases()),
        "links": {d: s.body() for d, s in links.items()}, "events": recorder.events,
        "intake": recorder.intake(), "bad_messages": dict(recorder.bad.counts),
        "bad_reasons": recorder.bad.reasons(), "faults": [f.__dict__ for f in faults or []],
        "exit_codes": run.exit_codes(),
    }
    if failure is not None:
        keep_partial_record(run_dir, trajectory, {**info, "status": f"ended early: {type(failure).__name__}"})
        if run.sink is not None:
            run.sink.close()
        raise failure
    summary = write_run(run_dir, run.resolved, world.obstacles, trajectory, info)
    return FlyOutcome(run_dir, summary, info["phases"], recorder.events, wall, view=end_view(run.sink))
