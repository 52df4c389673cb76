"""Post-hoc analysis of recorded runs (run.mcap): metrics, figures, reports, exports.

The package re-exports only the reader and the CSV export, which need numpy and mcap alone:
the launcher imports the reader for its summary, and importing this package must not cost
every run SciPy (testudo.analysis.metrics) and matplotlib (testudo.analysis.plots, .report),
about 1.6 s. Import those from their modules.
"""

from testudo.analysis.export import export_csv as export_csv
from testudo.analysis.reader import RunData as RunData
from testudo.analysis.reader import read_run as read_run
