"""The library: what the commands compute, as functions returning result objects.

`testudo.check`, `testudo.simulate`, ... are these (loaded on first use: `import testudo`
stays light). The commands (testudo/frontend/commands/) are thin printers of the results.
"""

from testudo.api.analyze import analyze as analyze
from testudo.api.analyze import read_run as read_run
from testudo.api.check import check as check
from testudo.api.check import design as design
from testudo.api.check import worst_case as worst_case
from testudo.api.results import Analysis as Analysis
from testudo.api.results import CheckReport as CheckReport
from testudo.api.results import Design as Design
from testudo.api.results import Run as Run
from testudo.api.results import RunData as RunData
from testudo.api.results import Simulation as Simulation
from testudo.api.results import Sweep as Sweep
from testudo.api.results import Trajectory as Trajectory
from testudo.api.results import WorstCase as WorstCase
from testudo.api.simulate import simulate as simulate
from testudo.api.sweep import sweep as sweep
