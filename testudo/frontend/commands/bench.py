"""`testudo bench`: testudo's speed figures, each with a baseline measured in the same run."""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from testudo.frontend.bench import FIGURES, Context, machine, realtime_path, run_all
from testudo.model.messages import json_text
from testudo.model.scenario import find_scenario


def bench(
    *, json: bool = False, quick: bool = False, scenario: Path | None = None, realtime: bool = False
) -> int:
    """Measure testudo's speed: every figure with its baseline and the ratio.

    Figures whose part is not built yet print as "not measured" (null in JSON). No
    thresholds are enforced: the targets are in the notes.

    Args:
        json: print the figures as JSON: one top-level key per figure (its value) plus
            "figures" (value, baseline, ratio, unit, note) and "machine".
        quick: a smoke test of smaller runs (about 4 minutes on 2 cores, a 10,000-step soak).
        scenario: the scenario for the Monte Carlo figures (default: the 7-agent
            scenarios/paper-example-1-designed.toml).
        realtime: only a quick real-time calibration (about 30 s): the shortest period
            formation-wedge holds on this machine (50, 20, 10, 5, 2, 1 ms tried, one second
            each, until one fails).
    """
    if realtime:
        return _calibrate(json)
    path = find_scenario(scenario or "paper-example-1-designed")
    ctx = Context(quick=quick, scenario=path)
    t0 = time.perf_counter()
    with Console(stderr=True).status("benchmarking", spinner="dots") as status:
        figures = run_all(ctx, on_figure=lambda key: status.update(f"measuring {key}"))
    info = machine()
    result: dict = {key: (None if f is None else f.value) for key, f in figures.items()}
    result["figures"] = {
        k: None if f is None else dataclasses.asdict(f) for k, f in figures.items()
    }
    result["machine"] = info
    result["quick"] = quick
    result["elapsed_s"] = time.perf_counter() - t0
    if "mc" in ctx.cache:
        result["monte_carlo"] = ctx.cache["mc"]
    if json:
        print(json_text(result))
    else:
        _print(figures, info, result["elapsed_s"], quick)
    return 0


def _calibrate(as_json: bool) -> int:
    t0 = time.perf_counter()
    status = Console(stderr=True).status("calibrating real time", spinner="dots")
    with tempfile.TemporaryDirectory(prefix="testudo-calibrate-") as tmp, status:
        got = realtime_path.calibrate(Path(tmp))
    got["load_average_1min"] = machine()["load_average_1min"]
    got["elapsed_s"] = time.perf_counter() - t0
    if as_json:
        print(json_text(got))
        return 0
    rates = ", ".join(f"{p} ms: {r:.3f}" for p, r in got["late_rates"].items())
    best = got["shortest_period_ms"]
    if best is None:
        head = "this machine holds none of the periods tried"
    else:
        p50, p99 = got["testbed_latency_ms_p50"], got["testbed_latency_ms_p99"]
        head = (f"this machine holds {best:g} ms (testbed latency p50 {p50:.3g} ms, "
                f"p99 {p99:.3g} ms there)")  # fmt: skip
    print(f"testudo bench --realtime: {head}; formation-wedge, under 1 % late on every link "
          f"and no step missed; late rates {rates}; load {got['load_average_1min']}, "
          f"took {got['elapsed_s']:.0f} s")  # fmt: skip
    return 0


def _print(figures: dict, info: dict, elapsed: float, quick: bool) -> None:
    table = Table(title=f"testudo bench{' --quick' if quick else ''}")
    table.add_column("figure", no_wrap=True)
    table.add_column("value", justify="right", no_wrap=True)
    table.add_column("baseline (same run)")
    table.add_column("ratio", justify="right", no_wrap=True)
    table.add_column("note")
    section = None
    for key, (sec, _fn) in FIGURES.items():
        if sec != section:
            table.add_row(f"[bold]{sec}[/bold]")
            section = sec
        f = figures[key]
        if f is None:
            table.add_row(key, "—", "", "", "not measured: not built yet")
            continue
        base = "" if f.baseline is None else f"{f.baseline:.4g} ({f.baseline_name})"
        ratio = "" if f.ratio is None else f"{f.ratio:.3g}"
        table.add_row(key, f"{f.value:.4g} {f.unit}", base, ratio, f.note)
    console = Console()
    console.print(table)
    console.print(
        f"machine: {info['cpu']}, {info['cores']} cores, {info['memory_gib']} GiB, "
        f"load {info['load_average_1min']}, Python {info['python']}, numpy {info['numpy']}; "
        f"bench took {elapsed:.1f} s"
    )
