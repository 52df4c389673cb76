"""PacketGuard: every rejection kind, with its code and counter, and it never raises."""

from __future__ import annotations

import re

import numpy as np
import pytest

from testudo.logformat import names
from testudo.model.messages import Packet, encode, vector
from testudo.model.scenario import load_scenario
from testudo.network.guard import CODES, PacketGuard, Rejection

RUN = "g1"


@pytest.fixture
def guard(scenario_dir) -> PacketGuard:
    sc = load_scenario(scenario_dir / "paper-example-1.toml")  # agents 0..6, n = 2, m = 1
    return PacketGuard(sc, sc.dynamics.n, sc.dynamics.m)


def _payload(step: int = 5, sender: int = 3, **over) -> bytes:
    fields = {"step": step, "sender": sender, "x_hat": [0.5, -1.25], "u_prev": [0.1], **over}
    text = ",".join(f'"{k}":{v}' for k, v in fields.items())  # built by hand: any shape
    return ("{" + text.replace("'", '"').replace("True", "true") + "}").encode()


def test_a_valid_packet_is_accepted_bit_for_bit(guard: PacketGuard) -> None:
    v = guard.check(_payload(), names.packet(RUN, 3), 5)
    assert v.ok and v.rejection is None
    assert (v.packet.step, v.packet.sender) == (5, 3)
    np.testing.assert_array_equal(v.packet.x_hat, [0.5, -1.25])
    assert encode(v.packet) == encode(Packet(5, 3, [0.5, -1.25], [0.1]))
    assert (guard.accepted, guard.rejected) == (1, 0)


CASES = [
    ("too_large", b"{" + b" " * 70000 + b"}", 3, "70002 bytes > 65536"),
    ("not_json", b"\x00\xff garbage", 3, "malformed"),
    ("not_json", b'{"step":5,"sender":3,"x_hat":[NaN,0],"u_prev":[0]}', 3, "malformed"),
    ("schema", b"[" * 30000 + b"]" * 30000, 3, "Expected `object`"),
    ("schema", b"[1, 2]", 3, "Expected `object`, got `array`"),
    ("schema", b'{"step": 5, "sender": 3}', 3, "missing required field `x_hat`"),
    ("schema", _payload(x_hat=[1.0, "a"]), 3, r"Expected `float \| null`, got `str`"),
    ("schema", _payload(step=True), 3, r"Expected `int`, got `bool` - at `\$.step`"),
    ("schema", _payload(u_prev=[0.0, 0.0]), 3, "u_prev: expected a list of 1"),
    ("schema", _payload(x_hat=[0.5]), 3, "x_hat: expected a list of 2"),
    ("schema", _payload(x_hat=["1e400", 0]).replace(b'"1e400"', b"1e400"), 3, "out of range"),
    ("schema", _payload(extra=1), 3, "unknown field `extra`"),
    ("non_finite", _payload(x_hat=[None, 0]).replace(b"None", b"null"), 3, "null"),
    ("non_finite", _payload(u_prev=[None]).replace(b"None", b"null"), 3, "null"),
    ("unknown", _payload(sender=7), 7, "sender '7' is not an agent"),
    ("mismatch", _payload(sender=5), 3, "sender 5 on agent 3's key"),
    ("past", _payload(step=4), 3, "step 4 < 5"),
    ("future", _payload(step=6), 3, "step 6 > 5"),
]


@pytest.mark.parametrize(("code", "payload", "key_agent", "text"), CASES)
def test_each_rejection_kind(guard, code, payload, key_agent, text) -> None:
    v = guard.check(payload, names.packet(RUN, key_agent), 5)
    assert not v.ok and (v.packet is None) == (code != "past")  # a past one: for the proxy
    assert v.rejection.code == code
    assert v.rejection.code in CODES
    assert re.search(text, v.rejection.text), v.rejection.text
    assert "\n" not in v.rejection.text
    assert guard.counts == {code: 1} and guard.accepted == 0


@pytest.mark.parametrize(
    "key",
    ["testudo/g1/agent/3/state", "other/g1/agent/3/packet", "testudo/g1/agent/x/packet", "k"],
)
def test_a_key_that_is_not_a_packet_key(guard: PacketGuard, key: str) -> None:
    v = guard.check(_payload(), key, 5)
    assert v.rejection.code in ("bad_key", "unknown")
    want = "unknown" if "/agent/x/" in key else "bad_key"
    assert v.rejection.code == want


def test_duplicates_and_the_step_window(guard: PacketGuard) -> None:
    key = names.packet(RUN, 3)
    assert guard.check(_payload(step=5), key, 5).ok
    assert guard.check(_payload(step=5), key, 5).rejection.code == "duplicate"
    assert guard.check(_payload(step=5, sender=4), names.packet(RUN, 4), 5).ok  # other sender
    assert guard.check(_payload(step=7), key, 5, newest=7).ok  # clock allows up to 7
    assert guard.check(_payload(step=8), key, 5, newest=7).rejection.code == "future"
    assert guard.check(_payload(step=7), key, 6, newest=7).rejection.code == "duplicate"
    assert guard.check(_payload(step=5), key, 6, newest=7).rejection.code == "past"
    assert dict(guard.counts) == {"duplicate": 2, "future": 1, "past": 1}
    assert (guard.accepted, guard.rejected) == (3, 4)
    assert set(guard._seen) == {7}  # steps before the collected one are forgotten


def test_non_finite_allowed_when_asked(scenario_dir) -> None:
    sc = load_scenario(scenario_dir / "paper-example-1.toml")
    g = PacketGuard(sc, 2, 1, finite=False)
    v = g.check(b'{"step":0,"sender":1,"x_hat":[null,0],"u_prev":[0]}', names.packet(RUN, 1), 0)
    assert v.ok and np.isnan(vector(v.packet.x_hat)[0])


def test_random_bytes_never_raise(guard: PacketGuard) -> None:
    rng = np.random.default_rng(7)
    good = _payload()
    for _ in range(2000):
        if rng.random() < 0.5:
            payload = rng.bytes(int(rng.integers(0, 200)))
        else:  # flip a few bytes of a valid packet
            b = bytearray(good)
            for i in rng.integers(0, len(b), size=int(rng.integers(1, 4))):
                b[i] = int(rng.integers(0, 256))
            payload = bytes(b)
        v = guard.check(payload, names.packet(RUN, 3), 5)
        assert v.ok or v.rejection.code in CODES
    assert guard.accepted + guard.rejected == 2000
    assert guard.accepted <= 1  # at most the one intact packet of (5, 3): the rest duplicate


def _batch(*packets: bytes, step: int = 5) -> bytes:
    return b'{"step":%d,"packets":[' % step + b",".join(packets) + b"]}"


def test_a_batch_is_judged_packet_by_packet_and_a_forgery_refused(scenario_dir) -> None:
    sc = load_scenario(scenario_dir / "paper-example-1.toml")
    g = PacketGuard(sc, 2, 1, processes={"1..3": [1, 2, 3], "0": [0], "4..6": [4, 5, 6]})
    key = names.packets(RUN, "1..3")
    forged = _payload(sender=5)  # agent 5 lives in process 4..6
    got = g.check_batch(_batch(_payload(sender=1), forged, _payload(sender=3)), key, 5)
    assert [v.ok for v in got] == [True, False, True]
    assert [v.packet.sender for v in got if v.ok] == [1, 3]  # the rest of the batch goes on
    assert got[1].rejection == Rejection("not_hosted", "sender 5: process 1..3 does not host it")
    assert g.check_batch(_batch(forged), names.packets(RUN, "4..6"), 5)[0].ok  # its own
    assert dict(g.counts) == {"not_hosted": 1} and g.accepted == 3


@pytest.mark.parametrize(
    ("key", "payload", "code", "text"),
    [
        (names.packet(RUN, 1), _batch(_payload()), "bad_key", "is not a process's packets key"),
        (names.packets(RUN, "9"), _batch(_payload()), "unknown", "process '9' is not a process"),
        (names.packets(RUN, "3"), b"\x00 garbage", "not_json", "malformed"),
        (names.packets(RUN, "3"), _payload(), "schema", "unknown field `sender`"),
        (names.packets(RUN, "3"), b"{" + b" " * 70000 + b"}", "too_large", "1 x 65536"),
        (names.packets(RUN, "3"), _batch(_payload(sender=7)), "unknown", "sender 7 is not an"),
        (names.packets(RUN, "3"), _batch(b'{"step":5}'), "schema", "missing required field"),
    ],
)
def test_a_batch_that_is_not_one_is_one_rejection(guard, key, payload, code, text) -> None:
    (v,) = guard.check_batch(payload, key, 5)
    assert v.rejection.code == code and re.search(text, v.rejection.text), v.rejection.text
    assert guard.counts == {code: 1}


def test_needless_copies_in_a_batch_are_passed_over_not_refused(guard: PacketGuard) -> None:
    key = names.packets(RUN, "3")
    assert guard.check_batch(_batch(_payload()), key, 5)[0].ok
    again = guard.check_batch(_batch(_payload()), key, 5, needless=lambda p: p.step == 5)
    assert again == [] and guard.rejected == 0
    assert guard.check_batch(_batch(_payload()), key, 5)[0].rejection.code == "duplicate"
