"""tyro's annotations for the commands people type (not the roles the launcher starts).

Kept apart from testudo/commands/flags.py so that a role process (proxy, clock, recorder,
router, agent) does not import tyro: the launcher's argv is parsed by testudo/commands/argv.py
(issue 12: tyro cost ~160 ms of each role's start-up, import and parser).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import tyro

ScenarioArg = Annotated[
    Path,
    tyro.conf.Positional,
    tyro.conf.arg(metavar="SCENARIO", help="a scenario file, or a shipped scenario's name"),
]
EndpointList = Annotated[tuple[str, ...], tyro.conf.UseAppendAction]
