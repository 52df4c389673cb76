"""`testudo analyze`: prints testudo.analyze (testudo/api/analyze.py) for a finished run."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path
from typing import Annotated

import tyro
from rich import box
from rich.console import Console
from rich.table import Table

from testudo.analysis.attack_report import report_rows
from testudo.analysis.detector_report import detector_rows
from testudo.analysis.report import (
    AGENT_HEADERS,
    agent_rows,
    summary_rows,
    timing_rows,
    window_headers,
    window_rows,
)
from testudo.api.analyze import analyze as analyze_run
from testudo.api.analyze import read_run
from testudo.frontend.commands.arg_types import as_flags
from testudo.model.messages import json_text

RunPaths = Annotated[tuple[Path, ...], tyro.conf.Positional, tyro.conf.arg(metavar="RUN.mcap")]


def window(text: str) -> slice:
    """`--steps A:B` as slice(A, B); what is not two integers is passed on as text, and the
    reader names it with the record's steps."""
    parts = text.split(":")
    if len(parts) != 2:
        return slice(text, None)
    a, b = (int(p) if p.strip().lstrip("-").isdigit() else p for p in parts)
    return slice(a, b)


def _warn(run) -> None:
    for w in run.warnings:
        print(f"testudo: warning: {w}", file=sys.stderr)


def analyze(
    run: RunPaths,
    /,
    *,
    json: bool = False,
    plots: Path | None = None,
    report: Path | None = None,
    export: Path | None = None,
    steps: str | None = None,
) -> int:
    """Analyse one recorded run: formation, estimation, attacks, messages, Theorem 1.

    Args:
        run: run.mcap, or several segment files of one run, or a directory holding them.
        json: print every number as JSON (ms_consensus_error per step, per_agent, ...).
        plots: write PNG figures into this directory.
        report: write one self-contained HTML report (tables, figures, scenario) to this file.
        export: write tidy CSV tables (states.csv, messages.csv) into this directory.
        steps: A:B to analyse steps A..B-1 alone; a finished record's chunk indexes take the
            reader straight to them, so a window of a very long run reads in its own time.
    """
    with as_flags():
        data = read_run(list(run), steps=None if steps is None else window(steps))
    _warn(data)
    metrics = analyze_run(data, plots=plots, report=report, export=export).to_dict()
    if json:
        print(json_text(metrics))
    else:
        _print_run(metrics)
        for label, p in (("figures", plots), ("report", report), ("tables", export)):
            if p is not None:
                print(f"{label}: {p}")
    return 0


def _print_run(m: dict) -> None:
    console = Console(width=max(120, _columns()))
    for title, headers, rows in (
        (f"run {m['run_id']}", ("", ""), summary_rows(m)),
        ("mean-square formation error ||z_i - z_0 - f_i||^2", window_headers(m), window_rows(m)),
        ("per agent", AGENT_HEADERS, agent_rows(m)),
        ("fault models", ("", ""), report_rows(m["attack_models"])),
        ("deception and detection (against the record's ground truth)", ("", ""), detector_rows(m)),
        ("timing", ("", ""), timing_rows(m)),
    ):
        if not rows:
            continue
        table = Table(title=title, show_header=any(headers), box=box.SIMPLE_HEAD, padding=(0, 1))
        for c, h in enumerate(headers):
            table.add_column(h, justify="left" if c == 0 else "right", no_wrap=True)
        for r in rows:
            table.add_row(*r)
        console.print(table)


def _columns() -> int:
    return shutil.get_terminal_size((120, 40)).columns
