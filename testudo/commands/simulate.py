"""`testudo simulate`: in-process Monte Carlo of the closed loop with attacks."""

from __future__ import annotations

import itertools
import json as jsonlib
import sys
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from testudo.errors import UserError
from testudo.scenario import load_scenario

ScenarioPath = Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="SCENARIO")]


def noise_floor(ms: np.ndarray) -> float:
    """The level the mean-square error settles at: its mean over the last quarter of the run."""
    tail = ms[-max(1, len(ms) // 4) :]
    return float(np.mean(tail))


def simulate(
    scenario: ScenarioPath,
    /,
    *,
    runs: int = 1,
    steps: int | None = None,
    seed: int | None = None,
    json: bool = False,
    record: Path | None = None,
) -> int:
    """In-process Monte Carlo of the whole closed loop with attacks.

    Args:
        scenario: the scenario TOML file.
        runs: Monte Carlo runs (independent noise and attack draws, one seed).
        steps: override the scenario's run.steps.
        seed: override the scenario's run.seed.
        json: print the results as JSON (key ms_consensus_error: one number per step).
        record: with --runs 1, write the runtime's MCAP channels to this file.
    """
    from agents.simulate import consensus_error, offsets_of, record_run, run_once

    if runs < 1:
        raise UserError(f"--runs: must be at least 1, got {runs}")
    if record is not None and runs != 1:
        raise UserError("--record: needs --runs 1 (one recorded run)")
    sc = load_scenario(scenario).with_overrides(steps=steps, seed=seed)
    offsets = offsets_of(sc)
    total = np.zeros(sc.run.steps)
    attacked = 0.0
    from rich.progress import Progress

    with Progress(transient=True, disable=json or runs < 20, console=None) as bar:
        task = bar.add_task("simulating", total=runs)
        for r in range(runs):
            tr = record_run(sc, record) if record is not None else run_once(sc, run=r)
            with np.errstate(over="ignore", invalid="ignore"):
                total += consensus_error(tr.z, offsets)
            attacked += float(tr.attacked[:, 1:].mean())
            bar.advance(task)
    ms = total / runs
    result = _summary(sc, ms, attacked / runs, runs)
    if json:
        jsonlib.dump(result, sys.stdout, allow_nan=True)
        sys.stdout.write("\n")
    else:
        _print_table(sc, result)
    return 0


def _summary(sc, ms: np.ndarray, attack_rate: float, runs: int) -> dict:
    from agents.theory import effective_attack_rate

    floor = noise_floor(ms)
    finite = bool(np.all(np.isfinite(ms)))
    diverged = (not finite) or ms[-1] > 1e6 * max(ms[0], 1e-12)
    return {
        "scenario": sc.name,
        "runs": runs,
        "steps": sc.run.steps,
        "seed": sc.run.seed,
        "compensation": sc.compensation,
        "ms_consensus_error": [float(v) for v in ms],
        "noise_floor": floor,
        "final": float(ms[-1]),
        "diverged": bool(diverged),
        "attack_rate_nominal": sc.attack.probability,
        "attack_rate_effective": effective_attack_rate(sc.attack.probability, sc.attack.max_burst),
        "attack_rate_measured": attack_rate,
    }


def _print_table(sc, res: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    ms = res["ms_consensus_error"]
    T = len(ms)
    table = Table(title=f"{sc.name}: mean-square consensus error over {res['runs']} run(s)")
    table.add_column("steps")
    table.add_column("E||z_i - z_0 - f_i||^2", justify="right")
    for lo, hi in _windows(T):
        table.add_row(f"{lo}..{hi - 1}", f"{np.mean(ms[lo:hi]):.4g}")
    console = Console()
    console.print(table)
    console.print(
        f"attack rate: nominal {res['attack_rate_nominal']:.3f}, effective "
        f"{res['attack_rate_effective']:.3f}, measured {res['attack_rate_measured']:.3f}"
    )
    if res["diverged"]:
        console.print(f"verdict: DIVERGES (final error {res['final']:.3g})")
    else:
        console.print(
            f"verdict: settles at a noise floor of {res['noise_floor']:.4g} "
            "(mean of the last quarter; a floor, not zero)"
        )


def _windows(T: int) -> list[tuple[int, int]]:
    edges = sorted({0, T // 10, T // 4, T // 2, 3 * T // 4, T})
    return [(a, b) for a, b in itertools.pairwise(edges) if b > a]


def sweep() -> int:
    """Sweep attack settings (not built yet)."""
    from testudo.commands._todo import not_yet

    return not_yet("sweep")
