"""The `testudo` command: one subcommand per job, parsed by tyro from typed signatures.

Each subcommand lives in testudo/commands/ and is imported only when it is the one asked for,
so a role's process (`testudo proxy`, `testudo agent`, ...) loads just what that role uses.
A user's mistake (a bad scenario file, flag value or file) ends as one line on stderr and
exit status 2 (any testudo.errors.TestudoError), never a traceback.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable

import tyro

from testudo.errors import TestudoError

# name -> (module, function) under testudo.commands, in the order `testudo --help` lists them
COMMANDS: dict[str, tuple[str, str]] = {
    "scenarios": ("scenarios", "scenarios"),
    "check": ("check", "check"),
    "design": ("check", "design"),
    "simulate": ("simulate", "simulate"),
    "sweep": ("sweep", "sweep"),
    "run": ("run", "run"),
    "router": ("router", "router"),
    "agent": ("agent", "agent"),
    "proxy": ("proxy", "proxy"),
    "clock": ("clock", "clock"),
    "record": ("record", "record"),
    "attack": ("attack", "attack"),
    "dashboard": ("dashboard", "dashboard"),
    "replay": ("replay", "replay"),
    "analyze": ("analysis", "analyze"),
    "compare": ("compare", "compare"),
    "bench": ("bench", "bench"),
}
_CONFIG = (tyro.conf.FlagCreatePairsOff,)  # `--json`, not `--json/--no-json`


def command(name: str) -> Callable[..., int]:
    """The function of subcommand `name` (its module imported now)."""
    module, fn = COMMANDS[name]
    return getattr(importlib.import_module(f"testudo.commands.{module}"), fn)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    try:
        if args and args[0] in COMMANDS:
            fn = command(args[0])
            result = tyro.cli(fn, prog=f"testudo {args[0]}", args=args[1:], config=_CONFIG)
        else:  # no command, --help or a typo: the whole list
            result = tyro.extras.subcommand_cli_from_dict(
                {name: command(name) for name in COMMANDS},
                prog="testudo",
                args=args,
                description=__doc__.splitlines()[0],
                config=_CONFIG,
            )
    except TestudoError as exc:
        print(f"testudo: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("testudo: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
