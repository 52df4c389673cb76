"""testudo: a networked testbed for multi-agent formation control under network attacks.

The public API. It stays light (no scipy, filterpy or zenoh), because every process of a run
imports this package first. A controller of one's own implements testudo.Controller
(docs/controllers.md).
"""

from testudo.controller import Controller as Controller
from testudo.controller import ControllerContext as ControllerContext
from testudo.controller import NeighbourView as NeighbourView
from testudo.controller import Observation as Observation
from testudo.errors import ControllerError as ControllerError
from testudo.errors import ScenarioError as ScenarioError
from testudo.errors import TestudoError as TestudoError
from testudo.scenario import Scenario as Scenario
from testudo.scenario import find_scenario as find_scenario
from testudo.scenario import load_scenario as load_scenario
from testudo.scenario import parse_scenario as parse_scenario
from testudo.scenario import shipped_scenarios as shipped_scenarios

__version__ = "0.1.0"
