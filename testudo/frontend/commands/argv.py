"""The argv of a role started by the launcher, parsed without tyro.

The launcher (testudo/frontend/run_drive.py) writes each role's command line itself, in one
plain form:
``--flag value`` pairs, ``--flag`` alone for a bool, a repeatable flag once per value. This
parser takes exactly that form, typed by the role function's signature, and returns None
for anything else (``--help``, a typo, a bad value, ``--flag=value``): testudo.frontend.cli then
hands the argv to tyro, which parses it or prints its usual error. Importing tyro and
building its parser is a large part of a role's start-up; this parser costs next to nothing
(the figures: docs/performance.md).
tests/test_cli_argv.py checks that both parse every argv the launcher builds alike.
"""

from __future__ import annotations

import inspect
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

_SCALARS: dict[Any, Callable[[str], Any]] = {int: int, float: float, str: str, Path: Path}


def _kind(hint: Any) -> tuple[str, Callable[[str], Any] | None]:
    """("scalar", convert) | ("repeat", str) | ("flag", None) | ("other", None)."""
    args = typing.get_args(hint)
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        rest = [a for a in args if a is not type(None)]
        hint = rest[0] if len(rest) == 1 else hint
        args = typing.get_args(hint)
    if hint is bool:
        return "flag", None
    if hint in _SCALARS:
        return "scalar", _SCALARS[hint]
    if typing.get_origin(hint) is tuple and args == (str, ...):
        return "repeat", str
    return "other", None


def parse_plain(fn: Callable[..., Any], args: list[str]) -> dict[str, Any] | None:
    """fn's keyword arguments from `args` in the launcher's plain form, or None."""
    hints = typing.get_type_hints(fn)
    params = inspect.signature(fn).parameters
    flags: dict[str, str] = {}
    for name, p in params.items():
        if p.kind is not inspect.Parameter.KEYWORD_ONLY:
            return None
        flags["--" + name.replace("_", "-")] = name
    got: dict[str, Any] = {}
    i = 0
    while i < len(args):
        name = flags.get(args[i])
        if name is None:
            return None
        kind, convert = _kind(hints[name])
        if kind == "flag":
            if name in got or params[name].default is not False:
                return None
            got[name] = True
            i += 1
            continue
        if kind == "other" or convert is None or i + 1 >= len(args):
            return None
        if args[i + 1].startswith("--"):
            return None  # a flag where a value belongs: tyro says so
        try:
            value = convert(args[i + 1])
        except ValueError:
            return None
        if kind == "repeat":
            got[name] = (*got.get(name, ()), value)
        elif name in got:
            return None
        else:
            got[name] = value
        i += 2
    out = {}
    for name, p in params.items():
        if name not in got and p.default is inspect.Parameter.empty:
            return None
        out[name] = got.get(name, p.default)
    return out
