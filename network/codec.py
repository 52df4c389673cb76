"""JSON messages on the wire and in MCAP, with their JSON schemas (plain objects, no $ref).

Floats go through `json` as their shortest repr, which round-trips exactly: a packet decoded
by a receiver holds bit-for-bit the estimate its sender computed.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # the agent core pulls in scipy and filterpy: roles that only relay skip it
    from agents.core import Packet, StateRecord
    from network.dos import AttackDecision


class CodecError(ValueError):
    """A payload that is not a valid testudo message."""


def encode(obj: dict[str, Any]) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=True).encode()


def decode(payload: bytes) -> dict[str, Any]:
    try:
        obj = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CodecError(f"not JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise CodecError("not a JSON object")
    return obj


def _floats(v: np.ndarray) -> list[float]:
    return [float(a) for a in v]


def _json_floats(v: np.ndarray) -> str | None:
    """The numbers of `v` as encode() writes them (repr), or None if one is NaN or infinite."""
    text = ",".join(map(repr, v.tolist()))
    return None if "n" in text else text  # "nan", "inf": json writes NaN, Infinity


def packet_bytes(p: Packet) -> bytes:
    """encode(packet_msg(p)), byte for byte, at a fraction of the cost (every step, every agent)."""
    x, u = _json_floats(p.x_hat), _json_floats(p.u_prev)
    if x is None or u is None:
        return encode(packet_msg(p))
    return b'{"step":%d,"sender":%d,"x_hat":[%s],"u_prev":[%s]}' % (
        p.step, p.sender, x.encode(), u.encode(),
    )  # fmt: skip


def state_bytes(r: StateRecord) -> bytes:
    """encode(state_msg(r)), byte for byte."""
    parts = [_json_floats(v) for v in (r.x, r.z, r.x_hat, r.u)]
    if None in parts:
        return encode(state_msg(r))
    x, z, x_hat, u = (s.encode() for s in parts)  # type: ignore[union-attr]
    return b'{"step":%d,"agent":%d,"x":[%s],"z":[%s],"x_hat":[%s],"u":[%s]}' % (
        r.step, r.agent, x, z, x_hat, u,
    )  # fmt: skip


def inbox_bytes(head: dict[str, Any], packets: list[bytes], tail: dict[str, Any]) -> bytes:
    """An inbox with the senders' packets as they came (JSON objects, spliced in unparsed).

    Equal, once decoded, to encode({**head, "packets": [decoded packets], **tail}); each of
    `packets` must be the UTF-8 text of one JSON object (the proxy checks that it starts "{").
    """
    h, t = encode(head), encode(tail)
    return b'%s,"packets":[%s],%s' % (h[:-1], b",".join(packets), t[1:])


def packet_msg(p: Packet) -> dict[str, Any]:
    return {
        "step": p.step,
        "sender": p.sender,
        "x_hat": _floats(p.x_hat),
        "u_prev": _floats(p.u_prev),
    }


def state_msg(r: StateRecord) -> dict[str, Any]:
    return {
        "step": r.step,
        "agent": r.agent,
        "x": _floats(r.x),
        "z": _floats(r.z),
        "x_hat": _floats(r.x_hat),
        "u": _floats(r.u),
    }


def _vec(obj: dict[str, Any], key: str, size: int) -> np.ndarray:
    v = obj.get(key)
    if not isinstance(v, list) or len(v) != size:
        raise CodecError(f"{key}: expected a list of {size} numbers")
    if not all(isinstance(a, int | float) and not isinstance(a, bool) for a in v):
        raise CodecError(f"{key}: expected numbers")
    return np.array(v, dtype=float)


def _int(obj: dict[str, Any], key: str) -> int:
    v = obj.get(key)
    if not isinstance(v, int) or isinstance(v, bool):
        raise CodecError(f"{key}: expected an integer")
    return v


def packet_from(obj: dict[str, Any], n: int, m: int) -> Packet:
    """A validated Packet; raises CodecError naming the bad field."""
    from agents.core import Packet

    return Packet(
        _int(obj, "step"), _int(obj, "sender"), _vec(obj, "x_hat", n), _vec(obj, "u_prev", m)
    )


def step_msg(decision: AttackDecision, sent: int, delivered: int, *, link: bool) -> dict[str, Any]:
    """The proxy/step record of one step (the proxy and the simulator both write it)."""
    msg: dict[str, Any] = {
        "step": decision.step,
        "attacked": list(decision.attacked),
        "sent": sent,
        "dropped": len(decision.dropped_edges),
        "delivered": delivered,
    }
    if link:
        msg["dropped_edges"] = [list(e) for e in decision.dropped_edges]
    return msg


_NUMS = {"type": "array", "items": {"type": "number"}}
_INTS = {"type": "array", "items": {"type": "integer"}}


def _obj(title: str, props: dict[str, Any], required: list[str]) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": props, "required": required}


_PACKET = {
    "step": {"type": "integer"},
    "sender": {"type": "integer"},
    "x_hat": _NUMS,
    "u_prev": _NUMS,
}
SCHEMAS: dict[str, dict[str, Any]] = {
    "packet": _obj("testudo.Packet", _PACKET, list(_PACKET)),
    "inbox": _obj(
        "testudo.Inbox",
        {
            "step": {"type": "integer"},
            "receiver": {"type": "integer"},
            "packets": {"type": "array", "items": _obj("testudo.Packet", _PACKET, list(_PACKET))},
            "dropped": _INTS,
        },
        ["step", "receiver", "packets", "dropped"],
    ),
    "state": _obj(
        "testudo.State",
        {
            "step": {"type": "integer"},
            "agent": {"type": "integer"},
            "x": _NUMS,
            "z": _NUMS,
            "x_hat": _NUMS,
            "u": _NUMS,
        },
        ["step", "x", "z", "x_hat", "u"],
    ),
    "step": _obj(
        "testudo.ProxyStep",
        {
            "step": {"type": "integer"},
            "attacked": _INTS,
            "sent": {"type": "integer"},
            "dropped": {"type": "integer"},
            "delivered": {"type": "integer"},
            "dropped_edges": {"type": "array", "items": _INTS},
        },
        ["step", "attacked", "sent", "dropped", "delivered"],
    ),
}
GENERIC_SCHEMA = {"title": "testudo.Message", "type": "object"}


def schema_for(key: str) -> tuple[str, dict[str, Any]]:
    """(schema name, JSON schema) of the messages on `key`, chosen by its last part."""
    last = key.rsplit("/", 1)[-1]
    schema = SCHEMAS.get(last, GENERIC_SCHEMA)
    return schema["title"], schema
