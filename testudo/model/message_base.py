"""The base of every message and its codec: :class:`Message`, :func:`encode`, :func:`decode`.

The message types themselves are in testudo/model/messages.py (the control loop, the wire and
the run's record), testudo/model/realtime_messages.py (packet fates and step timings) and
testudo/model/live_commands.py (the commands of the proxy, the clock and the launcher), each a
frozen subclass of :class:`Message`; messages.py re-exports them all and gives each channel's
JSON schema.

Numbers. Floats are written as the shortest text that reads back to the same float64, so a
packet decoded by a receiver holds bit for bit the estimate its sender computed. RFC 8259 JSON
has no NaN or infinity: they are written as ``null``, and a :data:`Num` field reads ``null``
back as None, which :func:`vector` turns into NaN (a diverged state stays NaN in the record).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import msgspec
import numpy as np

from testudo.model.errors import InvalidMessageError, MalformedMessageError

Num = float | None  # a number; None (JSON null) stands for NaN or infinity (RFC 8259)


class Message(msgspec.Struct, frozen=True, forbid_unknown_fields=True, omit_defaults=True):
    """Base of every message: immutable, unknown fields refused, defaults left out."""


def vector(values: Sequence[Num]) -> np.ndarray:
    """A float array of a message's numbers, null read back as NaN."""
    return np.array(values, dtype=float)


_ENCODER = msgspec.json.Encoder()
_DECODERS: dict[Any, msgspec.json.Decoder] = {}


def encode(msg: Message) -> bytes:
    """The JSON bytes of one message."""
    return _ENCODER.encode(msg)


def decode(payload: bytes, kind: Any) -> Any:
    """Decode and validate `payload` as `kind` (a Message class or a union of them).

    Raises InvalidMessageError naming the field ("Expected `int`, got `str` - at `$.step`"), or
    MalformedMessageError for bytes that are not JSON (both are testudo.model.errors.MessageError).
    """
    dec = _DECODERS.get(kind)
    if dec is None:
        dec = _DECODERS[kind] = msgspec.json.Decoder(kind)
    try:
        return dec.decode(payload)
    except msgspec.ValidationError as exc:
        raise InvalidMessageError(str(exc)) from None
    except msgspec.DecodeError as exc:
        raise MalformedMessageError(str(exc)) from None


def _plain(obj: Any) -> Any:
    """numpy scalars and arrays as Python numbers and lists (for json_text)."""
    if isinstance(obj, np.ndarray | np.generic):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON")


_TEXT_ENCODER = msgspec.json.Encoder(enc_hook=_plain)


def json_text(obj: Any) -> str:
    """Any JSON-like value (a command's --json report) as RFC 8259 text: NaN and infinity
    become null, as on the wire."""
    return _TEXT_ENCODER.encode(obj).decode()
