"""Command-line plumbing every process shares: scenario and bus arguments, logging.

Each role registers its own subcommands (``add_cli(sub)`` beside its process: ``agent/cli.py``,
``simulator/cli.py``, ``mocap_bridge/cli.py``, ...); ``orchestrator/cli.py`` assembles them into
the one ``swarm`` command. This module is what they have in common, so imports point down.
"""

from __future__ import annotations

import argparse
import gc
import io
import logging
import os
import re
import signal
import sys
import time
from typing import TYPE_CHECKING, Protocol, TextIO

from swarm_common.scenario import SOLVERS, Scenario, load_scenario
from swarm_common.schema import ConfigError
from swarm_common.world import make_world

if TYPE_CHECKING:
    from swarm_common.bus import BusConfig


class DefaultsShown(argparse.HelpFormatter):
    """Help that ends each option with its default, unless the help already names it or there is none."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if "default" in text or default in (None, False, True, argparse.SUPPRESS, [], ""):
            return text
        shown = " ".join(map(str, default)) if isinstance(default, (list, tuple)) else "%(default)s"
        return f"{text} (default: {shown})" if text else f"default: {shown}"


class RawDefaultsShown(DefaultsShown, argparse.RawDescriptionHelpFormatter):
    """``DefaultsShown``, keeping the description's own line breaks."""


LAUNCHER_ENV = "SWARM_LAUNCHER_PID"  # set by a run for the processes it starts (``end_with_launcher``)


def end_with_launcher() -> None:
    """In a process that a run started (``LAUNCHER_ENV`` names the run's pid): SIGTERM when the run's
    process dies (Linux ``PR_SET_PDEATHSIG``), so that a killed run (``kill -9``, an unhandled
    signal) leaves no router, simulator or agent behind; each ends as a SIGTERM ends it. Exits at
    once if the run is already gone. The variable is removed, so the process's own children are
    not judged by it."""
    launcher = os.environ.pop(LAUNCHER_ENV, None)
    if not launcher or not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if str(os.getppid()) != launcher:  # the run died before the line above: no signal will come
        sys.exit(f"swarm: the run that started this process (pid {launcher}) is gone")


def end_like_ctrl_c(also_sigint: bool) -> None:
    """SIGTERM and SIGHUP end ``swarm run`` / ``swarm fly`` (``compare``, ``bench loop``) as Ctrl-C does:
    every child stopped (drones landed first), the run record kept. Once one arrived, further ones are ignored, so nothing cuts
    that clean-up short (with ``also_sigint``, a second Ctrl-C too; ``swarm fly`` leaves Ctrl-C to
    its default, and the radio bridge's own second Ctrl-C remains the emergency stop)."""
    caught = (signal.SIGTERM, signal.SIGHUP, *((signal.SIGINT,) if also_sigint else ()))

    def interrupt(signum: int, frame) -> None:
        for sig in caught:
            signal.signal(sig, signal.SIG_IGN)
        raise KeyboardInterrupt(signal.Signals(signum).name)

    for sig in caught:
        signal.signal(sig, interrupt)


def show_defaults(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``parser`` and every subcommand's parser below it print their options' defaults in --help."""
    raw = issubclass(parser.formatter_class, argparse.RawDescriptionHelpFormatter)
    parser.formatter_class = RawDefaultsShown if raw else DefaultsShown
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                show_defaults(sub)
    return parser


def at_least(low: int, high: int | None = None):
    """An argparse type: a whole number >= ``low`` (and <= ``high``), refused with the rule otherwise."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if value < low or (high is not None and value > high):
            raise argparse.ArgumentTypeError(f"{value}: must be at least {low}"
                                             + (f" and at most {high}" if high is not None else ""))
        return value

    parse.__name__ = f"whole number >= {low}" + (f" and <= {high}" if high is not None else "")
    return parse


def port_number(text: str) -> int:
    """An argparse type: a TCP/UDP port, 1 to 65535."""
    value = at_least(1)(text)
    if value > 65535:
        raise argparse.ArgumentTypeError(f"{value}: a port is 1 to 65535")
    return value


def positive_seconds(text: str) -> float:
    """An argparse type: a finite number of seconds > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (value > 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"{text}: must be a number of seconds > 0")
    return value


# A Zenoh endpoint: <protocol>/<address>[?metadata][#config]; the IP protocols' address is
# <host>:<port> (a host name, IPv4, or [IPv6] with a zone id).
ENDPOINT = re.compile(r"(?:(tcp|udp|tls|quic|ws)/(?:\[[0-9A-Fa-f:.]+(?:%[\w.\-]+)?\]|[A-Za-z0-9.\-_]+):(\d{1,5})"
                      r"|(?:unixsock-stream|unixpipe|vsock|serial)/[^?#]+)(?:[?#].*)?")


def zenoh_endpoint(text: str) -> str:
    """An argparse type: a Zenoh endpoint, ``<protocol>/<host>:<port>`` (e.g. tcp/10.0.0.1:7447)."""
    match = ENDPOINT.fullmatch(text.strip())
    if match is None or (match.group(2) and not 1 <= int(match.group(2)) <= 65535):
        raise argparse.ArgumentTypeError(f"{text!r}: a Zenoh endpoint is <protocol>/<host>:<port>, "
                                         "e.g. tcp/10.0.0.1:7447 or tls/10.0.0.1:7447")
    return text.strip()


def add_scenario_args(p: argparse.ArgumentParser, seed: bool = True,
                      scenario_help: str = "scenario name or TOML path") -> None:
    """``--scenario``, ``--overlay`` and (optionally) ``--seed``."""
    p.add_argument("--scenario", "-s", default="forest-b", help=scenario_help)
    p.add_argument("--overlay", action="append", default=[], help="TOML overlay merged onto it; repeat for several, applied in order (default: none)")
    if seed:
        p.add_argument("--seed", type=at_least(0), default=None, help="run seed (world and start) (default: the scenario's seed)")


def load_from_args(args: argparse.Namespace) -> Scenario:
    """The scenario named by ``--scenario`` with its ``--overlay`` files merged on, and (where the
    command has them) ``--solver``, ``--plant`` and ``--agents`` applied and the world of ``--seed`` checked,
    before anything starts."""
    scenario = load_scenario(args.scenario, args.overlay)
    solver = getattr(args, "solver", None)
    if isinstance(solver, str):
        try:
            scenario = scenario.with_overrides(nmpc={"solver": solver})
        except ConfigError as exc:
            raise ConfigError(f"--solver {solver} with {args.scenario}: {exc}") from None
    plant = getattr(args, "plant", None)
    if isinstance(plant, str):
        scenario = scenario.with_overrides(realism={"plant": plant})
    if hasattr(args, "plant") and scenario.realism.plant == "crazyflow":  # (commands that fly the simulator)
        import importlib.util

        if importlib.util.find_spec("crazyflow") is None:
            raise ConfigError(f"{args.scenario}: the crazyflow plant needs the physics extra: pip install -e '.[physics]'")
    agents, seed = getattr(args, "agents", None), getattr(args, "seed", None)
    if isinstance(agents, int):
        try:
            scenario = scenario.with_agents(agents)
            make_world(scenario, seed)
        except ConfigError as exc:
            raise ConfigError(f"--agents {agents} with {args.scenario}: {exc}") from None
    elif seed is not None and isinstance(seed, int):
        make_world(scenario, seed)  # the run's own world: its errors before anything starts
    return scenario


def add_solver_arg(p: argparse.ArgumentParser) -> None:
    """``--solver``: the NMPC's solver, over the scenario's ``nmpc.solver``."""
    p.add_argument("--solver", choices=SOLVERS, default=None,
                   help="override nmpc.solver: rti (the default: one SQP step per control step), fatrop or ipopt "
                        "(solved to convergence); docs/nmpc.md")


def add_bus_args(p: argparse.ArgumentParser, swarm_id: bool = True) -> None:
    """How a process reaches the bus: swarm id, loopback hub port, Zenoh config or endpoints."""
    if swarm_id:
        p.add_argument("--swarm-id", default="default", help="key prefix swarm/<id>/...")
    p.add_argument("--hub-port", type=port_number, default=7450, help="loopback hub port (default 7450)")
    p.add_argument("--zenoh-config", default=None, help="Zenoh config file (e.g. to reach routers)")
    p.add_argument("--connect", action="append", default=[], type=zenoh_endpoint,
                   help="Zenoh endpoint, e.g. tcp/10.0.0.2:7447")
    add_secure_args(p)


def add_secure_args(p: argparse.ArgumentParser) -> None:
    """``--secure`` and ``--pki`` (docs/security.md)."""
    from swarm_common.security import DEFAULT_PKI

    p.add_argument("--secure", action="store_true",
                   help="mutually authenticated TLS and access control through one router (docs/security.md)")
    p.add_argument("--pki", default=str(DEFAULT_PKI),
                   help=f"with --secure: folder of the fleet's CA, keys and certificates (default {DEFAULT_PKI}; "
                        "env SWARM_PKI_DIR)")


def bus_from_args(args: argparse.Namespace, identity: str = "") -> BusConfig:
    """The ``BusConfig`` that ``add_bus_args`` describes, joined as ``identity`` when secure."""
    from swarm_common.bus import BusConfig  # Zenoh loads only in the processes that join the bus

    return BusConfig(hub_port=args.hub_port, config_file=args.zenoh_config, connect=tuple(args.connect),
                     pki=args.pki if args.secure else None, identity=identity)


def setup_logging() -> None:
    """One log format for every process (each writes its own log file under a run's ``logs/``)."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")


class ProgressLine:
    """A progress display on ``stream`` (default stderr). On a terminal it is one line redrawn in
    place; in a log or a pipe it is a plain line at most every ``log_every`` s and at the end, so
    that a redirected log holds no carriage returns. ``tty`` overrides the guess (tests)."""

    def __init__(self, stream: TextIO | None = None, log_every: float = 10.0, tty: bool | None = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        is_tty = getattr(self.stream, "isatty", None)
        self.tty = tty if tty is not None else bool(is_tty and is_tty())
        self.log_every = log_every
        self.last = -float("inf")
        self.drawn = False

    def show(self, text: str, final: bool = False) -> None:
        """Draw ``text`` (``final``: the last one, always written)."""
        now = time.monotonic()
        if self.tty:
            self.stream.write("\r" + text)
        elif final or now - self.last >= self.log_every:
            self.stream.write(text.strip() + "\n")
        else:
            return
        self.last, self.drawn = now, True
        self.stream.flush()

    def end(self) -> None:
        """Leave the line: a newline after an in-place line; nothing in a log."""
        if self.tty and self.drawn:
            self.stream.write("\n")
            self.stream.flush()
        self.drawn = False


class LossyStream(io.TextIOBase):
    """An output stream whose failed writes are lost, not raised: a bus process's log on a full
    disk must not take the process, and with it a drone's control, down. Counts what it lost."""

    def __init__(self, stream) -> None:
        self.stream = stream
        self.lost = 0  # writes (or flushes) that failed

    def write(self, text: str) -> int:
        try:
            return self.stream.write(text)
        except OSError:
            self.lost += 1
            return len(text)
        except ValueError:  # a closed stream is lost too; a text it cannot encode is a bug: raise
            if not self.stream.closed:
                raise
            self.lost += 1
            return len(text)

    def flush(self) -> None:
        try:
            self.stream.flush()
        except (OSError, ValueError):
            self.lost += 1

    def writable(self) -> bool:
        return True

    def isatty(self) -> bool:
        return self.stream.isatty()

    def fileno(self) -> int:
        return self.stream.fileno()

    @property
    def encoding(self) -> str | None:
        return getattr(self.stream, "encoding", None)

    @property
    def errors(self) -> str | None:
        return getattr(self.stream, "errors", None)

    def __getattr__(self, name: str):  # buffer, line_buffering, ...: the stream's own
        return getattr(self.stream, name)


# Commands that run as a process on the bus for a whole flight: their output is a log.
BUS_PROCESSES = frozenset({"agent", "central", "sim-bridge", "emulator", "mocap", "radio", "router"})


def lossy_output(command: str) -> None:
    """``sys.stderr`` as a ``LossyStream`` for every command, ``sys.stdout`` too for a bus process
    (its log). A one-shot command's stdout is its result: a failed write there stays an error."""
    names = ("stdout", "stderr") if command in BUS_PROCESSES else ("stderr",)
    for name in names:
        stream = getattr(sys, name)
        if stream is not None and not isinstance(stream, LossyStream):
            setattr(sys, name, LossyStream(stream))


class Process(Protocol):
    def run(self) -> int: ...

    def close(self) -> None: ...


def run_process(proc: Process) -> int:
    """Run a bus process until it ends, then close it (its session and tokens) whatever happened.

    What the process built to start (imports, solvers, the bus) is frozen out of the garbage
    collector's reach first: its full collections then scan only what the flight makes (they
    scanned the whole start-up heap, 15 % of an agent's main thread)."""
    gc.collect()
    gc.freeze()
    try:
        return proc.run()
    finally:
        proc.close()
