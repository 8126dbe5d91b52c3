"""A bus process ends whatever its way out: an exception that skips closing its Zenoh session, a
log that cannot be written. Otherwise its liveliness token would stay, and others would trust it."""

import subprocess
import sys
import time

import pytest

from swarm_common.bus import BusConfig
from swarm_common.cli import LossyStream

pytestmark = pytest.mark.slow  # processes: `make test-fast` skips them

UNCLOSED = """
import zenoh
from swarm_common.bus import on_zenoh_thread, watch_liveliness
session = zenoh.open(zenoh.Config())
watch_liveliness(session, "t/alive/**", lambda sample: None, history=True)
session.declare_subscriber("t/data/**", on_zenoh_thread(lambda sample: None))
token = session.liveliness().declare_token("t/alive/me")
raise SystemExit(3)  # the way out of a crash: the session is never closed
"""


def test_a_process_that_never_closes_its_session_still_exits(env_with_repo):
    done = subprocess.run([sys.executable, "-c", UNCLOSED], env=env_with_repo, capture_output=True, timeout=60)
    assert done.returncode == 3, done.stderr.decode()[-2000:]


def test_an_agent_whose_log_cannot_be_written_keeps_running(env_with_repo, tmp_path):
    import threading

    import zenoh

    from swarm_common.bus import BusConfig, free_port, open_session, watch_liveliness
    from swarm_common.wire import Keys

    port, swarm = free_port(), "fullog"
    hub = open_session(BusConfig(hub_port=port, is_hub=True))
    alive, seen = threading.Event(), []
    def on_token(sample: zenoh.Sample) -> None:
        seen.append(sample.kind)
        alive.set() if sample.kind == zenoh.SampleKind.PUT else alive.clear()
    sub = watch_liveliness(hub, Keys(swarm).alive("controller", "cf1"), on_token, history=True)
    (tmp_path / "w.toml").write_text('name = "w"\n')
    with open("/dev/full", "w") as full:  # every write fails: No space left on device
        agent = subprocess.Popen([sys.executable, "-m", "orchestrator.cli", "agent", "--drone", "cf1", "--scenario",
                                  str(tmp_path / "w.toml"), "--lockstep", "--swarm-id", swarm, "--hub-port", str(port)],
                                 env=env_with_repo, stdout=full, stderr=full)
    try:
        assert alive.wait(60.0), "the agent never came up"
        with pytest.raises(subprocess.TimeoutExpired):  # past its first lines: it waits for its run's start
            agent.wait(3.0)
        assert alive.is_set() and seen == [zenoh.SampleKind.PUT]
    finally:
        agent.terminate()
        try:
            agent.wait(20.0)
        finally:
            if agent.poll() is None:  # (an agent that hangs on its way out must not outlive the test)
                agent.kill()
                agent.wait()
            sub.undeclare()
            hub.close()


def test_a_one_shot_commands_output_is_its_result_and_a_failed_write_is_an_error(env_with_repo):
    with open("/dev/full", "w") as full:
        done = subprocess.run([sys.executable, "-m", "orchestrator.cli", "scenario", "list"], env=env_with_repo,
                              stdout=full, stderr=subprocess.PIPE, text=True, timeout=60)
    assert done.returncode == 2 and "No space left on device" in done.stderr, done.stderr


class Broken:
    def write(self, text: str) -> int:
        raise OSError(28, "No space left on device")

    def flush(self) -> None:
        raise OSError(28, "No space left on device")


def test_a_lossy_stream_counts_what_it_lost_and_passes_the_rest_on():
    lossy = LossyStream(Broken())
    assert lossy.write("lost line\n") == len("lost line\n")
    lossy.flush()
    assert lossy.lost == 2
    import io
    kept = io.StringIO()
    ok = LossyStream(kept)
    print("kept", file=ok)
    assert kept.getvalue() == "kept\n" and ok.lost == 0
    ascii_only = LossyStream(io.TextIOWrapper(io.BytesIO(), encoding="ascii"))
    with pytest.raises(UnicodeEncodeError):  # a text the stream cannot encode is a bug, not a full disk
        ascii_only.write("±")
    kept.close()
    assert ok.write("after the end") and ok.lost == 1  # a closed stream loses the line


def test_a_reader_that_stops_early_ends_the_command_quietly(env_with_repo):
    import os

    read, write = os.pipe()
    os.close(read)  # `swarm scenario list | head -0`: nobody reads
    try:
        done = subprocess.run([sys.executable, "-m", "orchestrator.cli", "scenario", "list"], env=env_with_repo,
                              stdout=write, stderr=subprocess.PIPE, text=True, timeout=60)
    finally:
        os.close(write)
    assert done.returncode == 141 and done.stderr == "", done.stderr  # as a Unix tool ends on SIGPIPE


BIG_MESSAGES = """
import json, os, sys, threading, time
import zenoh
from swarm_common.bus import BusConfig, open_session
kind, role, port = sys.argv[1], sys.argv[2], int(sys.argv[3])
if kind == "ours":
    session = open_session(BusConfig(hub_port=port, is_hub=role == "hub"))
else:  # Zenoh's defaults, on the same endpoints
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}" if role == "hub" else "tcp/127.0.0.1:0"]))
    conf.insert_json5("connect/endpoints", json.dumps([] if role == "hub" else [f"tcp/127.0.0.1:{port}"]))
    session = zenoh.open(conf)
if role == "hub":
    publisher = session.declare_publisher("t/big")
    while True:  # (until the test ends it)
        publisher.put(bytes(8000))  # (a Nearby at 50 agents is 3-8 KB)
        time.sleep(0.05)  # (a rate, not a wait)
else:
    got = threading.Semaphore(0)
    subscriber = session.declare_subscriber("t/big", lambda sample: got.release())
    for _ in range(10):  # shared memory's threads start with the first large message
        if not got.acquire(timeout=30):
            raise SystemExit("no message from the hub")
    print(10, ",".join(open(f"/proc/self/task/{t}/comm").read().strip() for t in os.listdir("/proc/self/task")))
os._exit(0)  # (an unclosed session's callback subscriber would hold up the interpreter's exit)
"""


@pytest.mark.parametrize("kind", ["default", "ours"])
def test_our_sessions_keep_no_shared_memory_threads(env_with_repo, kind):
    """Zenoh's shared memory carries messages of 3 KB and more (a Nearby at 50 agents) between
    processes, with a watchdog thread in each: our sessions turn it off (``_base_config``). Zenoh's
    defaults, with the same messages, show the check sees the thread where there is one."""
    from swarm_common.bus import free_port

    port = free_port()
    hub = subprocess.Popen([sys.executable, "-c", BIG_MESSAGES, kind, "hub", str(port)], env=env_with_repo)
    try:  # (the peer connects as soon as the hub listens: Zenoh retries)
        done = subprocess.run([sys.executable, "-c", BIG_MESSAGES, kind, "peer", str(port)], env=env_with_repo,
                              capture_output=True, timeout=60, text=True)
    finally:
        hub.kill()
        hub.wait(timeout=10)
    assert done.returncode == 0, done.stderr[-2000:]
    received, threads = done.stdout.strip().splitlines()[-1].split(" ", 1)
    assert int(received) >= 5, done.stdout
    assert any(name.startswith("Watchdog") for name in threads.split(",")) == (kind == "default"), threads


def test_every_kind_of_session_and_router_of_ours_has_shared_memory_off(tmp_path):
    """The hub, a peer, a client of routers, a secure client and a router: the test above runs
    only a peer and the hub, and a peer of a hub with shared memory on would keep none either.
    Each also queues enough to send a tick's burst whole (``TX_DATA_BATCHES``)."""
    import json

    from swarm_common.bus import TX_DATA_BATCHES, router_config
    from swarm_common.security import Pki

    pki = Pki(tmp_path / "pki")
    pki.init(["router", "agent-cf1"], ())
    buses = [BusConfig(hub_port=7447, is_hub=True), BusConfig(hub_port=7447),
             BusConfig(hub_port=7447, connect=("tcp/127.0.0.1:7447",)),
             BusConfig(hub_port=7447, pki=str(pki.root), identity="agent-cf1")]
    for settings in [json.loads(str(bus.zenoh_config())) for bus in buses] + [json.loads(str(router_config(
            ["tcp/127.0.0.1:0"]))), json.loads(str(router_config(["tls/127.0.0.1:0"], str(pki.root))))]:
        assert settings["transport"]["shared_memory"]["enabled"] is False
        assert settings["scouting"]["multicast"]["enabled"] is False
        assert settings["transport"]["link"]["tx"]["queue"]["size"]["data"] == TX_DATA_BATCHES > 2  # (a tick's
        # burst without shared memory: Zenoh's 2 batches dropped states at 50 agents)


def test_a_users_config_file_gets_shared_memory_off_unless_it_says_otherwise(tmp_path):
    import json

    from swarm_common.bus import BusConfig, BusError, config_from_file

    silent = tmp_path / "silent.json5"
    silent.write_text('{ mode: "peer", scouting: { multicast: { enabled: false } } }')
    settings = json.loads(str(BusConfig(hub_port=7447, config_file=str(silent)).zenoh_config()))
    assert settings["transport"]["shared_memory"]["enabled"] is False and settings["mode"] == "peer"
    chosen = tmp_path / "chosen.json5"
    chosen.write_text("{ transport: { shared_memory: { enabled: true } } }")
    assert json.loads(str(config_from_file(chosen)))["transport"]["shared_memory"]["enabled"] is True
    mentioned = tmp_path / "mentioned.json5"  # (a comment, or another of its settings, is no choice)
    mentioned.write_text('// shared_memory: later\n{ transport: { shared_memory: { mode: "lazy" } } }')
    assert json.loads(str(config_from_file(mentioned)))["transport"]["shared_memory"]["enabled"] is False
    broken = tmp_path / "broken.json5"
    broken.write_text('{ mode: "peer", transport: { shared_memory: { enabled: fals } } }')
    with pytest.raises(BusError, match="cannot read the Zenoh config .*broken.json5: .+") as err:
        config_from_file(broken)
    assert len(str(err.value)) > len(f"cannot read the Zenoh config {broken}: ") + 10  # (Zenoh's whole message)
    with pytest.raises(BusError, match="cannot read the Zenoh config .*missing.json5: No such file"):
        config_from_file(tmp_path / "missing.json5")


def test_an_empty_zenoh_runtime_counts_as_unset_and_a_malformed_one_is_a_clear_error():
    """Zenoh reads ZENOH_RUNTIME at a process's first session and panics on an empty or malformed one
    (a Rust panic, which no ``except Exception`` catches): empty is taken as unset, and a malformed
    one is a BusError that names it. Each case in a process of its own (the runtime is per process)."""
    import os

    code = ("from swarm_common.bus import BusConfig, BusError, free_port, open_session\n"
            "try:\n    open_session(BusConfig(hub_port=free_port(), is_hub=True)).close()\n    print('opened')\n"
            "except BusError as exc:\n    print('refused:', exc)\n")
    for runtime, said in (("", "opened"), ("(rx: (bogus: 1))", "refused: cannot open the Zenoh session: Zenoh failed "
                                           "inside (is ZENOH_RUNTIME='(rx: (bogus: 1))' Zenoh's runtime syntax?")):
        done = subprocess.run([sys.executable, "-c", code], env={**os.environ, "ZENOH_RUNTIME": runtime},
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 0 and said in done.stdout, (runtime, done.stdout, done.stderr[-2000:])
