"""testudo.read_run and testudo.analyze: a recorded run (run.mcap) read back and explained.

The analysis replays the agents' own code on the record (the neighbour predictor on the
recorded packets) and compares every figure with the scenario's theory (Theorem 1, the
precision horizon, the attack models' closed forms).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from testudo.analysis.export import export_csv
from testudo.analysis.metrics import analyse, blackout_errors
from testudo.analysis.plots import all_figures
from testudo.analysis.reader import RunData
from testudo.analysis.reader import read_run as _read
from testudo.analysis.report import write_html
from testudo.api.results import Analysis

RunPaths = str | Path | list[Path] | tuple[Path, ...]


def read_run(path: RunPaths, *, steps: slice | None = None) -> RunData:
    """One recorded run: run.mcap, several segment files of one run, or their folder.

    Args:
        path: the run's file, its segment files, or their folder.
        steps: slice(a, b) to read steps a..b-1 alone (rows 0..b-a-1, `first_step` a); a
            finished record's chunk indexes take the reader straight to them.

    Returns a RunData: its Trajectory (arrays x, z, x_hat, u [step, agent, component],
    attacked [step, agent]), the scenario, and the warnings of a salvaged file. RunFileError
    if it cannot be read, ArgumentError for a window outside the record's steps.
    """
    return _read(path, steps=steps)


def analyze(
    path: RunPaths | RunData,
    *,
    plots: Path | None = None,
    report: Path | None = None,
    export: Path | None = None,
) -> Analysis:
    """Every figure of one recorded run: formation, estimation, attacks, messages, Theorem 1.

    Args:
        path: what read_run takes, or a RunData already read.
        plots: write PNG figures into this directory.
        report: write one self-contained HTML report (tables, figures, scenario) to this file.
        export: write tidy CSV tables (states.csv, messages.csv) into this directory.

    Returns:
        An Analysis: `ms` (steps,), the Run, and the figures of `testudo analyze --json`.
    """
    data = path if isinstance(path, RunData) else read_run(path)
    blackout = blackout_errors(data)
    metrics = analyse(data, blackout=blackout)
    figures = all_figures(data, metrics, plots, blackout) if plots is not None else {}
    if report is not None:
        if figures:
            write_html(metrics, figures, data.scenario.text, report)
        else:
            with tempfile.TemporaryDirectory() as tmp:
                figs = all_figures(data, metrics, Path(tmp), blackout)
                write_html(metrics, figs, data.scenario.text, report)
    if export is not None:
        export_csv(data, export)
    return Analysis(run=data, metrics=metrics, blackout=blackout)
