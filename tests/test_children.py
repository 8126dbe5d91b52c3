"""How a run waits for its processes (orchestrator.distributed.Children), on a bus of its own."""

import pytest

from orchestrator.distributed import Children
from swarm_common.bus import BusConfig, free_port, open_session
from swarm_common.wire import Keys
from conftest import wait_until

pytestmark = [pytest.mark.slow, pytest.mark.timeout(60)]


@pytest.fixture
def bus():
    port = free_port()
    hub = open_session(BusConfig(hub_port=port, is_hub=True))
    other = open_session(BusConfig(hub_port=port))
    yield hub, other
    other.close()
    hub.close()


def test_a_token_whose_arrival_the_subscription_missed_is_found_by_a_query(bus, tmp_path, monkeypatch, capsys):
    hub, other = bus
    keys = Keys("children-test")
    token = other.liveliness().declare_token(keys.alive("controller", "cf1"))
    children = Children(hub, keys, tmp_path)
    assert wait_until(lambda: "controller/cf1" in children.alive)
    with children.changed:
        children.alive.discard("controller/cf1")  # as if its arrival had been lost
    monkeypatch.setattr(Children, "RESYNC", 0.2)
    children.wait_alive({"controller/cf1"}, timeout=10.0)
    assert "controller/cf1" in children.alive
    assert "missed controller/cf1 (found by a query)" in capsys.readouterr().err
    token.undeclare()
    assert wait_until(lambda: "controller/cf1" not in children.alive)


def test_a_token_that_is_not_there_is_not_found_and_the_wait_times_out(bus, tmp_path, monkeypatch):
    hub, other = bus
    keys = Keys("children-test")
    token = other.liveliness().declare_token(keys.alive("controller", "cf2"))
    children = Children(hub, keys, tmp_path)
    assert wait_until(lambda: "controller/cf2" in children.alive)
    monkeypatch.setattr(Children, "RESYNC", 0.2)
    with pytest.raises(TimeoutError, match="missing controller/cf1; logs in"):
        children.wait_alive({"controller/cf1", "controller/cf2"}, timeout=1.5)
    assert children.alive == {"controller/cf2"}
    token.undeclare()


def test_the_children_are_measured_once_a_second_in_flight_and_always_at_the_end(bus, tmp_path, monkeypatch):
    import subprocess
    import sys

    import orchestrator.distributed as distributed

    hub, _ = bus
    children = Children(hub, Keys("children-test"), tmp_path)
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        children.observe("sleeper", child)
        reads = []
        monkeypatch.setattr(distributed, "_cpu_seconds", lambda pid: reads.append(pid) or 1.0)
        children.start_cpu_clock()
        for _ in range(20):  # a run loop's calls, 50 ms apart at most
            children.sample_cpu()
        assert len(reads) == 2  # the clock's start, then one reading (not one per call)
        sum(range(3 * 10**6))  # this process's own work counts too
        _, cpu = children.cpu_fractions()
        assert len(reads) == 3  # the final reading is never skipped
        assert cpu["sleeper"] == 0.0 and cpu["orchestrator"] > 0.0
    finally:
        child.kill()
        child.wait()


def test_a_childs_pss_counts_its_shared_pages_once_for_all_who_map_them(bus, tmp_path):
    """Two children of the same program: each one's PSS is under its RSS (their libraries' pages are
    shared), and an ended child has none."""
    import subprocess
    import sys

    import orchestrator.distributed as distributed

    hub, _ = bus
    children = Children(hub, Keys("children-test"), tmp_path)
    program = "import numpy, sys; print(flush=True); sys.stdin.read()"
    kids = [subprocess.Popen([sys.executable, "-c", program], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            for _ in range(2)]
    try:
        for i, kid in enumerate(kids):
            children.observe(f"kid{i}", kid)
            kid.stdout.readline()  # (numpy is loaded)
        pss = children.pss_mb()
        for i, kid in enumerate(kids):
            rss = distributed._rss_mb(kid.pid)
            assert 0 < pss[f"kid{i}"] < rss, (pss, rss)
        kids[1].stdin.close()
        kids[1].wait(timeout=30)
        assert set(children.pss_mb()) == {"kid0"}
    finally:
        for kid in kids:
            kid.kill()
            kid.wait()


WORKERS = """
import ctypes, sys, threading, time
said = threading.Lock()  # (two threads' prints interleave otherwise: 'busy-0busy-1', then an empty line)
def work(name, cpu):
    ctypes.CDLL(None).prctl(15, name.encode())  # PR_SET_NAME: as Zenoh names its runtimes' threads
    end = time.thread_time() + cpu
    while time.thread_time() < end:
        pass
    with said:
        print(name, flush=True)
    time.sleep(60)
for name, cpu in (("busy-0", 0.3), ("busy-1", 0.3), ("idle-0", 0.0)):
    threading.Thread(target=work, args=(name, cpu), daemon=True).start()
time.sleep(60)
"""


def test_a_childs_cpu_is_split_by_its_kinds_of_thread(bus, tmp_path):
    """``cpu_by_thread``: each kind of thread's CPU (Zenoh's ``rx-0`` and ``rx-1`` are one kind,
    ``rx``) since the clock's start, none of what came before it."""
    import subprocess
    import sys

    hub, _ = bus
    children = Children(hub, Keys("children-test"), tmp_path)
    child = subprocess.Popen([sys.executable, "-c", WORKERS], stdout=subprocess.PIPE, text=True)
    try:
        children.observe("workers", child)
        children.start_cpu_clock()  # (before the workers' work, which then counts)
        assert sorted(child.stdout.readline().strip() for _ in range(3)) == ["busy-0", "busy-1", "idle-0"]
        cpu = children.cpu_by_thread()["workers"]  # (shares of one core, all over the same wall time)
        assert {"busy", "idle", "python"} <= set(cpu) and not any(kind[-2:] in ("-0", "-1") for kind in cpu), cpu
        assert cpu["busy"] > 10 * cpu["idle"] and cpu["busy"] > 5 * cpu["python"]  # (two workers' 0.6 s, one kind)
        children.start_cpu_clock()  # a new start: what the workers did before counts no more
        assert children.cpu_by_thread()["workers"]["busy"] < 0.1 * cpu["busy"]
    finally:
        child.kill()
        child.wait()


def test_a_flights_helper_ends_only_once_the_orchestrator_and_the_radio_bridge_are_both_gone(bus):
    """``FlightWatch`` (the mocap bridge and the emulator that `swarm fly` starts): never while the
    radio bridge may be landing, never before both were seen, then after its grace."""
    import threading

    from swarm_common.bus import FlightWatch

    hub, other = bus
    keys = Keys("flight-watch")
    over = threading.Event()
    watch = FlightWatch(hub, keys, over.set, grace=0.5)
    try:
        orchestrator = other.liveliness().declare_token(keys.alive("orchestrator", "fly"))
        assert not over.wait(1.0)  # the radio bridge not yet seen: the flight is still starting
        radio = other.liveliness().declare_token(keys.alive("radio", "bridge"))
        assert wait_until(lambda: watch.seen == {"orchestrator", "radio"})
        orchestrator.undeclare()  # killed: the radio bridge lands every drone meanwhile
        assert not over.wait(1.5)
        radio.undeclare()  # every drone down, the radio bridge ended
        assert over.wait(5.0)
    finally:
        watch.close()
