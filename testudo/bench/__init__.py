"""`testudo bench`: the speed figures, each against a baseline from the same run."""

from testudo.bench.figure import Context as Context
from testudo.bench.figure import Figure as Figure
from testudo.bench.figures import FIGURES as FIGURES
from testudo.bench.figures import machine as machine
from testudo.bench.figures import run_all as run_all
