"""`testudo compare`: several runs side by side in one table, recorded or simulated here.

Each input is a record (run.mcap, or a run's folder of segments) or a scenario (a file or a
shipped scenario's name). A scenario is simulated here on the per-agent reference loop and
recorded, exactly as `testudo simulate --record` would (into --out, or a temporary folder), so
that both kinds go through the one reader and the one set of metrics
(testudo.analysis.metrics). `--attack FILE` puts FILE's [attack] table into every scenario: the
same attack, and with one seed the same attack draws, for every controller compared.

The table's rows are testudo.analysis.metrics.COMPARE_ROWS, one (name, function of a run's
metrics) pair each: a new metric is one more pair there.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path
from typing import Annotated

import numpy as np
import tomlkit
import tyro
from rich.console import Console
from rich.table import Table

from testudo.analysis.metrics import analyse, compare_table
from testudo.analysis.plots import figure_compare
from testudo.analysis.reader import read_run
from testudo.frontend.errors import UsageError
from testudo.model.messages import json_text
from testudo.model.scenario import Scenario, load_scenario, parse_scenario
from testudo.network.simulated import record_run

Inputs = Annotated[
    tuple[str, ...],
    tyro.conf.Positional,
    tyro.conf.arg(metavar="RUN.mcap|SCENARIO"),
]


def is_record(text: str) -> bool:
    """A record: an .mcap file, or a folder (a run's segments); anything else is a scenario."""
    p = Path(text)
    return p.suffix == ".mcap" or p.is_dir()


def with_attack(sc: Scenario, attack_file: Path) -> Scenario:
    """`sc` with the [attack] table of `attack_file` (a scenario file) in place of its own."""
    source = load_scenario(attack_file)  # checked as a whole scenario first
    table = tomlkit.parse(source.text).get("attack")
    if table is None:
        raise UsageError(f"--attack {attack_file}: has no [attack] table")
    doc = tomlkit.parse(sc.text)
    doc["attack"] = table
    return parse_scenario(tomlkit.dumps(doc), sc.path)


def compare(
    inputs: Inputs,
    /,
    *,
    attack: Path | None = None,
    steps: int | None = None,
    seed: int | None = None,
    out: Path | None = None,
    plots: Path | None = None,
    json: bool = False,
) -> int:
    """Compare runs side by side: records, and scenarios simulated here (e.g. three
    controllers, or predict vs hold vs none, under one attack).

    Args:
        inputs: two or more records (run.mcap, or a run's folder) or scenarios (a file or a
            shipped scenario's name), in any mix.
        attack: a scenario file whose [attack] table every scenario input gets (the same
            attack for all); records keep theirs.
        steps: override run.steps of the scenario inputs.
        seed: override run.seed of the scenario inputs.
        out: keep the records of the scenario inputs in this folder (NAME.mcap).
        plots: write compare.png (the formation errors overlaid) into this directory.
        json: print the metrics of every run as JSON ({"runs": [...]}).
    """
    if len(inputs) < 2:
        raise UsageError("compare: give at least two runs or scenarios")
    if attack is not None and all(is_record(i) for i in inputs):
        raise UsageError("--attack: applies to scenario inputs, and every input is a record")
    results, labels = [], []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(out) if out is not None else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        taken: set[Path] = set()
        for n, item in enumerate(inputs):
            if is_record(item):
                path = Path(item)
            else:
                path = _simulated(item, n, folder, taken, attack, steps, seed)
            data = read_run([path])
            for w in data.warnings:
                print(f"testudo: warning: {w}", file=sys.stderr)
            results.append(analyse(data))
            name = path.stem if path.is_file() else path.name
            det = data.scenario.detector.kind  # the detector's columns: COMPARE_ROWS
            extra = f", {det} detector" if det != "none" else ""
            labels.append(f"{name} ({data.scenario.compensation}{extra})")
    if plots is not None:
        series = [
            np.array([np.nan if v is None else v for v in r["ms_consensus_error"]]) for r in results
        ]
        figure_compare(labels, series, [r["dt"] for r in results], Path(plots) / "compare.png")
    if json:
        print(json_text({"runs": results}))
        return 0
    table = Table(title="runs side by side")
    table.add_column("metric")
    for label in labels:
        table.add_column(label, justify="right")
    for name, values in compare_table(results):
        table.add_row(name, *[_cell(v) for v in values])
    Console(width=max(120, shutil.get_terminal_size((120, 40)).columns)).print(table)
    if plots is not None:
        print(f"figure: {Path(plots) / 'compare.png'}")
    if out is not None:
        print(f"records: {out}")
    return 0


def _simulated(
    item: str,
    n: int,
    folder: Path,
    taken: set[Path],
    attack: Path | None,
    steps: int | None,
    seed: int | None,
) -> Path:
    """Simulate scenario `item` (with --attack, --steps, --seed) into folder/NAME.mcap."""
    sc = load_scenario(item)
    if attack is not None:
        sc = with_attack(sc, attack)
    sc = sc.with_overrides(steps=steps, seed=seed)
    path = folder / f"{sc.name}.mcap"
    if path in taken:  # the same scenario twice (or two of one name): keep both
        path = folder / f"{sc.name}-{n}.mcap"
    taken.add(path)
    record_run(sc, path, run_id=f"compare{n}")
    return path


def _cell(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
