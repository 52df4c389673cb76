"""tyro's annotations for the commands people type (not the roles the launcher starts).

Kept apart from testudo/frontend/commands/flags.py so that a role process (proxy, clock, recorder,
router, agent) does not import tyro: the launcher's argv is parsed by
testudo/frontend/commands/argv.py (tyro's import and parser are a large part of a role's
start-up).
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated

import tyro

from testudo.frontend.errors import UsageError
from testudo.model.errors import ArgumentError

ScenarioArg = Annotated[
    Path,
    tyro.conf.Positional,
    tyro.conf.arg(metavar="SCENARIO", help="a scenario file, or a shipped scenario's name"),
]
EndpointList = Annotated[tuple[str, ...], tyro.conf.UseAppendAction]


_NAME = re.compile(r"^(\w+)(?=[:=])")
_KEYWORD = re.compile(r"\b(\w+)=('?)([^\s',;)]+)\2")


def flag_words(text: str) -> str:
    """A library message in the CLI's words: `runs=1` -> `--runs 1`, `fast_draws:` ->
    `--fast-draws:` (testudo.model.errors.ArgumentError is written in Python's spelling)."""

    def flag(name: str) -> str:
        return "--" + name.replace("_", "-")

    text = _KEYWORD.sub(lambda m: f"{flag(m[1])} {m[3]}", text)
    return _NAME.sub(lambda m: flag(m[1]), text)


@contextlib.contextmanager
def as_flags() -> Iterator[None]:
    """A library ArgumentError raised inside becomes the CLI's UsageError, in flag words."""
    try:
        yield
    except ArgumentError as exc:
        raise UsageError(flag_words(str(exc))) from None
