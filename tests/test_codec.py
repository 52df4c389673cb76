"""The fast encoders write exactly what json.dumps writes, and a spliced inbox decodes as built."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.core import Packet, StateRecord
from network import codec

FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)
VECS = st.lists(FLOATS, min_size=1, max_size=4).map(np.array)
STEPS = st.integers(min_value=0, max_value=10**9)


def _dumps(obj) -> bytes:  # the reference: the standard library, as codec.encode promises
    return json.dumps(obj, separators=(",", ":"), allow_nan=True).encode()


@settings(max_examples=300, derandomize=True)
@given(STEPS, st.integers(0, 1000), VECS, VECS)
def test_packet_bytes_is_json_dumps_byte_for_byte(step, sender, x_hat, u_prev) -> None:
    p = Packet(step, sender, x_hat, u_prev)
    want = {"step": step, "sender": sender, "x_hat": x_hat.tolist(), "u_prev": u_prev.tolist()}
    assert codec.packet_bytes(p) == _dumps(want)


@settings(max_examples=300, derandomize=True)
@given(STEPS, st.integers(0, 1000), VECS, VECS, VECS, VECS)
def test_state_bytes_is_json_dumps_byte_for_byte(step, agent, x, z, x_hat, u) -> None:
    r = StateRecord(step, agent, x, z, x_hat, u)
    want = {"step": step, "agent": agent, "x": x.tolist(), "z": z.tolist(),
            "x_hat": x_hat.tolist(), "u": u.tolist()}  # fmt: skip
    assert codec.state_bytes(r) == _dumps(want)


def test_non_finite_numbers_take_the_json_spelling() -> None:
    p = Packet(1, 2, np.array([np.nan, -np.inf]), np.array([np.inf]))
    want = b'{"step":1,"sender":2,"x_hat":[NaN,-Infinity],"u_prev":[Infinity]}'
    assert codec.packet_bytes(p) == want


@pytest.mark.parametrize(
    "packets",
    [[], [b'{"step":3,"sender":0,"x_hat":[1.5],"u_prev":[0.0]}'],
     [b'{"step":3,"sender":0,"x_hat":[1.5],"u_prev":[0.0]}', b'{ "step" : 3, "sender": 2 }']],
)  # fmt: skip
def test_a_spliced_inbox_decodes_to_the_packets_as_sent(packets) -> None:
    tail = {"dropped": [4], "missing": [5], "lost": []}
    raw = codec.inbox_bytes({"step": 3, "receiver": 1}, packets, tail)
    got = codec.decode(raw)
    assert list(got) == ["step", "receiver", "packets", "dropped", "missing", "lost"]
    assert got["packets"] == [json.loads(p) for p in packets]
    assert got == {"step": 3, "receiver": 1, "packets": [json.loads(p) for p in packets], **tail}
