"""Property tests: whatever bytes or values arrive, the decoder gives a typed, bounded record or a
WireError, and the scenario loader a Scenario or a ConfigError; never another exception.

The examples are derandomized (the same ones on every run, so CI is reproducible); explore
further with ``HYPOTHESIS_PROFILE=explore`` (ten times the examples, fresh ones each run).
"""

from __future__ import annotations

import math
import os
import typing
from dataclasses import fields
from typing import Any

import msgpack
import numpy as np
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarm_common.scenario import ConfigError, Scenario, load_scenario, scenario_from_toml, tomllib
from swarm_common.schema import to_plain
from swarm_common.wire import MAX_INT, MAX_SCALAR, MAX_VECTOR, MESSAGES, Message, Nearby, PlanMsg, WireError, decode, encode

settings.register_profile("ci", max_examples=150, derandomize=True, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("explore", max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

DRONES = {"cf1", "cf2", "cf3"}

# Values msgpack can carry, nested: what a hostile or broken sender can put in any field.
SCALARS = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-2**63, max_value=2**64 - 1),  # msgpack's range
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=40), st.binary(max_size=40),
    st.sampled_from([0, 1, -1, MAX_INT, MAX_INT + 1, 0.1, 1e6, 1e6 + 1, -1e12, 1e13, "cf1", "cf9", "", "all"]),
)
VALUES = st.recursive(
    SCALARS,
    lambda inner: st.one_of(st.lists(inner, max_size=8),
                            st.dictionaries(st.text(max_size=10), inner, max_size=5)),
    max_leaves=40,
)
# Well-shaped values: vectors of the sizes the messages use, so checks past the type test run.
VECTORS = st.one_of(*(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=n, max_size=n)
                      for n in (2, 3, 6)),
                    st.lists(st.lists(st.floats(min_value=-2e6, max_value=2e6), min_size=6, max_size=6),
                             min_size=0, max_size=25))
# Numbers just past each bound the decoder applies (and at it), drawn as often as everything else.
BOUNDS = st.sampled_from([-1, 0, MAX_INT, MAX_INT + 1, 2**63 - 1, -2**63, -MAX_SCALAR, MAX_SCALAR, 1.01 * MAX_SCALAR,
                          -1.01 * MAX_SCALAR, MAX_VECTOR, 1.01 * MAX_VECTOR, -1.01 * MAX_VECTOR, math.nan, math.inf])
BOUND_VECTORS = st.one_of(*(st.lists(st.one_of(BOUNDS, st.just(0.0)), min_size=n, max_size=n) for n in (3, 6)))
# A plan's states are float64 bytes: well-shaped ones (rows of 6) holding edge values, and any bytes.
PACKED = st.one_of(st.lists(st.one_of(BOUNDS, st.floats(), st.just(0.0)), min_size=6, max_size=30).map(
    lambda v: np.asarray(v[:len(v) // 6 * 6], dtype="<f8").tobytes()), st.binary(max_size=200))
FIELD_VALUES = st.one_of(BOUNDS, BOUND_VECTORS, VALUES, VECTORS, PACKED)


def good_message(kind: str) -> dict[str, Any]:
    """A valid message of this kind, as its raw map (from tests/test_wire.py's examples)."""
    from test_wire import GOOD
    msg = next(m for m in GOOD if m.kind == kind)
    return msgpack.unpackb(encode(msg), raw=False)


def check_record(msg: Message) -> None:
    """What a receiver may believe of any decoded message: typed, finite, bounded."""
    assert isinstance(msg, tuple(MESSAGES.values()))
    for inner in (*msg.states, *msg.plans) if isinstance(msg, Nearby) else ():
        check_record(inner)  # what a Nearby relays passes as if it had come alone
    if isinstance(msg, PlanMsg):  # its states came as bytes: a float array, finite, bounded
        assert msg.states.dtype == np.float64 and msg.states.shape[1] == 6
        assert np.isfinite(msg.states).all() and np.abs(msg.states).max() <= MAX_VECTOR
    for name, value in msg.body().items():
        if isinstance(value, bool) or value is None or isinstance(msg, Nearby) and name in ("states", "plans"):
            continue
        if isinstance(value, int):
            assert 0 <= value <= MAX_INT, name
        elif isinstance(value, float):
            assert math.isfinite(value) and abs(value) <= MAX_SCALAR, name
        elif isinstance(value, list) and value and not isinstance(value[0], str):
            arr = np.asarray(value, dtype=float)
            assert np.isfinite(arr).all() and np.abs(arr).max() <= MAX_VECTOR, name
    back = decode(encode(msg), type(msg), None)  # what was accepted re-encodes to itself
    assert encode(back) == encode(msg)


def decodes_or_refuses(payload: bytes, drones: set[str] | None = DRONES) -> Message | None:
    try:
        msg = decode(payload, None, drones)
    except WireError as exc:
        assert str(exc)  # a reason, always
        return None
    check_record(msg)
    return msg


@given(st.binary(max_size=300))
def test_any_bytes_decode_to_a_record_or_a_wire_error(payload):
    decodes_or_refuses(payload)


@given(VALUES)
def test_any_msgpack_value_decodes_to_a_record_or_a_wire_error(value):
    decodes_or_refuses(msgpack.packb(value, use_bin_type=True))


@given(st.sampled_from(sorted(MESSAGES)), st.data())
def test_a_valid_message_with_one_field_replaced_is_checked_not_trusted(kind, data):
    raw = good_message(kind)
    name = data.draw(st.sampled_from(sorted(raw)), label="field")
    raw[name] = data.draw(FIELD_VALUES, label="value")
    msg = decodes_or_refuses(msgpack.packb(raw, use_bin_type=True))
    if msg is not None and name not in ("v", "kind"):
        assert msg.kind == kind


NUMERIC_FIELDS = sorted((kind, f.name) for kind, cls in MESSAGES.items() for f in fields(cls)
                        if typing.get_type_hints(cls)[f.name] in (int, float))


@given(st.sampled_from(NUMERIC_FIELDS), st.one_of(BOUNDS, st.floats(), st.integers(-2**63, 2**64 - 1)))
def test_a_number_past_its_bound_in_any_numeric_field_is_refused(kind_field, value):
    kind, name = kind_field
    raw = good_message(kind)
    raw[name] = value
    decodes_or_refuses(msgpack.packb(raw, use_bin_type=True))


@given(st.sampled_from(sorted(MESSAGES)), st.dictionaries(st.text(max_size=12), VALUES, max_size=4),
       st.sets(st.sampled_from(["seq", "stamp", "drone", "tick", "t", "pos", "vel"]), max_size=2))
def test_extra_or_missing_fields_never_raise_anything_but_a_wire_error(kind, extra, dropped):
    raw = good_message(kind)
    for name in dropped:
        raw.pop(name, None)
    raw.update({k: v for k, v in extra.items() if k not in ("v", "kind")})
    decodes_or_refuses(msgpack.packb(raw, use_bin_type=True))


# The scenario validator: a shipped scenario's tree with one entry replaced, added or removed.
BASE = to_plain(load_scenario("forest-a"))
TOML_SCALARS = st.one_of(
    st.booleans(), st.integers(min_value=-2**63, max_value=2**63 - 1), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20), st.sampled_from([0, -1, 0.0, -0.5, 1e-9, 1e9, 50, 51, 1000, "fatrop", "ipopt", "nosuch"]),
)
TOML_VALUES = st.recursive(
    TOML_SCALARS,
    lambda inner: st.one_of(st.lists(inner, max_size=5), st.dictionaries(st.text(min_size=1, max_size=8), inner,
                                                                           max_size=3)),
    max_leaves=12,
)
# Numbers at the edges most validators forget, drawn as often as everything else together.
EDGES = st.sampled_from([math.nan, math.inf, -math.inf, 0, 0.0, -0.0, -1, -1e-12, 1e-300, 1e300, 2**63 - 1, 0.5, 3])
REPLACEMENTS = st.one_of(EDGES, TOML_VALUES)
PATHS = [(table, key) for table, body in BASE.items() if isinstance(body, dict) for key in body] \
    + [(key, None) for key, body in BASE.items() if not isinstance(body, dict)]


def numbers(tree: Any) -> list[float]:
    if isinstance(tree, dict):
        return [x for v in tree.values() for x in numbers(v)]
    if isinstance(tree, (list, tuple)):
        return [x for v in tree for x in numbers(v)]
    return [tree] if isinstance(tree, (int, float)) and not isinstance(tree, bool) else []


def loads_or_refuses(text: str) -> Scenario | str:
    """The scenario, or the ConfigError's text (which must name its origin)."""
    try:
        scenario = scenario_from_toml(text, "<property>")
    except ConfigError as exc:
        assert str(exc).startswith("<property>: ")
        return str(exc)
    assert isinstance(scenario, Scenario)
    plain = to_plain(scenario)
    assert all(math.isfinite(x) for x in numbers(plain))  # no NaN or infinity gets in
    assert scenario_from_toml(tomli_w.dumps(plain)) == scenario  # what was accepted writes and reads back
    return scenario


@given(st.sampled_from(PATHS), REPLACEMENTS, st.booleans())
def test_a_scenario_with_one_entry_replaced_or_removed_loads_or_says_why(path, value, remove):
    tree = tomllib.loads(tomli_w.dumps(BASE))
    table, key = path
    where = tree[table] if key is not None else tree
    name = key if key is not None else table
    if remove:
        where.pop(name)
    else:
        where[name] = value
    loads_or_refuses(tomli_w.dumps(tree))


@given(st.sampled_from(sorted(t for t, b in BASE.items() if isinstance(b, dict)) + ["nosuch"]),
       st.text(min_size=1, max_size=12), TOML_VALUES)
def test_a_scenario_with_an_unknown_entry_is_refused_by_name(table, key, value):
    tree = tomllib.loads(tomli_w.dumps(BASE))
    if key in tree.get(table, {}):
        return
    tree.setdefault(table, {})[key] = value
    error = loads_or_refuses(tomli_w.dumps(tree))
    assert isinstance(error, str) and "unknown key" in error and (key if table in BASE else table) in error


@given(st.text(max_size=200))
def test_any_text_loads_as_a_scenario_or_a_config_error(text):
    loads_or_refuses(text)
