"""Hosts for multi-host tests: Linux network namespaces joined by veth pairs and a bridge.

``Hosts(["a", "b", "c"])`` makes one namespace per host on a private subnet (10.213.0.0/24,
host i at 10.213.0.<i + 1>), each with loopback up and a host name of its own (every command
runs in a fresh UTS namespace), plus one namespace that holds only the bridge, so nothing is
added to the machine's own network. ``close()`` ends every process in those namespaces (each
found by its namespace, and ours alone: the names are this test process's), then deletes the
namespaces, which takes their links with them. Needs root and iproute2.
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import shutil
import subprocess
import sys
import time
from pathlib import Path

from conftest import _stat, end_processes
from orchestrator.distributed import _child_env
from swarm_common.clock import CLOCK_OFFSET_ENV

SUBNET = "10.213.0"


def usable() -> str | None:
    """Why namespaces cannot be made here (None: they can)."""
    if os.geteuid() != 0:
        return "needs root (ip netns); CI runs as root"
    missing = [tool for tool in ("ip", "unshare") if shutil.which(tool) is None]
    if missing:
        return f"needs {', '.join(missing)}"
    return None


def _ip(*args: str) -> None:
    done = subprocess.run(["ip", *args], capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {done.stderr.strip()}")


def sweep_leftovers() -> None:
    """Namespaces an earlier test process left behind (``ps<pid>-*`` whose pid is gone): their
    processes ended, then the namespaces deleted."""
    done = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True)
    for line in done.stdout.splitlines():
        name = line.split()[0] if line.split() else ""
        match = re.fullmatch(r"ps(\d+)-\w+", name)
        if match and not Path(f"/proc/{match.group(1)}").exists():
            pids = subprocess.run(["ip", "netns", "pids", name], capture_output=True, text=True).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            subprocess.run(["ip", "netns", "del", name], capture_output=True)


class Hosts:
    def __init__(self, names: list[str]) -> None:
        sweep_leftovers()
        tag = f"ps{os.getpid()}"
        self.names = names
        self.ns = {name: f"{tag}-{name}" for name in names}
        self.switch = f"{tag}-sw"
        self.address = {name: f"{SUBNET}.{i + 1}" for i, name in enumerate(names)}
        self.procs: list[subprocess.Popen] = []
        self.made: list[str] = []
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    def _build(self) -> None:
        _ip("netns", "add", self.switch)
        self.made.append(self.switch)
        _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.switch, "link", "set", "br0", "up")
        for i, name in enumerate(self.names):
            ns = self.ns[name]
            _ip("netns", "add", ns)
            self.made.append(ns)
            _ip("link", "add", "eth0", "netns", ns, "type", "veth", "peer", "name", f"port{i}", "netns", self.switch)
            _ip("-n", self.switch, "link", "set", f"port{i}", "master", "br0", "up")
            _ip("-n", ns, "addr", "add", f"{self.address[name]}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            _ip("-n", ns, "link", "set", "lo", "up")

    def start(self, host: str, argv: list[str], log: Path, env: dict[str, str] | None = None) -> subprocess.Popen:
        """Run ``argv`` on ``host`` (its namespace, its host name), output to ``log``."""
        inner = f"hostname {shlex.quote(host)} && exec {shlex.join(argv)}"
        with open(log, "w") as out:
            proc = subprocess.Popen(["ip", "netns", "exec", self.ns[host], "unshare", "--uts", "sh", "-c", inner],
                                    env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        self.procs.append(proc)
        return proc

    def pids(self) -> list[int]:
        """Every process now in one of these namespaces."""
        out = []
        for ns in self.made:
            done = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True)
            out += [int(p) for p in done.stdout.split()]
        return out

    def close(self) -> None:
        """End every process in the namespaces, then delete them (and with them their links).
        Ctrl-C and SIGTERM wait until it is done; a process that survives is an error."""
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        try:
            for _ in range(3):  # a process may spawn children while it is being stopped
                pids = self.pids()
                if not pids:
                    break
                procs = [(pid, (_stat(pid) or [""] * 20)[19]) for pid in pids]
                for pid, _ in procs:  # a stopped (frozen) process takes SIGTERM only once continued
                    try:
                        os.kill(pid, signal.SIGCONT)
                    except ProcessLookupError:
                        pass
                end_processes(procs, grace=5.0)
            for proc in self.procs:
                try:
                    proc.wait(1)
                except subprocess.TimeoutExpired:
                    pass
            survivors = self.pids()
            for ns in reversed(self.made):
                subprocess.run(["ip", "netns", "del", ns], capture_output=True)
            self.made.clear()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        if survivors:
            raise RuntimeError(f"processes {survivors} survived the hosts' clean-up")

    def __enter__(self) -> "Hosts":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def wait_for_text(path: Path, text: str, timeout: float, proc: subprocess.Popen | None = None) -> None:
    """Until ``text`` appears in the file at ``path`` (a process's log); fails at the timeout or
    when ``proc`` has ended first."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if path.exists() and text in path.read_text():
            return
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"{path.name}: ended (code {proc.returncode}) before {text!r}:\n"
                                 f"{path.read_text()[-2000:]}")
        time.sleep(0.05)
    raise AssertionError(f"{path.name}: no {text!r} within {timeout:.0f} s:\n"
                         f"{path.read_text()[-2000:] if path.exists() else '(no output)'}")


SWARM = [sys.executable, "-m", "orchestrator.cli"]
PORT = 7447
SWARM_ID = "multi"
# Where each drone's agent runs: cf1 beside the simulator, the others one host each.
AGENT_HOST = {"cf1": "a", "cf2": "b", "cf3": "c"}


def host_env(offset: float = 0.0) -> dict[str, str]:
    """The environment of a process on a host whose wall clock is ``offset`` s ahead."""
    env = _child_env()
    env.pop(CLOCK_OFFSET_ENV, None)
    if offset:
        env[CLOCK_OFFSET_ENV] = str(offset)
    return env


def fly_on_hosts(hosts: Hosts, world: Path, out: Path, realtime: bool, offsets: dict[str, float] | None = None,
                 while_flying=None, agent_host: dict[str, str] | None = None, seed: int = 1,
                 timeout: float = 300.0, secure: bool = False) -> tuple[Path, dict[str, subprocess.Popen]]:
    """One flight over the hosts, as docs/multi-machine.md lays it out: a router per host (the
    others' joined to host ``a``'s), each agent a client of its own host's router, ``swarm run``
    on ``a`` with the others ``--external``. ``secure``: one router on ``a``, mTLS with access
    control, every process its client. ``agent_host``: drone -> host (default ``AGENT_HOST``);
    ``offsets``: host -> clock offset (s); ``while_flying(runs_root, agents)`` runs once
    everything is started. Returns the run folder and, per host but ``a``, its `swarm agent`
    command (``--drone`` with that host's drones: one process per drone)."""
    offsets, agent_host = offsets or {}, agent_host or AGENT_HOST
    hub = f"{'tls' if secure else 'tcp'}/{hosts.address['a']}:{PORT}"
    local = f"tcp/127.0.0.1:{PORT}"
    pki = ["--secure", "--pki", str(out / "pki")] if secure else []
    if secure:
        subprocess.run([*SWARM, "pki", "init", "--agents", str(len(agent_host)), "--host", hosts.address["a"], *pki[1:]],
                       env=host_env(), check=True, capture_output=True)
    for host in hosts.names[:1] if secure else hosts.names:
        listen = hub if host == "a" else local
        joined = [] if host == "a" else ["--connect", hub]
        rules = ["--swarm-id", SWARM_ID, "--agents", str(len(agent_host))] if secure else []
        log = out / f"router-{host}.log"
        proc = hosts.start(host, [*SWARM, "router", "--listen", listen, *joined, *pki, *rules], log,
                           host_env(offsets.get(host, 0.0)))
        wait_for_text(log, "listening on", 30, proc)
    timing = ["--realtime"] if realtime else []
    agents = {}  # host -> its one `swarm agent` command (one process per drone under it)
    for host in hosts.names[1:]:
        owned = ",".join(d for d, h in agent_host.items() if h == host)
        if not owned:
            continue
        agents[host] = hosts.start(host, [*SWARM, "agent", "--drone", owned, "--scenario", str(world), "--swarm-id",
                                          SWARM_ID, "--connect", hub if secure else local, *pki, *timing],
                                   out / f"agents-{host}.log", host_env(offsets.get(host, 0.0)))
    runs = out / "runs"
    external = [a for d, h in agent_host.items() if h != "a" for a in ("--external", d)]
    orchestrator = hosts.start("a", [*SWARM, "run", "--scenario", str(world), "--seed", str(seed), "--swarm-id",
                                     SWARM_ID, "--connect", hub, *pki, *external, *timing, "--view", "none", "--runs",
                                     str(runs)],
                               out / "orchestrator.log", host_env(offsets.get("a", 0.0)))
    if while_flying is not None:
        while_flying(runs, agents)
    try:
        code = orchestrator.wait(timeout)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"swarm run did not end:\n{(out / 'orchestrator.log').read_text()[-3000:]}") from None
    assert code == 0, (out / "orchestrator.log").read_text()[-3000:]
    (run_dir,) = runs.iterdir()
    return run_dir, agents
