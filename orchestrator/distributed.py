"""``swarm run``: spawn the simulator bridge and the agents (or the central solver) as processes,
record the bus, stop everything cleanly, write the run record and print the metrics.

The orchestrator's own session is the loopback hub every child connects to. Children are
separate programs (``python -m orchestrator.cli ...``), each opening its own Zenoh session.
Faults can be injected for tests and demos: ``kill:cf2@3.0`` (SIGKILL at t = 3 s),
``freeze:cf2@3.0`` (SIGSTOP: the process lives on but stops answering) and ``freeze:cf2@3+1.5``
(SIGCONT 1.5 s later). In lockstep a fault lands at an exact tick: the simulator holds there
(``--hold-at``) until the orchestrator has injected it, so a faulted run reproduces.
"""

from __future__ import annotations

import math
import os
import re
import signal
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from agent.factory import absolute_kind, check_kind, controller_label, is_plugin, load_plugin
from agent.nmpc.local import compile_notice
from orchestrator.inprocess import timing_stats
from orchestrator.recorder import Checkpoint, Recorder
from orchestrator.view.rerun_view import end_view, open_world_view
from swarm_common.wire import drone_ids
from swarm_common.bus import (
    CONTROL, BusConfig, Impairment, PhysicalBounds, free_port, open_session, prompt_arrivals, watch_liveliness,
)
from swarm_common.cli import LAUNCHER_ENV, ProgressLine
from swarm_common.metrics import Summary
from swarm_common.runrecord import code_revision, new_run_dir, write_info, write_run, write_trajectory
from swarm_common.scenario import Scenario
from swarm_common.security import Pki, agent_identity, identities
from swarm_common.wire import Command, Keys, Sequencer, encode
from swarm_common.world import World, make_world

REPO = Path(__file__).resolve().parent.parent
CPU_SAMPLE_GAP = 1.0  # s between two readings of the children's CPU and memory during a run


@dataclass(frozen=True)
class Fault:
    action: str  # "kill" or "freeze"
    drone: str
    at: float
    duration: float | None = None  # freeze: resume (SIGCONT) this many s later; None: never

    @classmethod
    def parse(cls, text: str) -> "Fault":
        """``kill:cf2@3.0``, ``freeze:cf2@3.0`` or ``freeze:cf2@3.0+1.5``."""
        usage = "expected ACTION:DRONE@SECONDS[+SECONDS], e.g. kill:cf2@3.0 or freeze:cf2@5+3"
        try:
            action, rest = text.split(":", 1)
            drone, when = rest.split("@", 1)
            at, _, duration = when.partition("+")
            fault = cls(action, drone, float(at), float(duration) if duration else None)
        except ValueError:
            raise ValueError(f"fault {text!r}: {usage}") from None
        if fault.action not in ("kill", "freeze"):
            raise ValueError(f"fault {text!r}: action must be kill or freeze")
        if not math.isfinite(fault.at) or fault.at < 0:
            raise ValueError(f"fault {text!r}: the time must be a number of seconds >= 0")
        if fault.duration is not None and fault.action != "freeze":
            raise ValueError(f"fault {text!r}: only a freeze has a duration (+SECONDS); a kill is for good")
        if fault.duration is not None and not (math.isfinite(fault.duration) and fault.duration > 0):
            raise ValueError(f"fault {text!r}: the freeze's duration must be a number of seconds > 0")
        return fault

    def text(self) -> str:
        return f"{self.action}:{self.drone}@{self.at:g}" + (f"+{self.duration:g}" if self.duration else "")


@dataclass(frozen=True)
class FaultStep:
    """One signal of a fault plan: kill, freeze or thaw (a freeze's end) ``drone`` at ``t`` (s)."""

    t: float
    action: str
    drone: str


class FaultPlan:
    """Faults as timed signals. In lockstep each lands on a tick (the first at or after its time),
    where the simulator holds; in real time, when the flight's clock passes it."""

    def __init__(self, faults: list[Fault], dt: float, lockstep: bool) -> None:
        self.dt, self.lockstep = dt, lockstep
        steps = []
        for f in faults:
            steps.append(FaultStep(self._snap(f.at), f.action, f.drone))
            if f.duration is not None:
                steps.append(FaultStep(self._snap(f.at + f.duration), "thaw", f.drone))
        self.pending = sorted(steps, key=lambda s: (s.t, s.action != "thaw"))  # a thaw first, then new faults

    def _snap(self, t: float) -> float:
        return math.ceil(t / self.dt - 1e-9) * self.dt if self.lockstep else t

    def hold_ticks(self) -> set[int]:
        """Lockstep: the ticks at which the simulator must hold."""
        return {round(s.t / self.dt) for s in self.pending} if self.lockstep else set()

    def due(self, t: float) -> list[FaultStep]:
        """The steps at or before ``t`` (s), taken off the plan."""
        out = [s for s in self.pending if s.t <= t + 1e-9]
        self.pending = self.pending[len(out):]
        return out


def check_faults(faults: list[Fault], drones: list[str], ours: set[str], scenario: Scenario) -> None:
    """ValueError, before anything starts, for a fault this run cannot inject: an unknown drone, one
    whose agent is not this run's process, a time past the mission, a fault after its drone's kill."""
    cap = scenario.mission.duration
    killed = {}
    for f in sorted(faults, key=lambda f: f.at):
        if f.drone in killed:
            raise ValueError(f"fault {f.text()!r}: {f.drone} is killed at {killed[f.drone]:g} s already")
        if f.action == "kill":
            killed[f.drone] = f.at
    for f in faults:
        if f.drone not in drones:
            raise ValueError(f"fault {f.text()!r}: no drone {f.drone!r} in this swarm ({', '.join(drones)})")
        if f.drone not in ours:
            raise ValueError(f"fault {f.text()!r}: {f.drone}'s agent is not a process of this run "
                             "(an external agent, or --mode centralized)")
        if f.at >= cap:
            raise ValueError(f"fault {f.text()!r}: at {f.at:g} s, after the mission's cap of {cap:g} s")


@dataclass
class DistributedOutcome:
    run_dir: Path
    summary: Summary
    events: list[dict] = field(default_factory=list)
    wall_time: float = 0.0
    view: Any = None  # a web viewer still serving (the command calls finish_view after its output)


def token_name(key_expr: object) -> str:
    """``<role>/<name>`` of a liveliness token's key."""
    return "/".join(str(key_expr).split("/")[-2:])


def tokens_on_bus(session: zenoh.Session, keys: Keys, role: str = "*", timeout: float = 1.0) -> set[str]:
    """``<role>/<name>`` of every liveliness token (of ``role``) that a query finds on the bus now."""
    return {token_name(reply.ok.key_expr) for reply in session.liveliness().get(keys.alive(role), timeout=timeout)
            if reply.ok is not None}


def controllers_on_bus(session: zenoh.Session, keys: Keys, timeout: float = 1.0, rounds: int = 3) -> set[str]:
    """The drones whose controller's liveliness token is on the bus now. Asked ``rounds`` times,
    0.5 s apart: a session just opened may not have heard of the others' yet."""
    found: set[str] = set()
    for i in range(rounds):
        if i:
            time.sleep(0.5)
        found |= {name.split("/")[1] for name in tokens_on_bus(session, keys, "controller", timeout)}
    return found


def _child_env(ends_with_run: bool = False) -> dict[str, str]:
    """The environment of a process this run starts: this repository importable; ``ends_with_run``:
    this process named as its launcher, whose death ends it (``swarm_common.cli.end_with_launcher``)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop(LAUNCHER_ENV, None)
    if ends_with_run:
        env[LAUNCHER_ENV] = str(os.getpid())
    return env


def run_distributed(
    scenario: Scenario,
    mode: str = "decentralized",
    controller: str = "nmpc",
    seed: int | None = None,
    lockstep: bool = True,
    runs_root: Path | str = "runs",
    faults: list[Fault] | None = None,
    bus: BusConfig | None = None,
    progress: bool = True,
    start_timeout: float = 180.0,
    swarm_id: str | None = None,
    impair: str | None = None,
    external: list[str] | None = None,
    view: str = "none",
    web_port: int | None = None,
) -> DistributedOutcome:
    """Fly one run with one process per drone (or the central solver) over Zenoh.

    ``impair`` (e.g. ``drop=0.2,delayed=0.3,delay=0.1``) makes each agent's neighbour links lossy.
    ``external`` drones have agents started elsewhere (another machine): not spawned, waited for.
    ``view`` (live, web, file, none) logs what crosses the bus to Rerun (orchestrator/view/rerun_view.py).
    """
    if mode == "centralized" and controller != "nmpc":
        raise ValueError("the centralized mode runs the NMPC: use --controller nmpc")
    refused = scenario.slots_refused(realtime=not lockstep)
    if refused:
        raise ValueError(refused)
    if mode == "centralized" and not lockstep and scenario.mission.phases > 1:
        raise ValueError(f"mission.phases = {scenario.mission.phases} spreads the agents' steps over the period; the "
                         "centralized solve steps every drone at once: phases = 1, or --mode decentralized")
    check_kind(controller)
    if is_plugin(controller):
        load_plugin(controller)  # refuse a plug-in that cannot load before any process starts
        controller = absolute_kind(controller)  # the agents run in the repository's folder
    if impair:
        if mode != "decentralized":
            raise ValueError("--impair acts on the agents' neighbour links: use --mode decentralized")
        if lockstep:
            raise ValueError("--impair drops and delays messages on the wall clock, which a lockstep run waits "
                             "out or repeats: use --realtime")
        Impairment.parse(impair)  # refuse a bad spec before any process starts
    world = make_world(scenario, seed)
    drones = drone_ids(scenario.swarm.n_agents)
    external = [d.strip() for item in external or [] for d in item.split(",") if d.strip()]
    twice = sorted({d for d in external if external.count(d) > 1})
    if twice:
        raise ValueError(f"--external {', '.join(twice)} named twice")
    if set(external) - set(drones):
        raise ValueError(f"external drone(s) {', '.join(sorted(set(external) - set(drones)))}: "
                         f"this swarm has {', '.join(drones)}")
    if external and mode != "decentralized":
        raise ValueError("external agents need --mode decentralized")
    faults = list(faults or [])
    check_faults(faults, drones, set() if mode == "centralized" else set(drones) - set(external), scenario)
    fault_plan = FaultPlan(faults, scenario.mission.dt, lockstep)
    spawned_agents = [] if mode == "centralized" else [d for d in drones if d not in external]
    spawned = ["sim", "central"] if mode == "centralized" else ["sim", *(agent_identity(d) for d in spawned_agents)]
    explicit_id = swarm_id is not None
    run = open_bus_run(new_run_dir(runs_root, scenario.name, controller_label(controller), mode, world.seed),
                       world, drones, bus, swarm_id, view, web_port, spawned=spawned,
                       roles=["sim", "central"] if mode == "centralized" else ["sim"])
    run_dir, logs, swarm_id, bus, keys = run.run_dir, run.logs, run.swarm_id, run.bus, run.keys
    session, recorder, children = run.session, run.recorder, run.children
    if explicit_id:  # a swarm id others can share: no agent of ours may meet one already flying that drone
        doubled = sorted(controllers_on_bus(session, keys) & set(spawned_agents))
        if doubled:
            run.close()
            raise ValueError(f"an agent for {', '.join(doubled)} is already on swarm {swarm_id!r} (another host, or "
                             f"one left over): name it with --external {' --external '.join(doubled)}, or stop it")
    common = ["--scenario", str(run_dir / "scenario.toml"), "--swarm-id", swarm_id]
    clock = ["--lockstep"] if lockstep else ["--realtime"]
    holds = [arg for tick in sorted(fault_plan.hold_ticks()) for arg in ("--hold-at", str(tick))]
    commands: dict[str, list[str]] = {"sim": ["sim-bridge", *common, *clock, *holds, *run.child_bus("sim")]}
    if mode == "centralized":
        commands["central"] = ["central", *common, *clock, *run.child_bus("central")]
    else:
        for d in (d for d in drones if d not in external):
            commands[d] = ["agent", "--drone", d, "--controller", controller, *common, *clock,
                           *(["--impair", impair] if impair else []), *run.child_bus(agent_identity(d))]
    seq = Sequencer()
    started = time.perf_counter()
    dt = scenario.mission.dt
    about = {"controller": controller, "solver": scenario.nmpc.solver if controller == "nmpc" else None,
             "mode": mode, "runtime": "distributed",
             "clock": "lockstep" if lockstep else "realtime", "seed": world.seed, "scenario": scenario.name,
             "swarm_id": swarm_id, "faults": [f.__dict__ for f in faults], "impairment": impair,
             "transport": run.transport()}
    checkpoint = Checkpoint(recorder, run_dir, dt, lambda: {**about, "events": list(recorder.events),
                                                            "bad_messages": dict(recorder.bad.counts),
                                                            "bad_reasons": recorder.bad.reasons()}).start()
    startup = flight_wall = 0.0
    cpu: dict[str, float] = {}
    cpu_threads: dict[str, dict[str, float]] = {}
    pss: dict[str, float] = {}
    failure: BaseException | None = None
    try:
        for name, args in commands.items():
            children.spawn(name, args)
        local_agents = controller == "nmpc" and mode == "decentralized" and len(external) < len(drones)
        notice = compile_notice(scenario) if local_agents else None
        if progress and notice:
            print(notice, file=sys.stderr)
        if external and progress:
            print(f"waiting for the external agents {', '.join(external)} (swarm id {swarm_id}, world in "
                  f"{run_dir / 'scenario.toml'})", file=sys.stderr)
        children.wait_alive({"sim/bridge"} | {f"controller/{d}" for d in drones}, start_timeout)
        startup = time.perf_counter() - started
        if progress:
            print(f"{len(children.procs)} processes up in {startup:.1f} s; flying", file=sys.stderr)
        session.put(keys.cmd("all"), encode(seq.stamp(Command(target="all", command="start", world=world.fingerprint(),
                                                              clock="lockstep" if lockstep else "realtime"))),
                    **CONTROL)
        children.start_cpu_clock()
        last_print, line = 0.0, ProgressLine()
        holds_seen, planned_holds = 0, fault_plan.hold_ticks()
        while not recorder.done.wait(0.05):
            t = recorder.last_tick * dt
            if lockstep:  # the simulator waits at each fault's tick: inject there, then let it go on
                for hold_t in recorder.holds()[holds_seen:]:
                    holds_seen += 1
                    tick = round(hold_t / dt)
                    if tick not in planned_holds:
                        continue  # not a hold of this run's (a forged event): nothing to answer
                    planned_holds.discard(tick)
                    for step in fault_plan.due(hold_t):
                        recorder.add_event(children.inject(step, hold_t, recorder))
                    session.put(keys.cmd("all"), encode(seq.stamp(Command(target="all", command="resume",
                                                                          tick=tick))), **CONTROL)
            else:
                for step in fault_plan.due(t):
                    recorder.add_event(children.inject(step, t))
            if children.procs["sim"].poll() is not None and not recorder.done.wait(2.0):
                code = children.procs["sim"].returncode
                what = ("finished, but its end-of-run clock never reached the recorder (traffic lost: the "
                        "record may have gaps)" if code == 0 else f"exited early (code {code})")
                raise RuntimeError(f"simulator {what}; see {logs}/sim.log")
            children.sample_cpu()
            run.check_router()
            if progress and time.perf_counter() - last_print > 1.0:
                last_print = time.perf_counter()
                line.show(f"  t = {t:5.1f} s  messages {recorder.messages}")
        if progress:
            line.show(f"  t = {recorder.last_tick * dt:5.1f} s  messages {recorder.messages}  (flight over)", final=True)
        flight_wall, cpu = children.cpu_fractions()
        cpu_threads, pss = children.cpu_by_thread(), children.pss_mb()
        if not recorder.wait_last_states(10.0):
            print(f"the last states (tick {recorder.done_tick}) did not all reach the recorder within 10 s; "
                  "the record ends earlier", file=sys.stderr)
        line.end()
    except BaseException as exc:  # Ctrl-C, SIGTERM, SIGHUP, a child that died: stop, keep the record, re-raise
        failure = exc
    finally:
        try:
            checkpoint.stop()
            session.put(keys.cmd("all"), encode(seq.stamp(Command(target="all", command="stop"))), **CONTROL)
            children.stop()
        finally:
            run.close()
    trajectory = recorder.trajectory(dt)
    missing = recorder.missing_ticks()
    if missing:
        print(f"the record lacks {len(missing)} ticks (from tick {missing[0]}): some states never reached the "
              "recorder (traffic lost on a loaded machine or a dropped link); run.json lists them",
              file=sys.stderr)
    wall = time.perf_counter() - started
    info = {
        **about, "wall_time_s": wall, "flight_wall_time_s": flight_wall,
        "messages_recorded": recorder.messages, "messages_per_second": recorder.messages / flight_wall if flight_wall > 0 else None,
        "startup_s": startup, "loop_latency": recorder.loop_latency(dt), "cpu_fraction": cpu,
        "cpu_by_thread": cpu_threads, "rss_mb": children.rss_mb, "pss_mb": pss, "received_per_second": recorder.received_per_second(),
        "intake": recorder.intake(), "clock_offsets": recorder.clock_offsets(),
        "traffic_per_host": recorder.traffic_per_host(),
        "solve_time_s": timing_stats(trajectory.extra["solve_time"], trajectory.extra["status"]),
        "bad_messages": dict(recorder.bad.counts),
        "bad_reasons": recorder.bad.reasons(), "events": recorder.events,
        "exit_codes": run.exit_codes(), "lost_drones": recorder.lost, "missing_ticks": missing,
    }
    if failure is not None:
        keep_partial_record(run_dir, trajectory, {**info, "status": f"ended early: {type(failure).__name__}"})
        if run.sink is not None:
            run.sink.close()
        raise failure
    summary = write_run(run_dir, run.resolved, world.obstacles, trajectory, info)
    return DistributedOutcome(run_dir, summary, recorder.events, wall, view=end_view(run.sink))


@dataclass
class BusRun:
    """What a run on the bus is made of: its folder, the hub session, the recorder, the children."""

    run_dir: Path
    resolved: Scenario  # the world written out, as every child loads it
    logs: Path
    swarm_id: str
    bus: BusConfig  # what the children are given
    keys: Keys
    session: zenoh.Session
    recorder: Recorder
    children: "Children"
    sink: object | None  # Rerun sink (orchestrator/view/rerun_view.py) or None
    router: subprocess.Popen | None = None  # secure or routed: the run's own router, stopped last
    private: Path | None = None  # secure mode: each child's own PKI folder in here, removed at the end

    def child_bus(self, identity: str) -> list[str]:
        """The bus flags of the child that runs as ``identity``: secure, its own PKI folder (the
        fleet CA's certificate and its own key only; never the CA key or another process's)."""
        if self.private is None:
            return self.bus.args()
        own = Pki(Path(self.bus.pki)).export(identity, self.private / identity)
        return BusConfig(hub_port=self.bus.hub_port, connect=self.bus.connect, pki=str(own.root)).args()

    def transport(self) -> dict:
        """How the bus was secured and routed, for run.json."""
        if not self.bus.secure:
            routers = ("this run's (plain)" if self.router is not None else ", ".join(self.bus.connect)
                       or ("a config file's" if self.bus.config_file else None))
            return {"secure": False, **({"router": routers} if routers else {})}
        return {"secure": True, "pki": str(Path(self.bus.pki).resolve()),
                "router": "this run's" if self.router is not None else ", ".join(self.bus.connect) or "a config file's"}

    def check_router(self) -> None:
        """RuntimeError if the run's own router has died: nothing reaches anyone any more (the
        drones' watchdogs take over: the simulator brakes, the radio bridge lands)."""
        if self.router is not None and self.router.poll() is not None:
            raise RuntimeError(f"the {'secure ' if self.bus.secure else ''}router exited (code {self.router.returncode}); "
                               f"see {self.logs / 'router.log'}")

    def exit_codes(self) -> dict[str, int | None]:
        """Each child's exit code, and the run's own router's."""
        return {**self.children.exit_codes(), **({"router": self.router.returncode} if self.router else {})}

    def close(self) -> None:
        """Close the orchestrator's session, then stop the run's router (if it started one) and
        remove the children's PKI folders."""
        try:
            self.session.close()
        finally:
            stop_router(self.router)
            if self.private is not None:
                shutil.rmtree(self.private, ignore_errors=True)


def open_bus_run(run_dir: Path, world: World, drones: list[str], bus: BusConfig | None, swarm_id: str | None,
                 view: str = "none", web_port: int | None = None, wall_clock_events: bool = False,
                 spawned: list[str] = (), roles: list[str] = (), ends_with_run: bool = True) -> BusRun:
    """Write the resolved world into ``run_dir``, open the hub session (loopback by default) and
    the recorder (logging to Rerun unless ``view`` is none). Children run in the repository, so
    every path they are given is absolute. ``ends_with_run``: the router and children end if this
    process dies (a simulated run; ``swarm fly`` keeps them, so that the radio bridge lands every
    drone with the mocap bridge's states, through the router). Secure: ``spawned`` are the
    identities of the processes this run starts (their certificates must be there, with the
    orchestrator's and the router's); the run's own router lets in only the agents and ``roles``
    (with the orchestrator's)."""
    run_dir = run_dir.resolve()
    code_revision()  # (the git commit run.json names, asked of git now, not in the flight's first checkpoint)
    resolved = world.resolved_scenario()
    (run_dir / "scenario.toml").write_text(resolved.to_toml())
    logs = run_dir / "logs"
    logs.mkdir()
    swarm_id = swarm_id or uuid.uuid4().hex[:8]
    bus = bus or BusConfig(hub_port=free_port())
    router = private = None
    if bus.secure:  # every process a client of one router that checks certificates and access rules
        own_router = not (bus.config_file or bus.connect)
        needed = ["orchestrator", *spawned, *(["router"] if own_router else [])]
        # A router elsewhere has its CA: a missing folder here is a mistake, not a fresh start.
        created = Pki(Path(bus.pki)).ensure(needed, identities(drones), create_ca=own_router)
        if created:
            new = " a new CA, and" if "ca" in created else ""
            print(f"PKI {bus.pki}: created{new} {', '.join(c for c in created if c != 'ca')}", file=sys.stderr)
        private = Path(tempfile.mkdtemp(prefix=f"swarm-{swarm_id}-pki-"))  # 0700
        hub = bus.as_identity("orchestrator")
    elif bus.routed:  # every process a client of the run's own router
        if bus.config_file or bus.connect:
            raise ValueError("--router starts the run's own router: not with --connect or --zenoh-config, "
                             "which name the routers to use")
        bus = hub = BusConfig(hub_port=bus.hub_port, connect=(f"tcp/127.0.0.1:{bus.hub_port}",), routed=True)
    else:
        hub = BusConfig(hub_port=bus.hub_port, is_hub=not (bus.config_file or bus.connect),
                        config_file=bus.config_file, connect=bus.connect)
    keys = Keys(swarm_id)
    try:
        if bus.secure and not (bus.config_file or bus.connect):
            router_pki = Pki(Path(bus.pki)).export("router", private / "router")
            router = start_router(str(router_pki.root), swarm_id, drones, bus.hub_port, logs / "router.log",
                                  ["orchestrator", *roles], ends_with_run=ends_with_run)
        elif bus.routed:
            router = start_router(None, swarm_id, drones, bus.hub_port, logs / "router.log", ends_with_run=ends_with_run)
        sink = open_world_view(view, run_dir, resolved, world.obstacles, drones, web_port)
        session = open_session(hub)
    except BaseException:  # nothing of it left behind: the router stopped, the keys' copies removed
        stop_router(router)
        if private is not None:
            shutil.rmtree(private, ignore_errors=True)
        raise
    prompt_arrivals()
    recorder = Recorder(session, keys, drones, sink, world.scenario.mission.dt, wall_clock_events,
                        PhysicalBounds.of_scenario(world.scenario), world.scenario.mission.phases)
    children = Children(session, keys, logs, ends_with_run)
    if router is not None:
        children.observe("router", router)
    return BusRun(run_dir, resolved, logs, swarm_id, bus, keys, session, recorder, children, sink, router, private)


def start_router(pki: str | None, swarm_id: str, drones: list[str], port: int, log: Path,
                 roles: list[str] | None = None, timeout: float = 20.0, ends_with_run: bool = True) -> subprocess.Popen:
    """A router for one run as a child process (its output in ``log``), returned once its session is
    open: secure (``pki``) on ``tls/127.0.0.1:<port>``, letting in the drones' agents and ``roles``
    (default: every role); plain (``pki`` None) on ``tcp/127.0.0.1:<port>``. ``ends_with_run``: it ends
    if this process dies."""
    flags = (["--secure", "--pki", pki, "--swarm-id", swarm_id, "--drones", ",".join(drones),
              *(["--roles", ",".join(roles)] if roles is not None else []), "--listen", f"tls/127.0.0.1:{port}"]
             if pki is not None else ["--listen", f"tcp/127.0.0.1:{port}"])
    what = "secure router" if pki is not None else "router"
    with open(log, "w") as log_file:
        proc = subprocess.Popen([sys.executable, "-m", "orchestrator.cli", "router", *flags],
                                env=_child_env(ends_with_run), stdout=log_file, stderr=subprocess.STDOUT, cwd=str(REPO),
                                start_new_session=True)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the {what} exited (code {proc.returncode}):\n{log.read_text()[-2000:]}")
        if "listening on" in log.read_text():  # printed once its session is open (not just any listener there)
            return proc
        time.sleep(0.05)
    stop_router(proc)
    raise TimeoutError(f"the {what} did not listen on port {port} within {timeout:.0f} s; see {log}")


def stop_router(proc: subprocess.Popen | None) -> None:
    """SIGTERM, then SIGKILL after 5 s."""
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(5.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def keep_partial_record(run_dir: Path, trajectory, info: dict) -> None:
    """What a run that ended early flew (trajectory.npz, run.json); ``swarm metrics`` reads it."""
    try:
        if len(trajectory.t):
            write_trajectory(run_dir, trajectory)
        write_info(run_dir, info)
    except OSError as exc:
        print(f"cannot write the run record in {run_dir}: {exc.strerror or exc}", file=sys.stderr)


def _wait_stopped(pid: int, timeout: float) -> None:
    """Until the process is in the stopped state (Linux /proc: ``T``), or ``timeout`` s."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            if Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] in ("T", "t"):
                return
        except (OSError, IndexError):
            return
        time.sleep(0.005)


def _proc_kb_as_mb(pid: int, file: str, field: str) -> float:
    """A ``field: <n> kB`` line of a live process's /proc file, MB; 0 where unavailable."""
    try:
        for line in Path(f"/proc/{pid}/{file}").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0.0


def _rss_mb(pid: int) -> float:
    """The largest resident memory of a live process so far (``VmHWM``: exact, however rarely
    read), MB; 0 where unavailable."""
    return _proc_kb_as_mb(pid, "status", "VmHWM")


def _pss_mb(pid: int) -> float:
    """A live process's proportional set size now (``smaps_rollup``: its resident pages, each shared
    one split between the processes that map it), MB; 0 where unavailable. What N agents take of
    the machine's memory together is N times this, not N times their RSS: 50 agents share their
    libraries' pages."""
    return _proc_kb_as_mb(pid, "smaps_rollup", "Pss")


def _cpu_seconds(pid: int) -> float:
    """User + system CPU time of a live process (Linux /proc), s; 0 where unavailable."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _thread_cpu(pid: int) -> dict[str, float]:
    """A live process's CPU time (s) per kind of thread: its threads' names without a trailing
    ``-<n>`` (Zenoh's runtimes are ``rx-0``, ``rx-1``, ``tx-0``...; the main thread is ``python``
    or ``python3``, the interpreter's name), threads alive now only; {} where unavailable. From
    Linux's ``schedstat`` (nanoseconds: a thread's ``stat`` counts 10 ms ticks, coarser than a
    sending thread's whole flight)."""
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return {}
    out: dict[str, float] = {}
    for tid in tids:
        try:
            name = Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
            on_cpu = int(Path(f"/proc/{pid}/task/{tid}/schedstat").read_text().split()[0]) / 1e9
        except (OSError, ValueError, IndexError):
            continue  # (a thread that ended meanwhile, or a kernel without schedstat)
        kind = re.sub(r"-\d+$", "", name)
        out[kind] = out.get(kind, 0.0) + on_cpu
    return out


class Children:
    """A run's child processes: spawned with a log each, watched through their liveliness
    tokens, faults injected on request, and always stopped (stop command, SIGTERM, SIGKILL)."""

    def __init__(self, session: zenoh.Session, keys: Keys, logs: Path, ends_with_run: bool = True) -> None:
        """``ends_with_run``: each child ends if this process dies (``_child_env``)."""
        self.logs, self.ends_with_run = logs, ends_with_run
        self.session, self.keys, self.seq = session, keys, Sequencer()
        self.procs: dict[str, subprocess.Popen] = {}
        self.alive: set[str] = set()  # "<role>/<name>" of every live token
        self.changed = threading.Condition()
        self._cpu_start: dict[str, tuple[float, float]] = {}  # name -> (wall, cpu seconds)
        self._threads_start: dict[str, tuple[float, dict[str, float]]] = {}  # name -> (wall, per kind of thread)
        self._cpu_last: dict[str, tuple[float, float]] = {}
        self.rss_mb: dict[str, float] = {}  # the largest resident memory seen per child
        self._sampled_at = -math.inf  # perf_counter time of the last reading (``sample_cpu``)
        self._own_cpu_start: tuple[float, float] | None = None  # (wall, CPU seconds) of this process at the start
        self.observed: dict[str, subprocess.Popen] = {}  # measured (CPU, memory) but not managed: the router
        self._sub = watch_liveliness(session, keys.alive(), self._on_alive, history=True)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        name = token_name(sample.key_expr)
        with self.changed:
            (self.alive.add if sample.kind == zenoh.SampleKind.PUT else self.alive.discard)(name)
            self.changed.notify_all()

    def spawn(self, name: str, args: list[str]) -> None:
        """Start ``swarm <args>`` as a separate program (its own Zenoh session), logging to logs/<name>.log.

        Each child gets a session of its own, so a Ctrl-C in the terminal reaches only the
        orchestrator, which then stops the children in order (drones land before mocap stops).
        """
        with open(self.logs / f"{name}.log", "w") as log_file:
            self.procs[name] = subprocess.Popen([sys.executable, "-m", "orchestrator.cli", *args],
                                                env=_child_env(self.ends_with_run),
                                                stdout=log_file, stderr=subprocess.STDOUT, cwd=str(REPO),
                                                start_new_session=True)

    def wait_exit(self, name: str, timeout: float) -> bool:
        """Wait for one child to end by itself; True if it did."""
        try:
            self.procs[name].wait(timeout)
            return True
        except subprocess.TimeoutExpired:
            return False

    RESYNC = 5.0  # s between liveliness queries while a wait goes on

    def wait_alive(self, wanted: set[str], timeout: float) -> None:
        """Until every token in ``wanted`` is up; a child that dies meanwhile fails at once.

        Every ``RESYNC`` s of waiting, the tokens are also asked for (a liveliness query): once,
        under load, the subscription missed the arrival of three agents' tokens that were up,
        and the run timed out. A token found so is taken, with a warning."""
        deadline = time.perf_counter() + timeout
        next_query = time.perf_counter() + self.RESYNC
        with self.changed:
            while not wanted <= self.alive:
                self.check()
                if time.perf_counter() > deadline:
                    raise TimeoutError(f"processes not up after {timeout:.0f} s: missing "
                                       f"{', '.join(sorted(wanted - self.alive))}; logs in {self.logs}")
                if time.perf_counter() > next_query:
                    self.changed.release()  # (the query's replies come on Zenoh's thread, as _on_alive's)
                    try:
                        found = tokens_on_bus(self.session, self.keys)
                    finally:
                        self.changed.acquire()
                    missed = (found & wanted) - self.alive
                    if missed:
                        print(f"warning: the liveliness subscription missed {', '.join(sorted(missed))} "
                              "(found by a query): taken", file=sys.stderr)
                        self.alive |= missed
                    next_query = time.perf_counter() + self.RESYNC
                    continue
                self.changed.wait(0.5)

    def check(self) -> None:
        """RuntimeError with the log tail of any child that has exited."""
        for name, proc in self.procs.items():
            if proc.poll() is not None:
                tail = (self.logs / f"{name}.log").read_text()[-2000:]
                raise RuntimeError(f"{name} exited (code {proc.returncode}):\n{tail}")

    def inject(self, step: FaultStep, t: float, recorder: Recorder | None = None, settle: float = 15.0) -> dict:
        """SIGKILL, SIGSTOP or SIGCONT (thaw) a drone's process; returns the event for the record.

        With ``recorder`` (lockstep, the simulator holding) it waits until the fault has taken hold:
        a killed agent's exit and the simulator's ``controller-lost``; a frozen one stopped, then
        written off at once (``writeoff``: the simulator does not spend three deadlines of wall time
        finding out, which would run into Zenoh's lease); a thawed one's token back where it had
        gone, then taken back (``resume`` to the drone), so the simulator waits for it again."""
        proc = self.procs[step.drone]
        if step.action == "kill":
            proc.kill()
            if recorder is not None:
                proc.wait(settle)
                recorder.wait_event("sim", "controller-lost", step.drone, settle)
        elif step.action == "freeze":
            proc.send_signal(signal.SIGSTOP)
            if recorder is not None:
                _wait_stopped(proc.pid, settle)
                self.command(step.drone, "writeoff")
                recorder.wait_event("sim", "controller-stale", step.drone, settle)
        else:
            proc.send_signal(signal.SIGCONT)
            if recorder is not None:
                if recorder.count_events("sim", "controller-lost", step.drone) > \
                        recorder.count_events("sim", "controller-back", step.drone):
                    recorder.wait_event("sim", "controller-back", step.drone, settle)
                self.command(step.drone, "resume")
        return {"t": t, "source": "orchestrator", "what": f"fault-{step.action}", "drone": step.drone}

    def command(self, drone: str, command: str) -> None:
        """A command to the simulator about ``drone``: ``writeoff`` (frozen by us) or ``resume`` (thawed)."""
        self.session.put(self.keys.cmd(drone), encode(self.seq.stamp(Command(target=drone, command=command))),
                         **CONTROL)

    def observe(self, name: str, proc: subprocess.Popen) -> None:
        """Measure ``proc``'s CPU and memory with the children's (it is started and stopped elsewhere)."""
        self.observed[name] = proc

    def start_cpu_clock(self) -> None:
        now = time.perf_counter()
        self._cpu_start = {n: (now, _cpu_seconds(p.pid)) for n, p in {**self.procs, **self.observed}.items()}
        self._cpu_last = dict(self._cpu_start)
        self._threads_start = {n: (now, _thread_cpu(p.pid)) for n, p in {**self.procs, **self.observed}.items()}
        self._own_cpu_start = (now, time.process_time())

    def sample_cpu(self, min_gap: float = CPU_SAMPLE_GAP) -> None:
        """Read the live children's CPU times and memory (a child that exits keeps its last reading),
        unless the last reading is less than ``min_gap`` s old: the run loops call this every 50 ms,
        and reading /proc for 50 children at that rate took 8 % of a core, beside the agents it measures."""
        now = time.perf_counter()
        if now - self._sampled_at < min_gap:
            return
        self._sampled_at = now
        for name, proc in {**self.procs, **self.observed}.items():
            if proc.poll() is None and name in self._cpu_start:
                self._cpu_last[name] = (now, _cpu_seconds(proc.pid))
                self.rss_mb[name] = max(self.rss_mb.get(name, 0.0), _rss_mb(proc.pid))

    def cpu_fractions(self) -> tuple[float, dict[str, float]]:
        """Wall time since ``start_cpu_clock`` and each child's CPU use over it (share of one core),
        up to its last reading; ``orchestrator``: this process's own (its recorder and run loop)."""
        self.sample_cpu(min_gap=0.0)
        wall = time.perf_counter() - min((t for t, _ in self._cpu_start.values()), default=time.perf_counter())
        out = {}
        for name, (t0, c0) in self._cpu_start.items():
            t1, c1 = self._cpu_last[name]
            if t1 > t0:
                out[name] = (c1 - c0) / (t1 - t0)
        if self._own_cpu_start is not None:
            t0, c0 = self._own_cpu_start
            out["orchestrator"] = (time.process_time() - c0) / max(time.perf_counter() - t0, 1e-9)
        return wall, out

    def cpu_by_thread(self) -> dict[str, dict[str, float]]:
        """Each live child's CPU use since ``start_cpu_clock`` per kind of thread (``_thread_cpu``),
        share of one core: where a process's time goes (its main thread, Zenoh's receiving and
        sending threads). Read twice only, at the start and now (50 agents' threads once a second
        would cost what ``sample_cpu``'s gap saves); a thread that ended between counts nowhere."""
        out = {}
        now = time.perf_counter()
        for name, proc in {**self.procs, **self.observed}.items():
            if proc.poll() is not None or name not in self._threads_start:
                continue
            t0, start = self._threads_start[name]
            if now > t0:
                out[name] = {kind: (cpu - start.get(kind, 0.0)) / (now - t0)
                             for kind, cpu in sorted(_thread_cpu(proc.pid).items())}
        return out

    def pss_mb(self) -> dict[str, float]:
        """Each live child's proportional set size now (``_pss_mb``), MB: read once, at the end of the
        flight (the kernel walks the process's page tables for it)."""
        return {name: _pss_mb(proc.pid) for name, proc in {**self.procs, **self.observed}.items()
                if proc.poll() is None}

    def exit_codes(self) -> dict[str, int | None]:
        return {name: p.returncode for name, p in self.procs.items()}

    def stop(self, grace: float = 5.0, terminate: tuple[str, ...] = ()) -> None:
        """Every child ends: (after the stop command) wait, then SIGTERM, then SIGKILL; frozen ones too.

        ``terminate``: children that do not take stop commands (sources such as the mocap bridge)
        get SIGTERM at once.
        """
        self._sub.undeclare()
        for name, proc in self.procs.items():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM if name in terminate else signal.SIGCONT)
        end = time.perf_counter() + grace
        for proc in self.procs.values():
            try:
                proc.wait(max(0.1, end - time.perf_counter()))
            except subprocess.TimeoutExpired:
                proc.terminate()
        for proc in self.procs.values():
            try:
                proc.wait(2.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
