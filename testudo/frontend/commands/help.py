"""What tyro shows of a command: its docstring re-flowed, its optional values named plainly.

tyro keeps a docstring's line breaks inside an argument's description (a help line broke
where the source did) and names `int | None` `{None}|INT`. A command is shown to tyro through
a stand-in with the same signature, a re-flowed docstring and `X | None` annotated with X's
metavar; the stand-in calls the command. Roles parsed in the launcher's plain form
(testudo/frontend/commands/argv.py) never come here.
"""

from __future__ import annotations

import inspect
import re
import textwrap
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import tyro

_METAVARS: dict[Any, str] = {int: "INT", float: "FLOAT", str: "STR", Path: "PATH"}
_ENTRY = 4  # an Args entry's indent after dedent; deeper lines continue it
_SECTION = re.compile(r"^(Args|Returns|Raises|Example|Examples|Note|Notes):$")


def reflow(doc: str | None) -> str | None:
    """`doc` with each Args entry on one line (continuation lines joined with a space)."""
    if doc is None:
        return None
    lines = textwrap.dedent("\n".join(doc.splitlines()[1:])).splitlines()
    out: list[str] = [doc.splitlines()[0]]
    in_args = False
    for line in lines:
        stripped = line.strip()
        if _SECTION.match(stripped):
            in_args = stripped == "Args:"
            out.append(line)
            continue
        deeper = len(line) - len(line.lstrip()) > _ENTRY
        if in_args and stripped and deeper and out[-1].strip():
            out[-1] = out[-1].rstrip() + " " + stripped
        else:
            out.append(line)
    return "\n".join(out)


def _metavar(hint: Any) -> Any:
    """`X | None` -> Annotated[X | None, metavar of X]; anything else unchanged."""
    if typing.get_origin(hint) is Annotated:
        return hint
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        rest = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(rest) == 1 and rest[0] in _METAVARS:
            return Annotated[hint, tyro.conf.arg(metavar=_METAVARS[rest[0]])]
    return hint


def shown(fn: Callable[..., Any]) -> Callable[..., Any]:
    """A stand-in for `fn` that tyro reads: re-flowed help, plain metavars; calls `fn`."""
    hints = typing.get_type_hints(fn, include_extras=True)
    sig = inspect.signature(fn)

    def stand_in(*args: Any, **kwargs: Any) -> Any:  # forwards whatever tyro parsed
        return fn(*args, **kwargs)

    annotations = {name: _metavar(h) for name, h in hints.items()}
    stand_in.__signature__ = sig.replace(  # type: ignore[attr-defined]
        parameters=[
            p.replace(annotation=annotations.get(p.name, p.annotation))
            for p in sig.parameters.values()
        ]
    )
    stand_in.__annotations__ = annotations
    stand_in.__doc__ = reflow(fn.__doc__)
    stand_in.__name__ = stand_in.__qualname__ = fn.__name__
    stand_in.__module__ = fn.__module__
    return stand_in
