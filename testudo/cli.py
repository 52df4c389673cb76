"""The `testudo` command: one subcommand per job, parsed by tyro from typed signatures.

Each subcommand lives in testudo/commands/; heavy imports (zenoh, viser, matplotlib) happen
inside the commands, so `testudo check` starts fast. A user's mistake (bad scenario file, bad
flag value, missing file) ends as one line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import sys

import tyro

from testudo.commands import analysis, bench, check, dashboard, runtime, simulate
from testudo.errors import UserError
from testudo.scenario import ScenarioError

COMMANDS = {
    "check": check.check,
    "design": check.design,
    "simulate": simulate.simulate,
    "sweep": simulate.sweep,
    "run": runtime.run,
    "router": runtime.router,
    "agent": runtime.agent,
    "proxy": runtime.proxy,
    "clock": runtime.clock,
    "record": runtime.record,
    "attack": runtime.attack,
    "dashboard": dashboard.dashboard,
    "analyze": analysis.analyze,
    "compare": analysis.compare,
    "bench": bench.bench,
}


def main(argv: list[str] | None = None) -> int:
    try:
        result = tyro.extras.subcommand_cli_from_dict(
            COMMANDS,
            prog="testudo",
            args=argv,
            description=__doc__.splitlines()[0],
            config=(tyro.conf.FlagCreatePairsOff,),  # `--json`, not `--json/--no-json`
        )
    except (ScenarioError, UserError) as exc:
        print(f"testudo: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("testudo: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
