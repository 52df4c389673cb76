"""The typed messages: exact round trips, RFC 8259 numbers, validation, one schema per type."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from testudo.logformat import names
from testudo.logformat.mcap_log import schema_for
from testudo.logformat.names import message_type
from testudo.model.errors import InvalidMessageError, MalformedMessageError
from testudo.model.messages import (
    Applied,
    AttackCommand,
    ClockCommand,
    Inbox,
    Pace,
    Packet,
    ProxyStep,
    SetAttack,
    SetMode,
    State,
    StopAll,
    decode,
    encode,
    json_schema,
    json_text,
    vector,
)

FINITE = st.floats(allow_nan=False, allow_infinity=False, width=64)
ANY = st.floats(allow_nan=True, allow_infinity=True, width=64)
STEPS = st.integers(min_value=0, max_value=10**9)


@settings(max_examples=400, derandomize=True)
@given(STEPS, st.integers(0, 1000), st.lists(FINITE, min_size=1, max_size=4), st.lists(FINITE))
def test_a_packet_round_trips_bit_for_bit(step, sender, x_hat, u_prev) -> None:
    p = Packet(step, sender, x_hat, u_prev)
    got = decode(encode(p), Packet)
    assert got == p
    # every float64 comes back as the same bits, not merely close
    assert [v.hex() for v in got.x_hat] == [v.hex() for v in x_hat]
    # and the text is plain JSON that any reader parses to the same numbers
    assert json.loads(encode(p))["x_hat"] == x_hat


@settings(max_examples=200, derandomize=True)
@given(st.lists(ANY, min_size=1, max_size=4))
def test_non_finite_numbers_are_null_and_read_back_as_nan(values) -> None:
    s = State(3, 1, values, values, values, values)
    text = encode(s)
    assert b"NaN" not in text and b"Infinity" not in text  # RFC 8259 has neither
    back = vector(decode(text, State).x)
    want = np.array(values)
    np.testing.assert_array_equal(np.isfinite(back), np.isfinite(want))
    np.testing.assert_array_equal(back[np.isfinite(want)], want[np.isfinite(want)])
    assert np.all(np.isnan(back[~np.isfinite(want)]))  # infinity too: null is "not finite"


def test_cli_json_is_strict_too() -> None:
    assert json_text({"a": math.nan, "b": np.float64(1.5), "c": np.arange(2)}) == (
        '{"a":null,"b":1.5,"c":[0,1]}'
    )


def test_the_step_comes_first_and_defaults_are_left_out() -> None:
    box = Inbox(7, 2, [Packet(7, 1, [0.5], [0.0])], [3])
    assert encode(box) == (
        b'{"step":7,"receiver":2,"packets":[{"step":7,"sender":1,"x_hat":[0.5],'
        b'"u_prev":[0.0]}],"dropped":[3]}'
    )
    assert decode(encode(box), Inbox).missing == []


def test_the_per_step_streams_put_the_step_first() -> None:
    # the recorder (its last step) and the Foxglove derivation read K off b'{"step":K,'
    keys = [names.state("r", 1), names.proxy_step("r"), names.packet("r", 1), names.inbox("r", 2)]
    kinds = [message_type(k) for k in keys]
    assert kinds == [State, ProxyStep, Packet, Inbox]
    assert [k.__struct_fields__[0] for k in kinds] == ["step"] * 4


@pytest.mark.parametrize(
    ("payload", "kind", "error", "match"),
    [
        (b"\x00\xff", Packet, MalformedMessageError, "malformed"),
        (b'{"step":1,"x_hat":[],"u_prev":[]}', Packet, InvalidMessageError, "missing .*sender"),
        (b'{"step":true,"sender":1,"x_hat":[],"u_prev":[]}', Packet, InvalidMessageError,
         r"Expected `int`, got `bool` - at `\$.step`"),
        (b'{"step":1,"sender":1,"x_hat":["a"],"u_prev":[]}', Packet, InvalidMessageError,
         r"at `\$.x_hat\[0\]`"),
        (b'{"step":1,"sender":1,"x_hat":[],"u_prev":[],"extra":1}', Packet,
         InvalidMessageError, "unknown field `extra`"),
        (b'{"op":"agent","agent":3,"mode":"sometimes"}', AttackCommand, InvalidMessageError,
         r"Invalid enum value .sometimes. - at `\$.mode`"),
        (b'{"op":"launch"}', AttackCommand, InvalidMessageError, "Invalid value 'launch'"),
        (b'{"op":"pace"}', ClockCommand, InvalidMessageError, "missing required field `hz`"),
    ],
)  # fmt: skip
def test_bad_payloads_name_the_field(payload, kind, error, match) -> None:
    with pytest.raises(error, match=match):
        decode(payload, kind)


def test_commands_decode_to_their_types() -> None:
    assert decode(b'{"op":"agent","agent":3,"mode":"force"}', AttackCommand) == SetMode(3, "force")
    assert decode(b'{"op":"stop_all"}', AttackCommand) == StopAll()
    assert decode(b'{"op":"set","max_burst":2}', AttackCommand) == SetAttack(max_burst=2)
    assert decode(b'{"op":"pace","hz":20}', ClockCommand) == Pace(20.0)
    rec = Applied(12, SetMode(3, "force"))
    assert decode(encode(rec), Applied) == rec


def _refs(node) -> list:
    if isinstance(node, dict):
        return (["$ref"] if "$ref" in node else []) + [r for v in node.values() for r in _refs(v)]
    if isinstance(node, list):
        return [r for v in node for r in _refs(v)]
    return []


@pytest.mark.parametrize(
    "key",
    ["agent/1/packet", "agent/1/inbox", "agent/1/state", "proxy/step", "proxy/summary",
     "proxy/rejected", "clock/tick", "proxy/applied", "events", "control/attack",
     "control/clock"],
)  # fmt: skip
def test_every_channel_schema_comes_from_its_type_without_refs(key) -> None:
    topic = f"testudo/run1/{key}"
    title, schema = schema_for(topic)
    assert schema == json_schema(message_type(topic))
    assert title.startswith("testudo.") and _refs(schema) == []
    if "properties" in schema:  # a struct: every field without a default is required
        kind = message_type(topic)
        required = [f for f, d in zip(kind.__struct_fields__, _defaults(kind), strict=True)
                    if d is _NODEFAULT]  # fmt: skip
        assert schema["required"] == required


_NODEFAULT = object()


def _defaults(kind) -> list:
    n = len(kind.__struct_fields__) - len(kind.__struct_defaults__)
    return [_NODEFAULT] * n + list(kind.__struct_defaults__)


def test_the_state_schema_requires_the_agent() -> None:  # the old hand-written one did not
    assert "agent" in json_schema(State)["required"]
