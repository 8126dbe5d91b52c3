"""The wire contract's decoder: a typed, bounded record or a WireError, whatever arrives."""

from __future__ import annotations

import math
import random
import re

import msgpack
import numpy as np
import pytest

from swarm_common.wire import (
    MAX_INT, MESSAGES, NEARBY_STATE_ROW, Clock, Command, Event, LinkStats, MocapStatus, Nearby, PlanMsg, Pose, Setpoint, State, Telemetry,
    Keys, Sequencer, WireError, decode, drone_ids, encode, key_mismatch,
)

DRONES = {"cf1", "cf2", "cf3"}
GOOD = [
    State(drone="cf1", tick=3, t=0.3, pos=np.array([1.0, 2.0, 1.5]), vel=np.array([0.5, 0.0, 0.0])),
    PlanMsg(drone="cf2", tick=3, t0=0.3, dt=0.1, states=np.arange(126, dtype=float).reshape(21, 6)),
    Setpoint(drone="cf3", tick=3, t=0.3, acc=np.array([0.1, -0.2, 0.0])),
    Telemetry(drone="cf1", tick=3, solve_time=0.002, iterations=12, status=0, violation=0.0),
    Clock(tick=4, t=0.4, done=False, lost=["cf2"], unapplied=["cf2", "cf3"], slot=3),
    Command(target="cf2", command="land", pos=[1.0, 2.0]),
    Event(source="sim", what="controller-lost", drone="cf2", t=1.0),
    Pose(name="body1", frame=10, t=0.1, pos=np.array([0.0, 0.0, 0.1])),
    MocapStatus(frame_rate=100.0, frames=10, rejected=0, lost=["body2"]),
    LinkStats(drone="cf1", phase="flying", connected=True, sent=100, link_quality=98.0, latency_ms=4.0),
    Nearby(drone="cf1", tick=3, states=[
        State(drone="cf1", tick=3, t=0.3, pos=np.array([1.0, 2.0, 1.5]), vel=np.array([0.5, 0.0, 0.0]), seq=7),
        State(drone="cf2", tick=3, t=0.3, pos=np.array([1.5, 2.0, 1.5]), vel=np.zeros(3), seq=8)],
        plans=[PlanMsg(drone="cf2", tick=2, t0=0.2, dt=0.1, states=np.ones((21, 6)), seq=40, stamp=1.5)]),
]


def raw(msg) -> dict:
    return msgpack.unpackb(encode(msg), raw=False)


def same_body(got: dict, sent: dict) -> bool:
    """Field by field: numbers close, lists (a Nearby's plan headers: lists in a list) item by item."""
    def alike(a, b):
        if isinstance(b, list):
            return isinstance(a, list) and len(a) == len(b) and all(alike(x, y) for x, y in zip(a, b))
        return bool(np.isclose(a, b)) if isinstance(b, float) else a == b
    return got.keys() == sent.keys() and all(alike(got[name], value) for name, value in sent.items())


@pytest.mark.parametrize("msg", GOOD, ids=lambda m: m.kind)
def test_every_message_round_trips(msg):
    assert same_body(decode(encode(msg), type(msg), DRONES).body(), msg.body())


NEAR = raw(GOOD[-1])  # the Nearby message's map


def packed(values: list[float]) -> bytes:
    """A plan's states as the wire carries them."""
    return np.asarray(values, dtype="<f8").tobytes()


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
    (tampered("plan", states=packed([0.0] * 6) + b"\0"), "states: expected 6 x (P+1)"),
    (tampered("plan", states=b""), "states: expected 6 x (P+1)"),
    (tampered("plan", states=[0.0] * 12), "states: expected 6 x (P+1)"),  # a list of numbers: the old form
    (tampered("plan", states={"a": 1}), "states: expected 6 x (P+1)"),
    (tampered("plan", states=packed([1e300] * 12)), "beyond"),
    (tampered("plan", states=packed([float("nan")] + [0.0] * 5)), "not finite"),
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


def named(reason: str, name: str) -> bool:
    """The error names the field: ``name:`` or ``<kind>.name:``."""
    return re.search(rf"(^|[.\s]){re.escape(name)}:", reason) is not None


@pytest.mark.parametrize("msg", GOOD, ids=lambda m: m.kind)
def test_every_number_and_vector_field_is_checked_and_named_in_the_error(msg):
    """NaN in any float field, in any element of a vector or a plan's states, and -1 in any counter
    or tick: refused, and the error names the field (what a log reader needs to find the sender's bug)."""
    base = raw(msg)
    checked = 0
    for name, value in base.items():
        if name in ("v", "kind"):
            continue
        if isinstance(value, float):
            bad = float("nan")
        elif isinstance(value, int) and not isinstance(value, bool):
            bad = -1
        elif isinstance(value, list) and value and all(isinstance(v, float) for v in value):
            bad = [float("nan")] + value[1:]
        else:
            continue
        with pytest.raises(WireError) as err:
            decode(msgpack.packb({**base, name: bad}, use_bin_type=True), None, DRONES)
        assert named(str(err.value), name), (name, str(err.value))
        checked += 1
    assert checked >= 2  # the header's seq and stamp, at least


def test_a_plan_of_up_to_a_thousand_steps_is_taken_and_a_longer_one_refused():
    longest = tampered("plan", states=packed([0.5] * (6 * 1001)))
    assert decode(longest, PlanMsg, DRONES).states.shape == (1001, 6)
    with pytest.raises(WireError, match="P <= 1000"):
        decode(tampered("plan", states=packed([0.5] * (6 * 1002))), PlanMsg, DRONES)


def test_a_plan_arrives_bit_for_bit_as_computed_and_writable():
    """Its states travel as float64 bytes: the receiver's array equals the sender's exactly (a
    lockstep run over the bus equals the in-process flight), in the sender's row order."""
    states = np.random.default_rng(4).normal(size=(21, 6)) * 1e3
    back = decode(encode(PlanMsg(drone="cf2", tick=1, t0=0.1, dt=0.1, states=states)), PlanMsg, DRONES).states
    assert back.dtype == np.float64 and back.flags.writeable and back.tobytes() == states.tobytes()
    assert len(raw(PlanMsg(drone="cf2", states=states))["states"]) == 21 * 6 * 8


def test_bounds_are_inclusive_and_what_lies_past_them_is_refused():
    """Each bound as the contract states it: the value at the bound is taken, the next one is not."""
    assert decode(tampered("plan", dt=1e-3), PlanMsg, DRONES).dt == 1e-3
    assert decode(tampered("plan", dt=10.0), PlanMsg, DRONES).dt == 10.0
    with pytest.raises(WireError, match="dt: expected a finite number in"):
        decode(tampered("plan", dt=10.000001), PlanMsg, DRONES)
    assert decode(tampered("state", pos=[1e6, -1e6, 0.0]), State, DRONES).pos[0] == 1e6
    with pytest.raises(WireError, match="pos: not finite or beyond"):
        decode(tampered("state", pos=[1.000001e6, 0.0, 0.0]), State, DRONES)
    row = NEAR["states"][:NEARBY_STATE_ROW]
    many = [f"d{i}" for i in range(256)]
    assert len(decode(tampered("nearby", drone="d0", drones=many, states=row * 256, plans=[], plan_states=b""),
                      Nearby, None).states) == 256
    with pytest.raises(WireError, match="nearby.drones: expected a list of at most 256 drone ids"):
        decode(tampered("nearby", drone="d0", drones=many + ["d256"], states=row * 257, plans=[], plan_states=b""),
               Nearby, None)


def test_an_error_quotes_a_bad_value_short():
    with pytest.raises(WireError) as err:
        decode(tampered("cmd", command="x" * 900), Command, DRONES)
    assert "command 'xxx" in str(err.value) and "..." in str(err.value) and len(str(err.value)) < 200
    with pytest.raises(WireError) as err:
        decode(tampered("state", v=[1] * 1000), State, DRONES)
    assert "schema version <list>, expected" in str(err.value)
    with pytest.raises(WireError) as err:
        decode(tampered("state", v=None), State, DRONES)
    assert "schema version None, expected" in str(err.value)
    with pytest.raises(WireError) as err:
        decode(tampered("plan", dt=99.5), PlanMsg, DRONES)
    assert "got 99.5" in str(err.value)


@pytest.mark.parametrize("swarm_id", ["", "a/b", "a*", "x$", "h#", "q?"])
def test_a_swarm_id_that_would_break_the_key_space_is_refused(swarm_id):
    with pytest.raises(ValueError, match="invalid swarm id"):
        Keys(swarm_id)


def test_each_message_belongs_on_its_key_and_nowhere_else():
    """The key scheme (docs/wire.md): a message whose drone, target or body is not its key's is refused."""
    keys = Keys("s1")
    assert [keys.plan("cf2"), keys.setpoint("cf3"), keys.telemetry("cf1"), keys.cmd("all"), keys.alive("controller", "cf1")] \
        == ["swarm/s1/plan/cf2", "swarm/s1/setpoint/cf3", "swarm/s1/telemetry/cf1", "swarm/s1/cmd/all",
            "swarm/s1/alive/controller/cf1"]
    assert keys.alive() == "swarm/s1/alive/*/*" and keys.all() == "swarm/s1/**"
    state, plan, setpoint, telemetry, clock, command = GOOD[:6]
    assert key_mismatch(state, keys.state_of(state)) is None and keys.state_of(state) == "swarm/s1/state/c1_2/cf1"
    assert key_mismatch(state, keys.state("cf1", "c0_0")) == "state for c1_2/cf1 on key swarm/s1/state/c0_0/cf1"
    assert key_mismatch(plan, keys.plan("cf2")) is None
    assert key_mismatch(plan, keys.plan("cf1")) == "plan for cf2 on key swarm/s1/plan/cf1"
    assert key_mismatch(setpoint, keys.setpoint("cf1")) and key_mismatch(telemetry, keys.telemetry("cf2"))
    assert key_mismatch(command, keys.cmd("cf2")) is None and key_mismatch(command, keys.cmd("all"))
    assert key_mismatch(clock, "anything/at/all") is None  # the clock has one key, with no drone in it
    assert keys.nearby("cf1") == "swarm/s1/nearby/cf1" and key_mismatch(GOOD[-1], keys.nearby("cf1")) is None
    assert key_mismatch(GOOD[-1], keys.nearby("cf2")) == "nearby for cf1 on key swarm/s1/nearby/cf2"


def test_drone_ids_and_sequence_numbers():
    assert drone_ids(3) == ["cf1", "cf2", "cf3"] and drone_ids(0) == []
    seq = Sequencer()
    first, second = seq.stamp(Setpoint(drone="cf1", acc=np.zeros(3))), seq.stamp(Setpoint(drone="cf1", acc=np.zeros(3)))
    assert (first.seq, second.seq) == (1, 2) and 1.7e9 < first.stamp <= second.stamp


@pytest.mark.parametrize("payload, text", [
    (b"\xc1\xff garbage", "not msgpack: FormatError"),
    (msgpack.packb([1, 2, 3]), "payload is not a map"),
    (tampered("state", kind="nosuch"), "unexpected message kind 'nosuch'"),
    (tampered("state", kind=[1]), "unexpected message kind <list>"),
    (b"\x91" * 100_000 + b"\x00", "not msgpack: StackError"),  # nested past msgpack's own limit
    (tampered("cmd", command="selfdestruct"),
     "command 'selfdestruct': must be one of takeoff, start, land, stop, emergency, resume, writeoff"),
    (tampered("cmd", pos=[1.0]), "cmd.pos: expected [] or [x, y]"),
    (tampered("cmd", pos=[True, 0.0]), "cmd.pos: expected a finite number in [-1e+06, 1e+06], got True"),
    (tampered("cmd", pos=["x", 0.0]), "cmd.pos: expected a finite number in [-1e+06, 1e+06], got 'x'"),
    (tampered("pose", name=""), "pose: empty rigid-body name"),
    (tampered("mocap", lost=[1, 2]), "mocap.lost: expected a list of body names"),
    (tampered("nearby", drones=[], states=b""), "nearby.states: the first state must be the drone's own"),
    (tampered("nearby", drone="cf2"), "nearby.states: the first state must be the drone's own"),
    (tampered("nearby", drones=["cf1", "cf1"]), "nearby.states: a drone twice"),
    (tampered("nearby", drones=["cf1", 2]), "nearby.drones: a drone id is a string of at most 1024 characters"),
    (tampered("nearby", drones=["cf1", "x" * 1025]), "nearby.drones: a drone id is a string of at most 1024 characters"),
    (tampered("nearby", states=NEAR["states"][:-1]),
     "nearby.states: expected 7 little-endian float64 (t, p, v) per drone, as bytes"),
    (tampered("nearby", states=[0.3, 1.0, 2.0, 1.5, 0.5, 0.0, 0.0] * 2),  # a list of numbers: wrong type
     "nearby.states: wrong type list"),
    (tampered("nearby", states=packed([0.3, 1.0, 2.0, float("nan"), 0.5, 0.0, 0.0] * 2)),
     "nearby.states: not finite or beyond 1e+06 (t: 1e+12)"),
    (tampered("nearby", states=packed([0.3, 1.0, 2.0, 1.5, 0.5, 0.0, 2e6] * 2)),
     "nearby.states: not finite or beyond 1e+06 (t: 1e+12)"),
    (tampered("nearby", states=packed([float("inf"), 1.0, 2.0, 1.5, 0.5, 0.0, 0.0] * 2)),
     "nearby.states: not finite or beyond 1e+06 (t: 1e+12)"),
    (tampered("nearby", plans=[{"drone": "cf2", "tick": 2}]),  # the old form, a map per plan
     "nearby.plans: expected a list of at most 256 lists (drone, tick, t0, dt, rows)"),
    (tampered("nearby", plans=[["cf2", True, 0.2, 0.1, 21]]),
     "nearby.plans: a header's types are not (str, int, number, number, int)"),
    (tampered("nearby", plans=[["cf1", 2, 0.2, 0.1, 21]]),
     "nearby.plans: a drone twice, its own, or one whose state is not in it"),
    (tampered("nearby", plans=[["cf3", 2, 0.2, 0.1, 21]]),
     "nearby.plans: a drone twice, its own, or one whose state is not in it"),
    (tampered("nearby", plans=[["cf2", 3, 0.2, 0.1, 21]]), "nearby.plans: a plan not older than the states"),
    *((tampered("nearby", plans=[header]), "nearby.plans: a header beyond its bounds (tick 0..2147483647, t0 finite, "
                                           "dt 0.001..10 s, 1..1001 rows)")
      for header in (["cf2", 2, 0.2, 0.0, 21], ["cf2", 2, 0.2, 10.5, 21], ["cf2", -1, 0.2, 0.1, 21],
                     ["cf2", 2, float("nan"), 0.1, 21], ["cf2", 2, 0.2, 0.1, 0], ["cf2", 2, 0.2, 0.1, 1002])),
    (tampered("nearby", plans=[["cf2", 2, 0.2, 0.1, 20]]),
     "nearby.plan_states: expected the plans' rows (6 little-endian float64 each), as bytes"),
    (tampered("nearby", plan_states=packed([float("nan")] * 126)), "nearby.plan_states: not finite or beyond 1e+06"),
    (tampered("nearby", plans=[], plan_states=packed([0.0] * 6)),
     "nearby.plan_states: expected the plans' rows (6 little-endian float64 each), as bytes"),
    (tampered("nearby", drones=["cf1", "cf9"], plans=[], plan_states=b""), "nearby.states: an unknown drone id"),
    (tampered("clock", lost=["cf9"]), "clock.lost: an unknown drone id"),
    (tampered("clock", unapplied=["cf9"]), "clock.unapplied: an unknown drone id"),
    (tampered("plan", states=[0.0] * 7), "states: expected 6 x (P+1) little-endian float64 as bytes, P <= 1000"),
    (tampered("telemetry", host="bad host!"),
     "telemetry.host 'bad host!': a host name is letters, digits, '.', '_' and '-', at most 64"),
])
def test_each_refusal_says_exactly_why(payload, text):
    """The text a receiver logs is the whole reason, naming the field and quoting the value."""
    with pytest.raises(WireError) as err:
        decode(payload, None, DRONES)
    assert str(err.value) == text


def test_list_text_counter_and_status_bounds_are_inclusive():
    """At each bound the message is taken; one past it, refused, naming the field."""
    names = [f"d{i}" for i in range(256)]
    clock = decode(tampered("clock", lost=names, unapplied=names), Clock, None)
    assert clock.lost == names and clock.unapplied == names
    for name in ("lost", "unapplied"):
        with pytest.raises(WireError, match=f"^clock.{name}: expected a list of drone ids$"):
            decode(tampered("clock", **{name: names + ["d256"]}), Clock, None)
        assert decode(tampered("clock", **{name: ["d" * 64]}), Clock, None)
        with pytest.raises(WireError, match=f"^clock.{name}: expected a list of drone ids$"):
            decode(tampered("clock", **{name: ["d" * 65]}), Clock, None)
    assert decode(tampered("mocap", lost=names), MocapStatus).lost == names
    with pytest.raises(WireError, match="^mocap.lost: expected a list of body names$"):
        decode(tampered("mocap", lost=names + ["b"]), MocapStatus)
    assert decode(tampered("mocap", lost=["b" * 1024]), MocapStatus).lost == ["b" * 1024]
    with pytest.raises(WireError, match="^mocap.lost: expected a list of body names$"):
        decode(tampered("mocap", lost=["b" * 1025]), MocapStatus)
    assert decode(tampered("telemetry", status=3), Telemetry, DRONES).status == 3
    with pytest.raises(WireError, match="^telemetry.status 4: solve status codes are 0..3$"):
        decode(tampered("telemetry", status=4), Telemetry, DRONES)
    assert decode(tampered("telemetry", received=MAX_INT), Telemetry, DRONES).received == MAX_INT
    with pytest.raises(WireError, match=rf"^telemetry.received: {MAX_INT + 1} outside \[0, {MAX_INT}\]$"):
        decode(tampered("telemetry", received=MAX_INT + 1), Telemetry, DRONES)
    assert decode(tampered("event", what="x" * 1024), Event).what == "x" * 1024
    with pytest.raises(WireError, match="^event.what: longer than 1024 characters$"):
        decode(tampered("event", what="x" * 1025), Event)


def test_a_clock_names_its_slot_of_the_period_within_the_most_a_scenario_has():
    from swarm_common.wire import MAX_PHASES

    assert decode(encode(Clock(tick=4, slot=MAX_PHASES - 1)), Clock).slot == MAX_PHASES - 1
    for bad in (MAX_PHASES, -1, 1.5):
        with pytest.raises(WireError, match="slot"):
            decode(encode(Clock(tick=4, slot=bad)), Clock)


def test_a_host_name_is_kept_and_vectors_arrive_as_floats():
    assert decode(tampered("telemetry", host="lab-pc.local_2"), Telemetry, DRONES).host == "lab-pc.local_2"
    state = decode(tampered("state", pos=[1, 2, 3], vel=[0, 0, 1]), State, DRONES)
    assert state.pos.dtype == np.float64 and state.vel.dtype == np.float64 and state.pos.tolist() == [1.0, 2.0, 3.0]
    mixed = decode(tampered("state", pos=[1, 0.5, 3], vel=[0.0, 0, 1]), State, DRONES)  # ints and floats in one
    assert mixed.pos.tolist() == [1.0, 0.5, 3.0] and mixed.vel.tolist() == [0.0, 0.0, 1.0]
    with pytest.raises(WireError, match="^pos: expected a list of 3 numbers$"):
        decode(tampered("state", pos=[1, True, 3]), State, DRONES)  # a bool is no number here
    plan = decode(tampered("plan", states=packed(list(range(12)))), PlanMsg, DRONES)
    assert plan.states.dtype == np.float64 and plan.states.shape == (2, 6) and plan.states[1, 0] == 6.0
    assert isinstance(decode(tampered("state", t=2), State, DRONES).t, float)


def test_every_key_without_arguments_is_the_wildcard_over_its_kind():
    keys = Keys("Lab7")
    assert [keys.state(), keys.plan(), keys.setpoint(), keys.telemetry(), keys.cmd(), keys.event(), keys.mocap(),
            keys.link(), keys.clock(), keys.mocap_status(), keys.nearby()] == [
        "swarm/Lab7/state/*/*", "swarm/Lab7/plan/*", "swarm/Lab7/setpoint/*", "swarm/Lab7/telemetry/*",
        "swarm/Lab7/cmd/*", "swarm/Lab7/event/*", "swarm/Lab7/mocap/*", "swarm/Lab7/link/*", "swarm/Lab7/clock",
        "swarm/Lab7/mocap-status", "swarm/Lab7/nearby/*"]
    assert Keys("X").state(cell="c0_0") == "swarm/X/state/c0_0/*" and Keys("X").state("cf1") == "swarm/X/state/*/cf1"


@pytest.mark.parametrize("size", [0.5, 1.0, 2.0])
def test_cells_follow_the_cell_size(monkeypatch, size):
    """Cell keys, for other cell sizes than the shipped 1 m too."""
    import swarm_common.wire as wire

    monkeypatch.setattr(wire, "CELL_SIZE", size)
    assert wire.cell_of([3.0, -1.0, 1.0]) == f"c{math.floor(3.0 / size)}_{math.floor(-1.0 / size)}"
    assert wire.cell_of([size / 2, size / 2, 1.0]) == "c0_0" and wire.cell_of([size, 0.0, 0.0]) == "c1_0"  # half-open


def test_a_nearby_message_arrives_bit_for_bit_with_its_parts_in_order():
    """Packed as blocks (states: t, p, v rows; plans: headers and one block of rows), a Nearby's
    states and plans come back exactly as sent, in the sender's order, writable, each part stamped
    with the message's seq and stamp; a state's tick is the message's."""
    rng = np.random.default_rng(7)
    states = [State(drone=d, tick=9, t=0.9 + 1e-9 * i, pos=rng.normal(size=3) * 100, vel=rng.normal(size=3))
              for i, d in enumerate(["cf3", "cf1", "cf2"])]
    plans = [PlanMsg(drone="cf2", tick=8, t0=0.8, dt=0.1, states=rng.normal(size=(21, 6))),
             PlanMsg(drone="cf1", tick=5, t0=0.5, dt=0.05, states=rng.normal(size=(3, 6)))]
    sent = Nearby(drone="cf3", tick=9, radius=1.5, states=states, plans=plans, seq=12, stamp=1.8e9)
    got = decode(encode(sent), Nearby, DRONES)
    assert [m.drone for m in got.states] == ["cf3", "cf1", "cf2"] and [m.drone for m in got.plans] == ["cf2", "cf1"]
    for back, orig in zip(got.states, states):
        assert (back.tick, back.t, back.seq, back.stamp) == (9, orig.t, 12, 1.8e9)
        assert back.pos.tobytes() == orig.pos.tobytes() and back.vel.tobytes() == orig.vel.tobytes()
    for back, orig in zip(got.plans, plans):
        assert (back.tick, back.t0, back.dt, back.seq) == (orig.tick, orig.t0, orig.dt, 12)
        assert back.states.tobytes() == orig.states.tobytes() and back.states.flags.writeable
    assert got.states[0].pos.flags.writeable and len(raw(sent)["plan_states"]) == 24 * 6 * 8
