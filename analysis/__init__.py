"""Post-hoc analysis of recorded runs (run.mcap): metrics, figures, reports, exports."""

from analysis.export import export_csv as export_csv
from analysis.metrics import analyse as analyse
from analysis.metrics import blackout_errors as blackout_errors
from analysis.metrics import compare_table as compare_table
from analysis.metrics import formation_errors as formation_errors
from analysis.metrics import longest_run as longest_run
from analysis.plots import all_figures as all_figures
from analysis.plots import figure_compare as figure_compare
from analysis.plots import plane_positions as plane_positions
from analysis.reader import RunData as RunData
from analysis.reader import read_run as read_run
from analysis.report import write_html as write_html
