"""`testudo bench`: the speed figures, each against a baseline from the same run."""

from testudo.frontend.bench.figure import Context as Context
from testudo.frontend.bench.figure import Figure as Figure
from testudo.frontend.bench.figures import FIGURES as FIGURES
from testudo.frontend.bench.figures import machine as machine
from testudo.frontend.bench.figures import run_all as run_all
