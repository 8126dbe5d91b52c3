"""The wire contract's decoder: a typed, bounded record or a WireError, whatever arrives."""

from __future__ import annotations

import random

import msgpack
import numpy as np
import pytest

from swarm_common.wire import (
    MAX_INT, MESSAGES, Clock, Command, Event, LinkStats, MocapStatus, PlanMsg, Pose, Setpoint, State, Telemetry,
    WireError, decode, encode,
)

DRONES = {"cf1", "cf2", "cf3"}
GOOD = [
    State(drone="cf1", tick=3, t=0.3, pos=np.array([1.0, 2.0, 1.5]), vel=np.array([0.5, 0.0, 0.0])),
    PlanMsg(drone="cf2", tick=3, t0=0.3, dt=0.1, states=np.arange(126, dtype=float).reshape(21, 6)),
    Setpoint(drone="cf3", tick=3, t=0.3, acc=np.array([0.1, -0.2, 0.0])),
    Telemetry(drone="cf1", tick=3, solve_time=0.002, iterations=12, status=0, violation=0.0),
    Clock(tick=4, t=0.4, done=False, lost=["cf2"], unapplied=["cf2", "cf3"]),
    Command(target="cf2", command="land", pos=[1.0, 2.0]),
    Event(source="sim", what="controller-lost", drone="cf2", t=1.0),
    Pose(name="body1", frame=10, t=0.1, pos=np.array([0.0, 0.0, 0.1])),
    MocapStatus(frame_rate=100.0, frames=10, rejected=0, lost=["body2"]),
    LinkStats(drone="cf1", phase="flying", connected=True, sent=100, link_quality=98.0, latency_ms=4.0),
]


def raw(msg) -> dict:
    return msgpack.unpackb(encode(msg), raw=False)


@pytest.mark.parametrize("msg", GOOD, ids=lambda m: m.kind)
def test_every_message_round_trips(msg):
    back = decode(encode(msg), type(msg), DRONES)
    for name, value in msg.body().items():
        got = back.body()[name]
        assert np.allclose(got, value) if isinstance(value, list) and value and not isinstance(value[0], str) \
            else got == value


def tampered(which: str, **changes) -> bytes:
    data = raw(next(m for m in GOOD if m.kind == which))
    data.update(changes)
    return msgpack.packb(data, use_bin_type=True)


@pytest.mark.parametrize("payload, reason", [
    (b"\xc1\xff garbage", "not msgpack"),
    (msgpack.packb([1, 2, 3]), "not a map"),
    (tampered("state", v=99), "schema version"),
    (tampered("state", kind="nosuch"), "unexpected message kind"),
    (tampered("state", pos={"x": 1.0}), "pos: expected a list of 3 numbers"),
    (tampered("state", pos=[[1.0, 2.0], [3.0]]), "pos: expected a list of 3 numbers"),
    (tampered("state", pos=[1.0, 2.0]), "pos: expected a list of 3 numbers"),
    (tampered("state", pos=[1.0, "2", 3.0]), "pos: expected a list of 3 numbers"),
    (tampered("state", pos=[1e308, 0.0, 0.0]), "beyond"),
    (tampered("state", vel=[float("nan"), 0.0, 0.0]), "not finite"),
    (tampered("state", tick=-1), "outside [0"),
    (tampered("state", tick=2**63 - 1), "outside [0"),
    (tampered("state", tick=True), "wrong type bool"),
    (tampered("state", t=float("inf")), "expected a finite number"),
    (tampered("state", drone="cf9"), "unknown drone id"),
    (tampered("telemetry", iterations=2**63 - 1), "outside [0"),
    (tampered("telemetry", status=200), "solve status codes are 0..3"),
    (tampered("state", v=True), "schema version"),
    (tampered("mocap", lost=["b"] * 1000), "list of body names"),
    (tampered("cmd", pos=[1e9, 0.0]), "cmd.pos"),
    (tampered("telemetry", solve_time="fast"), "wrong type str"),
    (tampered("plan", dt=0.0), "dt: expected a finite number in [0.001, 10]"),
    (tampered("plan", dt=1e-300), "dt: expected a finite number in [0.001, 10]"),
    (tampered("plan", states=[0.0] * 7), "states: expected a flat list"),
    (tampered("plan", states=[]), "states: expected a flat list"),
    (tampered("plan", states={"a": 1}), "states: expected a flat list"),
    (tampered("plan", states=[1e300] * 12), "beyond"),
    (tampered("cmd", command="selfdestruct"), "must be one of"),
    (tampered("cmd", pos=[1.0]), "cmd.pos"),
    (tampered("event", what="x" * 5000), "longer than"),
    (tampered("pose", name=""), "empty rigid-body name"),
    (tampered("mocap", lost=[1, 2]), "list of body names"),
    (tampered("clock", lost="cf2"), "clock.lost: wrong type str"),
    (tampered("clock", lost=["all"]), "clock.lost: expected a list of drone ids"),
    (tampered("clock", lost=["cf9"]), "clock.lost: an unknown drone id"),
    (tampered("clock", unapplied=[3]), "clock.unapplied: expected a list of drone ids"),
])
def test_each_rejection_is_a_wire_error_with_its_reason(payload, reason):
    with pytest.raises(WireError) as err:
        decode(payload, None, DRONES)
    assert reason in str(err.value)


def test_missing_fields_and_the_wrong_kind_are_refused():
    data = raw(GOOD[0])
    del data["pos"]
    with pytest.raises(WireError, match="missing field 'pos'"):
        decode(msgpack.packb(data), State)
    with pytest.raises(WireError, match="unexpected message kind"):
        decode(encode(GOOD[2]), State)


def mutate(value, rng: random.Random):
    choices = [None, True, -1, 0, MAX_INT + 1, 2**63 - 1, -2**63, 1e308, float("nan"), "", "x" * 2000, [], [1.0],
               [1.0, 2.0, 3.0], [[1.0]], {"a": 1}, b"\x00" * 8, [None] * 3, ["a", "b", "c"]]
    if isinstance(value, list) and value and rng.random() < 0.5:
        out = list(value)
        out[rng.randrange(len(out))] = rng.choice(choices)
        return out
    return rng.choice(choices)


def test_fuzz_any_field_any_value_gives_a_record_or_a_wire_error():
    """Bounded: 4,000 mutations of valid messages, one or two fields each."""
    rng = random.Random(7)
    accepted = 0
    for i in range(4000):
        base = raw(GOOD[i % len(GOOD)])
        for name in rng.sample(sorted(base), k=rng.choice((1, 2))):
            base[name] = mutate(base[name], rng)
        try:
            msg = decode(msgpack.packb(base, use_bin_type=True), None, DRONES)
        except WireError:
            continue
        accepted += 1
        assert type(msg) in MESSAGES.values()
        for value in msg.body().values():
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                assert abs(value) <= 1e12
    assert 0 < accepted < 4000  # both outcomes were exercised


def test_nesting_past_the_recursion_limit_is_a_wire_error():
    deep = [0]
    for _ in range(1010):
        deep = [deep]
    for field in ("v", "kind"):
        data = raw(GOOD[0])
        data[field] = deep
        with pytest.raises(WireError):
            decode(msgpack.packb(data), State)
