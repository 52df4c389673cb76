"""The `testudo` command: one subcommand per job, parsed by tyro from typed signatures.

Each subcommand lives in testudo/frontend/commands/ and is imported only when it is the one asked
for,
so a role's process (`testudo proxy`, `testudo agent`, ...) loads just what that role uses.
A role's argv in the launcher's plain form is parsed without tyro
(testudo/frontend/commands/argv.py);
anything else (a person's command line, --help, a mistake) goes to tyro.
A user's mistake (a bad scenario file, flag value or file) ends as one line on stderr and
exit status 2 (any testudo.model.errors.TestudoError), never a traceback.
"""

from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Callable
from typing import Any

from testudo import __version__
from testudo.frontend.commands.argv import parse_plain
from testudo.model.errors import TestudoError

DESCRIPTION = (
    "testudo: multi-agent formation control under network attacks, as a testbed. Check a "
    "scenario against the paper's Theorem 1, design gains, simulate or sweep it in-process, "
    "run it as separate processes over Zenoh behind an attack proxy (live dashboard, "
    "everything recorded to MCAP), then analyse or replay the record. The last five commands "
    "are the roles that `testudo run` starts. `testudo --version` prints the version."
)

# name -> (module, function) under testudo.frontend.commands, in the order `testudo --help` lists
# them:
# what people type first, then the roles that the launcher starts
COMMANDS: dict[str, tuple[str, str]] = {
    "scenarios": ("scenarios", "scenarios"),
    "check": ("check", "check"),
    "design": ("check", "design"),
    "simulate": ("simulate", "simulate"),
    "sweep": ("sweep", "sweep"),
    "run": ("run", "run"),
    "attack": ("attack", "attack"),
    "dashboard": ("dashboard", "dashboard"),
    "replay": ("replay", "replay"),
    "analyze": ("analysis", "analyze"),
    "compare": ("compare", "compare"),
    "bench": ("bench", "bench"),
    "router": ("router", "router"),
    "agent": ("agent", "agent"),
    "proxy": ("proxy", "proxy"),
    "clock": ("clock", "clock"),
    "record": ("record", "record"),
}
# the roles the launcher starts: every tuple flag of theirs is repeatable (--connect A
# --connect B), so their signatures need no tyro annotation (testudo/frontend/commands/flags.py)
ROLES = ("router", "agent", "proxy", "clock", "record")


def command(name: str) -> Callable[..., int]:
    """The function of subcommand `name` (its module imported now)."""
    module, fn = COMMANDS[name]
    return getattr(importlib.import_module(f"testudo.frontend.commands.{module}"), fn)


def _tyro() -> Any:
    # imported here, not at the top: a role started by the launcher never needs it (slow import)
    import tyro

    return tyro


def _shown(fn: Callable[..., Any]) -> Callable[..., Any]:
    # testudo.frontend.commands.help imports tyro: loaded only when tyro parses
    return importlib.import_module("testudo.frontend.commands.help").shown(fn)


def tyro_cli(name: str, args: list[str], fn: Callable[..., Any] | None = None) -> Any:
    """tyro's parse of subcommand `name` (calls `fn`, by default the subcommand)."""
    tyro = _tyro()
    config: tuple[Any, ...] = (tyro.conf.FlagCreatePairsOff,)  # `--json`, not `--json/--no-json`
    if name in ROLES:
        config += (tyro.conf.UseAppendAction,)
    shown = _shown(fn or command(name))
    return tyro.cli(shown, prog=f"testudo {name}", args=args, config=config)


def main(argv: list[str] | None = None) -> int:
    """The `testudo` command.

    Args:
        argv: the arguments after `testudo` (sys.argv's when not given).

    Returns:
        The exit status: the command's (0 when it gives none), 2 for a mistake in a file or a
        flag (said in one line on stderr), 130 on Ctrl-C.
    """
    args = sys.argv[1:] if argv is None else list(argv)
    try:
        plain = parse_plain(command(args[0]), args[1:]) if args and args[0] in ROLES else None
        if plain is not None:  # a role as the launcher starts it
            result = command(args[0])(**plain)
        elif args[:1] in (["--version"], ["-V"]):
            print(f"testudo {__version__}")
            result = 0
        elif args and args[0] in COMMANDS:
            result = tyro_cli(args[0], args[1:])
        else:  # no command, --help or a typo: the whole list
            tyro = _tyro()
            result = tyro.extras.subcommand_cli_from_dict(
                {name: _shown(command(name)) for name in COMMANDS},
                prog="testudo",
                args=args,
                description=DESCRIPTION,
                config=(tyro.conf.FlagCreatePairsOff,),
            )
    except TestudoError as exc:
        print(f"testudo: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("testudo: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


# the processes of a run that skip the interpreter's teardown at exit (see `exit_now`): those
# that end after the last message is recorded. Not the agents, the proxy or the clock: with
# os._exit right after session.close(), their last few steps' records were lost (Zenoh's
# queue had not gone out; tests/test_runtime.py, a failing controller, 6 steps of 12 kept).
FAST_EXIT = ("record", "router", "run")


def exit_now(status: int) -> None:
    """End the process at once: the files and the Zenoh session are closed by now, and the
    interpreter's own teardown (numpy, zenoh) cost each process of a run ~0.1 s at the end,
    which the run waits for."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)


if __name__ == "__main__":
    status = main()
    if sys.argv[1:2] and sys.argv[1] in FAST_EXIT:
        exit_now(status)
    sys.exit(status)
