"""The raw schema of the scenario files' keys: msgspec Structs, checked in one call.

Every table of a scenario file (testudo/model/scenario.py, testudo/model/attack_config.py) is a
:class:`Table`: unknown keys are errors, values are converted the lax way (a TOML integer
is a valid float, an integral float a valid integer), bounds sit in the type
(``Annotated[int, Meta(ge=1)]``). :func:`validate` turns msgspec's error into one line,
"key.path: what is wrong".

msgspec, not pydantic, because every process of a run loads the scenario: importing pydantic
and building its models was a large part of each process's start-up, msgspec's Structs build
at once, and msgspec is loaded anyway for the messages (the figures: docs/performance.md).
"""

from __future__ import annotations

import re
from typing import Any, TypeVar

import msgspec
from msgspec import inspect as mi

T = TypeVar("T")


class Table(msgspec.Struct, forbid_unknown_fields=True, frozen=True, kw_only=True):
    """One table of a scenario file: unknown keys rejected, keyword-only, immutable."""


_WORDS = {"int": "integer", "float": "number", "str": "string", "bool": "boolean",
          "array": "list", "object": "table"}  # fmt: skip
_AT = re.compile(r"^(?P<msg>.*?)(?: - at `\$(?P<loc>.*)`)?$")
_TYPE = re.compile(r"^Expected `(?P<want>[^`]+)`, got `(?P<got>[^`]+)`$")
_BOUND = re.compile(r"^Expected `(?:int|float)` (?P<op>>=|<=|>|<) (?P<value>\S+)$")
_LENGTH = re.compile(r"^Expected `(?:array|str)` of length (?P<op>>=|<=) (?P<n>\d+)$")
_FIELD = re.compile(r"^Object (?P<what>contains unknown|missing required) field `(?P<key>[^`]+)`$")
_ENUM = re.compile(r"^Invalid enum value (?P<value>.+)$")
_OPS = {">=": "greater than or equal to", "<=": "less than or equal to", ">": "greater than",
        "<": "less than"}  # fmt: skip


def validate(data: Any, schema: type[T]) -> T:
    """`data` (parsed TOML, or a dict of live values) as `schema`; ValueError "key: problem"."""
    try:
        return msgspec.convert(data, schema, strict=False)
    except msgspec.ValidationError as exc:
        raise ValueError(_one_line(str(exc), schema)) from None


def _one_line(text: str, schema: type) -> str:
    m = _AT.match(text)
    assert m is not None  # the pattern matches any text
    msg, parts = m["msg"], _parts(m["loc"] or "")
    if f := _FIELD.match(msg):
        parts.append(f["key"])
        msg = "unknown key" if f["what"].startswith("contains") else "required key missing"
    elif t := _TYPE.match(msg):
        kinds = [_WORDS.get(k, k) for k in t["want"].split(" | ") if k != "null"]
        got = _WORDS.get(t["got"], t["got"])
        msg = f"Input should be a valid {' or '.join(kinds)}, got {_article(got)} {got}"
    elif b := _BOUND.match(msg):
        msg = f"Input should be {_OPS[b['op']]} {float(b['value']):g}"
    elif n := _LENGTH.match(msg):
        least = "at least" if n["op"] == ">=" else "at most"
        msg = f"List should have {least} {n['n']} item{'' if n['n'] == '1' else 's'}"
    elif e := _ENUM.match(msg):
        allowed = _literal_values(schema, parts)
        msg = f"Input should be one of {allowed}, got {e['value']}" if allowed else msg
    return f"{'.'.join(parts) or '(top level)'}: {msg}"


def _article(word: str) -> str:
    return "an" if word[:1] in "aeiou" else "a"


def _parts(loc: str) -> list[str]:
    """`.run.names[1]` -> ["run", "names", "1"]."""
    return [p for p in re.split(r"[.\[\]]", loc) if p]


def _literal_values(schema: type, parts: list[str]) -> str:
    """The allowed values of the Literal at `parts` ("'a', 'b'"), or "" if none is found."""
    node: Any = mi.type_info(schema)
    for part in parts:
        node = _unwrap(node, part)
        if node is None:
            return ""
    for t in _options(node):
        if isinstance(t, mi.LiteralType):
            return ", ".join(repr(v) for v in t.values)
    return ""


def _options(node: Any) -> list[Any]:
    node = node.type if isinstance(node, mi.Metadata) else node
    return list(node.types) if isinstance(node, mi.UnionType) else [node]


def _unwrap(node: Any, part: str) -> Any:
    for t in _options(node):
        if isinstance(t, mi.StructType):
            for f in t.fields:
                if f.encode_name == part:
                    return f.type
        elif isinstance(t, mi.ListType | mi.VarTupleType) and part.isdecimal():
            return t.item_type
        elif isinstance(t, mi.DictType):
            return t.value_type
    return None
