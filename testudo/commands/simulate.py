"""`testudo simulate` and `testudo sweep`: in-process Monte Carlo of the closed loop with attacks.

Both run the batched engine (agents/batched.py), which equals the per-agent reference
(agents/simulate.py) run by run; `simulate --record` and `--engine reference` take the
reference path.
"""

from __future__ import annotations

import dataclasses
import itertools
import json as jsonlib
import sys
import time
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from testudo.errors import UserError
from testudo.scenario import NO_ATTACK, Scenario, load_scenario

ScenarioPath = Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="SCENARIO")]
MODES = ("predict", "hold", "none")


def noise_floor(ms: np.ndarray) -> float:
    """The level the mean-square error settles at: its mean over the last quarter of the run."""
    tail = ms[-max(1, len(ms) // 4) :]
    return float(np.mean(tail))


def is_diverged(ms: np.ndarray) -> bool:
    """Not finite, or the final error a million times the initial one."""
    return (not bool(np.all(np.isfinite(ms)))) or bool(ms[-1] > 1e6 * max(ms[0], 1e-12))


def monte_carlo(
    sc: Scenario,
    runs: int,
    *,
    engine: Literal["batched", "reference"] = "batched",
    fast_draws: bool = False,
    progress: bool = False,
    record: Path | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """[run, step] mean-square consensus errors and [run] attacked shares of `runs` runs."""
    from rich.console import Console
    from rich.progress import Progress

    total = runs * sc.run.steps * len(sc.agents)
    with Progress(transient=True, disable=not progress, console=Console(stderr=True)) as bar:
        task = bar.add_task("simulating", total=total)
        with np.errstate(over="ignore", invalid="ignore"):
            if engine == "batched":
                from agents.batched import simulate_batch

                res = simulate_batch(
                    sc,
                    runs,
                    draws="fast" if fast_draws else "reference",
                    on_progress=lambda done, _t: bar.update(task, completed=done),
                )
                return res.ms, res.attack_share
            from agents.simulate import consensus_error, offsets_of, record_run, run_once

            offsets = offsets_of(sc)
            ms, share = np.empty((runs, sc.run.steps)), np.empty(runs)
            for r in range(runs):
                tr = record_run(sc, record) if record is not None else run_once(sc, run=r)
                ms[r] = consensus_error(tr.z, offsets)
                share[r] = float(tr.attacked[:, 1:].mean())
                bar.advance(task, sc.run.steps * len(sc.agents))
            return ms, share


def simulate(
    scenario: ScenarioPath,
    /,
    *,
    runs: int = 1,
    steps: int | None = None,
    seed: int | None = None,
    json: bool = False,
    record: Path | None = None,
    engine: Literal["auto", "batched", "reference"] = "auto",
    fast_draws: bool = False,
) -> int:
    """In-process Monte Carlo of the whole closed loop with attacks.

    Args:
        scenario: the scenario TOML file.
        runs: Monte Carlo runs (independent noise and attack draws, one seed).
        steps: override the scenario's run.steps.
        seed: override the scenario's run.seed.
        json: print the results as JSON (key ms_consensus_error: one number per step).
        record: with --runs 1, write the runtime's MCAP channels to this file.
        engine: "batched" (vectorised over runs), "reference" (the per-agent cores, filterpy)
            or "auto" (batched unless --record). Both give the same numbers.
        fast_draws: batched engine only: draw all noise from one generator (faster; not the
            agents' own streams, so not comparable run by run with `testudo run`).
    """
    if runs < 1:
        raise UserError(f"--runs: must be at least 1, got {runs}")
    if record is not None and runs != 1:
        raise UserError("--record: needs --runs 1 (one recorded run)")
    if record is not None and engine == "batched":
        raise UserError("--record: records the reference path; drop --engine batched")
    if fast_draws and engine == "reference":
        raise UserError("--fast-draws: only the batched engine has fast draws")
    sc = load_scenario(scenario).with_overrides(steps=steps, seed=seed)
    chosen = "reference" if record is not None or engine == "reference" else "batched"
    big = runs * sc.run.steps * len(sc.agents) > 200_000
    t0 = time.perf_counter()
    ms_runs, share = monte_carlo(
        sc, runs, engine=chosen, fast_draws=fast_draws, progress=big and not json, record=record
    )
    elapsed = time.perf_counter() - t0
    result = _summary(sc, ms_runs, float(share.mean()))
    result.update(
        engine=chosen,
        draws="fast" if fast_draws else "reference",
        elapsed_s=elapsed,
        agent_steps_per_s=runs * sc.run.steps * len(sc.agents) / max(elapsed, 1e-9),
    )
    if json:
        jsonlib.dump(result, sys.stdout, allow_nan=True)
        sys.stdout.write("\n")
    else:
        _print_table(sc, result)
    return 0


def _summary(sc: Scenario, ms_runs: np.ndarray, attack_rate: float) -> dict:
    from agents.theory import effective_attack_rate

    runs = ms_runs.shape[0]
    with np.errstate(over="ignore", invalid="ignore"):
        ms = ms_runs.mean(axis=0)
        tail = max(1, sc.run.steps // 4)
        floors = ms_runs[:, -tail:].mean(axis=1)
        if runs > 1:
            se = ms_runs.std(axis=0, ddof=1) / np.sqrt(runs)
            floor_se = float(floors.std(ddof=1) / np.sqrt(runs))
    return {
        "scenario": sc.name,
        "runs": runs,
        "steps": sc.run.steps,
        "seed": sc.run.seed,
        "compensation": sc.compensation,
        "ms_consensus_error": [float(v) for v in ms],
        "ms_std_error": [float(v) for v in se] if runs > 1 else None,
        "noise_floor": noise_floor(ms),
        "noise_floor_std_error": floor_se if runs > 1 else None,
        "final": float(ms[-1]),
        "diverged": is_diverged(ms),
        "attack_rate_nominal": sc.attack.probability,
        "attack_rate_effective": effective_attack_rate(sc.attack.probability, sc.attack.max_burst),
        "attack_rate_measured": attack_rate,
    }


def _print_table(sc: Scenario, res: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    ms = res["ms_consensus_error"]
    se = res["ms_std_error"]
    T = len(ms)
    table = Table(title=f"{sc.name}: mean-square consensus error over {res['runs']} run(s)")
    table.add_column("steps")
    table.add_column("E||z_i - z_0 - f_i||^2", justify="right")
    if se is not None:
        table.add_column("± std error", justify="right")
    for lo, hi in _windows(T):
        row = [f"{lo}..{hi - 1}", f"{np.mean(ms[lo:hi]):.4g}"]
        if se is not None:
            row.append(f"{np.sqrt(np.mean(np.square(se[lo:hi]))):.2g}")
        table.add_row(*row)
    console = Console()
    console.print(table)
    console.print(
        f"attack rate: nominal {res['attack_rate_nominal']:.3f}, effective "
        f"{res['attack_rate_effective']:.3f}, measured {res['attack_rate_measured']:.3f}"
    )
    console.print(
        f"{res['engine']} engine: {res['elapsed_s']:.2f} s, "
        f"{res['agent_steps_per_s']:.3g} agent-steps/s"
    )
    if res["diverged"]:
        console.print(f"verdict: DIVERGES (final error {res['final']:.3g})")
    else:
        pm = (
            "" if res["noise_floor_std_error"] is None else f" ± {res['noise_floor_std_error']:.2g}"
        )
        console.print(
            f"verdict: settles at a noise floor of {res['noise_floor']:.4g}{pm} "
            "(mean of the last quarter; a floor, not zero)"
        )


def _windows(T: int) -> list[tuple[int, int]]:
    edges = sorted({0, T // 10, T // 4, T // 2, 3 * T // 4, T})
    return [(a, b) for a, b in itertools.pairwise(edges) if b > a]


# ---------------------------------------------------------------------------------------------
# sweep


def parse_alpha(text: str) -> list[float]:
    """ "a:b:n" (n evenly spaced values from a to b inclusive) or a comma list, all in [0, 1]."""
    try:
        if ":" in text:
            lo, hi, count = text.split(":")
            if int(count) < 1:
                raise ValueError
            values = [float(v) for v in np.linspace(float(lo), float(hi), int(count))]
        else:
            values = [float(v) for v in text.split(",")]
    except ValueError:
        raise UserError(
            f"--alpha: expected START:STOP:COUNT or a comma list, got {text!r}"
        ) from None
    if not all(0.0 <= v <= 1.0 for v in values):
        raise UserError(f"--alpha: probabilities must lie in [0, 1], got {text!r}")
    return values


def parse_bursts(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",")]
    except ValueError:
        raise UserError(
            f"--max-burst: expected a comma list of whole numbers, got {text!r}"
        ) from None
    if any(v < 0 for v in values):
        raise UserError(f"--max-burst: must be >= 0, got {text!r}")
    return values


def sweep_grid(
    sc: Scenario,
    alphas: list[float],
    bursts: list[int],
    modes: list[str],
    runs: int,
    *,
    on_cell=None,
) -> dict:
    """Noise floor and divergence over (mode, alpha, d), every cell on the same draws.

    Common random numbers: one set of reference draws serves every cell, so differences
    between cells come from the attack settings, not from sampling noise.
    """
    from agents.batched import reference_draws, simulate_batch
    from agents.theory import effective_attack_rate

    base = sc.attack
    if base == NO_ATTACK:  # no [attack] section: let the Bernoulli attack reach everyone
        base = dataclasses.replace(base, targets=tuple(a.id for a in sc.agents[1:]))
    draws = reference_draws(sc, range(runs))
    out: dict = {
        "scenario": sc.name,
        "runs": runs,
        "steps": sc.run.steps,
        "seed": sc.run.seed,
        "alpha": alphas,
        "max_burst": bursts,
        "attack_rate_effective": [[effective_attack_rate(a, d) for d in bursts] for a in alphas],
        "modes": {},
    }
    for mode in modes:
        floor = np.empty((len(alphas), len(bursts)))
        diverged = np.zeros_like(floor, dtype=bool)
        for (i, a), (j, d) in itertools.product(enumerate(alphas), enumerate(bursts)):
            cell = dataclasses.replace(
                sc,
                attack=dataclasses.replace(base, probability=a, max_burst=d),
                compensation=mode,
            )
            with np.errstate(over="ignore", invalid="ignore"):
                ms = simulate_batch(cell, runs, draws=draws).ms.mean(axis=0)
            floor[i, j], diverged[i, j] = noise_floor(ms), is_diverged(ms)
            if on_cell is not None:
                on_cell()
        out["modes"][mode] = {
            "noise_floor": [[_finite(v) for v in row] for row in floor],
            "diverged": diverged.tolist(),
        }
    return out


def _finite(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def sweep(
    scenario: ScenarioPath,
    /,
    *,
    alpha: str = "0:0.9:10",
    max_burst: str = "1,2,4,8",
    runs: int = 100,
    steps: int | None = None,
    seed: int | None = None,
    modes: str = "predict,hold,none",
    plots: Path | None = None,
    json: bool = False,
) -> int:
    """The noise floor over a grid of attack settings, per compensation mode: where the
    formation breaks.

    Args:
        scenario: the scenario TOML file (its scope, targets and schedules are kept).
        alpha: attack probabilities, START:STOP:COUNT (inclusive) or a comma list.
        max_burst: the burst bounds d, a comma list.
        runs: Monte Carlo runs per cell (the same draws in every cell).
        steps: override the scenario's run.steps.
        seed: override the scenario's run.seed.
        modes: compensation modes to sweep, a comma list of predict, hold, none.
        plots: write one heat map per mode to this directory (sweep-MODE.png).
        json: print the grid as JSON (noise_floor[alpha][d], null where not finite).
    """
    alphas, bursts = parse_alpha(alpha), parse_bursts(max_burst)
    mode_list = [m.strip() for m in modes.split(",")]
    bad = [m for m in mode_list if m not in MODES]
    if bad:
        raise UserError(f"--modes: {bad[0]!r} is not one of {', '.join(MODES)}")
    if runs < 1:
        raise UserError(f"--runs: must be at least 1, got {runs}")
    sc = load_scenario(scenario).with_overrides(steps=steps, seed=seed)
    from rich.console import Console
    from rich.progress import Progress

    cells = len(alphas) * len(bursts) * len(mode_list)
    with Progress(transient=True, disable=json, console=Console(stderr=True)) as bar:
        task = bar.add_task("sweeping", total=cells)
        result = sweep_grid(sc, alphas, bursts, mode_list, runs, on_cell=lambda: bar.advance(task))
    if plots is not None:
        result["plots"] = [str(p) for p in write_heatmaps(result, plots)]
    if json:
        jsonlib.dump(result, sys.stdout)
        sys.stdout.write("\n")
    else:
        _print_sweep(result)
    return 0


def _print_sweep(res: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    for mode, grid in res["modes"].items():
        table = Table(
            title=f"{res['scenario']}: noise floor, compensation {mode!r}, {res['runs']} runs"
        )
        table.add_column("alpha \\ d")
        for d in res["max_burst"]:
            table.add_column(str(d), justify="right")
        for a, row, div in zip(res["alpha"], grid["noise_floor"], grid["diverged"], strict=True):
            cells = [
                "[red]diverges[/red]" if bad else f"{v:.3g}"
                for v, bad in zip(row, div, strict=True)
            ]
            table.add_row(f"{a:.2f}", *cells)
        console.print(table)
    for p in res.get("plots", []):
        console.print(f"wrote {p}")


def write_heatmaps(res: dict, directory: Path) -> list[Path]:
    """One heat map of log10(noise floor) over (alpha, d) per mode; diverged cells marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory.mkdir(parents=True, exist_ok=True)
    alphas, bursts = res["alpha"], res["max_burst"]
    finite = [
        v
        for g in res["modes"].values()
        for row, div in zip(g["noise_floor"], g["diverged"], strict=True)
        for v, bad in zip(row, div, strict=True)
        if v is not None and not bad and v > 0
    ]
    # One colour scale for all modes, so the figures compare at a glance.
    lo, hi = (np.log10(min(finite)), np.log10(max(finite))) if finite else (0.0, 1.0)
    paths = []
    for mode, g in res["modes"].items():
        floor = np.array([[np.nan if v is None else v for v in row] for row in g["noise_floor"]])
        div = np.array(g["diverged"])
        with np.errstate(divide="ignore", invalid="ignore"):
            img = np.where(div | ~(floor > 0), np.nan, np.log10(floor))
        fig, ax = plt.subplots(figsize=(max(5.0, 1.5 + 0.9 * len(bursts)), 1.5 + 0.4 * len(alphas)))
        cmap = plt.get_cmap("viridis").with_extremes(bad="0.85")  # diverged: grey, red x
        mesh = ax.imshow(img, origin="lower", aspect="auto", cmap=cmap, vmin=lo, vmax=hi)
        for i, j in zip(*np.nonzero(div), strict=True):
            ax.text(j, i, "x", ha="center", va="center", color="red", fontweight="bold")
        ax.set_xticks(range(len(bursts)), [str(d) for d in bursts])
        ax.set_yticks(range(len(alphas)), [f"{a:.2f}" for a in alphas])
        ax.set_xlabel("max burst d")
        ax.set_ylabel("attack probability alpha")
        ax.set_title(f"{res['scenario']}\ncompensation {mode!r} (x: diverges)", fontsize=10)
        fig.colorbar(mesh, ax=ax, label="log10 noise floor")
        fig.tight_layout()
        path = directory / f"sweep-{mode}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths
