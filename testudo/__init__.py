"""testudo: a networked testbed for multi-agent formation control under network attacks.

The public API: build a Scenario (a file, `Scenario.from_arrays`, `scenario.replace`), then
`check`, `design`, `simulate` or `sweep` it, or `read_run` and `analyze` a recorded run; each
returns a frozen result object (`to_dict()` is the command's --json, `to_pandas()` tidy
frames). A controller of one's own implements testudo.Controller (docs/controllers.md), an attacker
testudo.Attacker (docs/attackers.md).
Importing testudo stays light (no scipy, filterpy or zenoh): every process of a run imports
it first, so the functions load on first use (PEP 562).
"""

import importlib
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _version
from typing import Any

from testudo.model.attacker import AttackAction as AttackAction
from testudo.model.attacker import Attacker as Attacker
from testudo.model.attacker import AttackerContext as AttackerContext
from testudo.model.attacker import AttackView as AttackView
from testudo.model.attacker import PacketView as PacketView
from testudo.model.controller import Controller as Controller
from testudo.model.controller import ControllerContext as ControllerContext
from testudo.model.controller import NeighbourView as NeighbourView
from testudo.model.controller import Observation as Observation
from testudo.model.errors import ArgumentError as ArgumentError
from testudo.model.errors import AttackerError as AttackerError
from testudo.model.errors import ControllerError as ControllerError
from testudo.model.errors import ScenarioError as ScenarioError
from testudo.model.errors import TestudoError as TestudoError
from testudo.model.scenario import Scenario as Scenario
from testudo.model.scenario import find_scenario as find_scenario
from testudo.model.scenario import load_scenario as load_scenario
from testudo.model.scenario import parse_scenario as parse_scenario
from testudo.model.scenario import shipped_scenarios as shipped_scenarios

try:
    __version__ = _version("testudo")
except PackageNotFoundError:  # a checkout on sys.path, not installed
    __version__ = "0.0.0+unknown"

# name -> the module of testudo.api that defines it, imported on first access
_LAZY = {
    "check": "check", "design": "check", "simulate": "simulate", "sweep": "sweep",
    "read_run": "analyze", "analyze": "analyze", "CheckReport": "results", "Design": "results",
    "Simulation": "results", "Sweep": "results", "Run": "results", "Analysis": "results",
    "worst_case": "check", "WorstCase": "results", "RunData": "results", "Trajectory": "results",
}  # fmt: skip

__all__ = [
    "Analysis", "ArgumentError", "AttackAction", "AttackView", "Attacker", "AttackerContext",
    "AttackerError", "CheckReport", "Controller", "ControllerContext", "ControllerError", "Design",
    "NeighbourView", "Observation", "PacketView", "Run", "RunData", "Scenario", "ScenarioError",
    "Simulation", "Sweep", "TestudoError", "Trajectory", "WorstCase", "__version__", "analyze",
    "check", "design", "find_scenario", "load_scenario", "parse_scenario", "read_run",
    "shipped_scenarios", "simulate", "sweep", "worst_case",
]  # fmt: skip


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module 'testudo' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"testudo.api.{_LAZY[name]}"), name)
    globals()[name] = value  # once: the next access is a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
