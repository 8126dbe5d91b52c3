"""`swarm radio stop` from another terminal: it reports every drone the bridge drives, and fails
loudly for one that did not acknowledge (a real Zenoh session stands in for the bridge's side)."""

import threading

import pytest

from radio_bridge.cli import send_command
from swarm_common.bus import BadMessages, BusConfig, free_port, open_session, subscribe
from swarm_common.wire import Command, Event, Keys, LinkStats, Sequencer, encode

pytestmark = pytest.mark.slow  # a Zenoh hub and a client session, a few seconds


@pytest.mark.parametrize("answering", [["cf1", "cf2", "cf3"], ["cf1", "cf2"]], ids=["all", "one-silent"])
def test_the_emergency_stop_names_every_driven_drone_and_fails_for_a_silent_one(answering, capsys):
    port, keys, seq = free_port(), Keys("stop-cli"), Sequencer()
    hub = open_session(BusConfig(hub_port=port, is_hub=True))
    stopping = threading.Event()

    def stats_rounds():  # as the bridge does: every drone's statistics, once per round
        while not stopping.wait(0.3):
            for d in ("cf1", "cf2", "cf3"):
                hub.put(keys.link(d), encode(seq.stamp(LinkStats(drone=d, phase="flying", connected=True))))

    def on_cmd(msg: Command, key: str) -> None:
        if msg.command == "emergency":
            for d in answering:
                hub.put(keys.event("radio"), encode(seq.stamp(Event(source="radio", what="stopped: emergency stop",
                                                                     drone=d, t=1.0))))

    sub = subscribe(hub, keys.cmd("**"), Command, on_cmd, BadMessages("test"))
    rounds = threading.Thread(target=stats_rounds, daemon=True)
    rounds.start()
    try:
        code = send_command(BusConfig(hub_port=port), "stop-cli", "stop", "all", timeout=4.0)
    finally:
        stopping.set()
        rounds.join(5.0)
        sub.undeclare()
        hub.close()
    out, err = capsys.readouterr()
    assert [line.split(":")[0].strip() for line in out.splitlines()] == answering
    if len(answering) == 3:
        assert code == 0 and err == ""
    else:
        assert code == 1 and "cf3: no acknowledgement within 4 s" in err
