"""Post-hoc analysis of recorded runs (run.mcap): metrics, figures, reports, exports."""

from testudo.analysis.export import export_csv as export_csv
from testudo.analysis.metrics import analyse as analyse
from testudo.analysis.metrics import blackout_errors as blackout_errors
from testudo.analysis.metrics import compare_table as compare_table
from testudo.analysis.metrics import formation_errors as formation_errors
from testudo.analysis.metrics import longest_run as longest_run
from testudo.analysis.plots import all_figures as all_figures
from testudo.analysis.plots import figure_compare as figure_compare
from testudo.analysis.plots import plane_positions as plane_positions
from testudo.analysis.reader import RunData as RunData
from testudo.analysis.reader import read_run as read_run
from testudo.analysis.report import write_html as write_html
