"""testudo: a networked testbed for multi-agent formation control under DoS attacks."""

from testudo.errors import UserError as UserError
from testudo.scenario import Scenario as Scenario
from testudo.scenario import ScenarioError as ScenarioError
from testudo.scenario import load_scenario as load_scenario
from testudo.scenario import parse_scenario as parse_scenario

__version__ = "0.1.0"
