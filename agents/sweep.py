"""Sweeps: the error floor over a grid of attack settings, per compensation mode.

Every cell runs the batched engine (testudo.agents.batched) on the same reference draws
(common random numbers), so differences between cells come from the attack settings, not
from sampling noise. A scenario with its own [protocol] controller (testudo.model.controller) runs
each cell on the per-agent reference loop instead (absolute frame), whose run r draws the
agents' own streams: the same draws in every cell again. With engine "exact" every cell is
the stationary floor of agents/exact_floor.py instead: no runs, no sampling noise.

With a `mapper` (testudo.api.sweep's executor) every cell is a task, all modes at once
(:func:`cell_floors`): a task takes the same reference streams (keyed by seed, run and agent),
so the split gives the serial numbers bit for bit. A worker draws them once per study and
keeps them for its next cells (:func:`shared_draws`), as the serial sweep draws them once
(docs/performance.md: drawn again per cell, they were a large share of a small cell's work).
"""

from __future__ import annotations

import dataclasses
import itertools
import pickle
from collections.abc import Callable, Sequence
from typing import Literal

import numpy as np

from testudo.agents.batched import (
    Draws,
    Frame,
    batchable,
    reference_draws,
    simulate_batch,
    users_code,
)
from testudo.agents.dos import effective_attack_rate
from testudo.agents.exact_floor import exact_floor
from testudo.agents.measures import consensus_error, finite_or_none, judge, noise_floor, offsets_of
from testudo.agents.precision import precision_horizon
from testudo.agents.simulate import run_once
from testudo.model.attack_config import MarkovLoss, Reach
from testudo.model.attacker import with_max_burst
from testudo.model.errors import ArgumentError, CoverageError
from testudo.model.scenario import NO_ATTACK, Scenario

Engine = Literal["batched", "exact"]
ENGINES: tuple[str, ...] = ("batched", "exact")
CellFloor = tuple[float, bool, "int | None"]  # (floor, diverged, precision lost from)
# mapper(fn, [(task name, args), ...]) -> [fn(*args), ...] in order, called back per task
Mapper = Callable[[Callable, list[tuple[str, tuple]]], list]


def sweep_grid(
    sc: Scenario,
    alphas: list[float],
    bursts: list[int],
    modes: list[str],
    runs: int,
    *,
    on_cell: Callable[[], None] | None = None,
    frame: Frame = "absolute",
    engine: Engine = "batched",
    mapper: Mapper | None = None,
) -> dict:
    """Noise floor and divergence over (mode, alpha, d), every cell on the same draws.

    Common random numbers: one set of reference draws serves every cell, so differences
    between cells come from the attack settings, not from sampling noise. In the absolute
    frame a cell's verdict and floor use only the steps before its precision horizon
    (agents/precision.py); the leader frame has none.
    """
    base = sc.attack
    if base == NO_ATTACK:  # no [attack] section: let the Bernoulli attack reach everyone
        base = dataclasses.replace(base, targets=tuple(a.id for a in sc.agents[1:]))
    out = _header(sc, runs, frame, ("alpha", alphas), ("max_burst", bursts))
    out["attack_rate_effective"] = [[effective_attack_rate(a, d) for d in bursts] for a in alphas]
    cells = {
        (i, j): dataclasses.replace(
            sc,
            attack=dataclasses.replace(
                base, probability=a, max_burst=d, plugin=with_max_burst(base.plugin, d)
            ),
        )
        for (i, a), (j, d) in itertools.product(enumerate(alphas), enumerate(bursts))
    }
    return _sweep(sc, out, modes, runs, cells, on_cell, frame, engine, mapper)


def sweep_markov(
    sc: Scenario,
    mean_losses: list[float],
    mean_bursts: list[float],
    modes: list[str],
    runs: int,
    *,
    on_cell: Callable[[], None] | None = None,
    frame: Frame = "absolute",
    engine: Engine = "batched",
    mapper: Mapper | None = None,
) -> dict:
    """The floor over Gilbert-Elliott (mean_loss, mean_burst): r = 1/mean_burst,
    p = mean_loss r / (1 - mean_loss), loss_good 0, loss_bad 1 (agents/attack_models.py).

    The scenario's first [[attack.markov]] table is swept (its reach kept); without one a
    chain per follower is added; the Bernoulli attack is switched off. Every cell runs on the
    same draws. A cell no chain can realise (p > 1, e.g. mean_loss 0.6 with mean_burst 1) is
    left out: null floor, listed in `infeasible`.
    """
    reach = sc.attack.markov[0].reach if sc.attack.markov else Reach(
        "receiver", tuple(a.id for a in sc.agents[1:]), (), 0, None
    )  # fmt: skip

    def cell(ml: float, mb: float) -> Scenario | None:
        """None where no chain has these means: p = mean_loss r / (1 - mean_loss) > 1."""
        r = 1.0 / mb
        if ml * r / (1.0 - ml) > 1.0:
            return None
        ge = MarkovLoss("markov[0]", reach, ml * r / (1.0 - ml), r)
        attack = dataclasses.replace(sc.attack, probability=0.0, markov=(ge, *sc.attack.markov[1:]))
        return dataclasses.replace(sc, attack=attack)

    out = _header(sc, runs, frame, ("mean_loss", mean_losses), ("mean_burst", mean_bursts))
    cells = {(i, j): cell(ml, mb) for (i, ml), (j, mb) in
             itertools.product(enumerate(mean_losses), enumerate(mean_bursts))}  # fmt: skip
    return _sweep(sc, out, modes, runs, cells, on_cell, frame, engine, mapper)


def _header(sc: Scenario, runs: int, frame: Frame, rows: tuple, cols: tuple) -> dict:
    """The result's fixed keys; `rows` and `cols` are (axis name, values)."""
    return {
        "scenario": sc.name,
        "runs": runs,
        "steps": sc.run.steps,
        "seed": sc.run.seed,
        "frame": frame,
        "rows": rows[0],
        "cols": cols[0],
        rows[0]: rows[1],
        cols[0]: cols[1],
        "modes": {},
    }


def _sweep(
    sc: Scenario,
    out: dict,
    modes: list[str],
    runs: int,
    cells: dict[tuple[int, int], Scenario | None],
    on_cell: Callable[[], None] | None,
    frame: Frame,
    engine: Engine = "batched",
    mapper: Mapper | None = None,
) -> dict:
    """Every (row, col) cell scenario (None: infeasible), per mode, on one set of draws."""
    if engine not in ENGINES:
        raise ArgumentError(f"engine: {engine!r} is not one of {', '.join(ENGINES)}")
    shape = (len(out[out["rows"]]), len(out[out["cols"]]))
    live = {ij: c for ij, c in cells.items() if c is not None}
    out["infeasible"] = sorted([list(ij) for ij, c in cells.items() if c is None])
    out["engine"] = engine
    per_agent = users_code(sc) or not batchable(sc)
    if engine != "exact" and per_agent and frame != "absolute":
        raise ArgumentError(
            f"frame={frame!r}: this scenario runs on the per-agent loop, absolute only"
        )
    if mapper is not None:
        return _sweep_split(out, modes, runs, live, shape, frame, engine, per_agent, mapper)
    if engine == "exact":
        return _sweep_exact(out, modes, live, shape, on_cell)
    draws = (
        reference_draws(next(iter(live.values())), range(runs)) if live and not per_agent else None
    )
    for mode in modes:
        floor = np.full(shape, np.nan)
        grew = np.zeros_like(floor, dtype=bool)
        lost = np.full(floor.shape, None, dtype=object)
        for (i, j), base_cell in live.items():
            cell = dataclasses.replace(base_cell, compensation=mode)
            floor[i, j], grew[i, j], lost[i, j] = _cell_floor(cell, runs, frame, per_agent, draws)
            if on_cell is not None:
                on_cell()
        out["modes"][mode] = {
            "noise_floor": [[finite_or_none(v) for v in row] for row in floor],
            "diverged": grew.tolist(),
            "precision_lost_from": lost.tolist(),
        }
    return out


def _cell_floor(
    cell: Scenario, runs: int, frame: Frame, per_agent: bool, draws: Draws | None
) -> CellFloor:
    """One cell in one mode: its floor, whether it diverged, and its precision horizon."""
    with np.errstate(over="ignore", invalid="ignore"):
        if per_agent:
            ms = _reference_ms(cell, runs)
        else:
            ms = simulate_batch(cell, runs, draws=draws, frame=frame).ms.mean(axis=0)
    horizon = horizon_of(cell) if frame == "absolute" else None
    v = judge(ms, horizon, frame)
    return noise_floor(ms[: v["valid_steps"]]), v["diverged"], v["precision_lost_from"]


def cell_floors(
    cell: Scenario,
    modes: Sequence[str],
    runs: int,
    frame: Frame,
    engine: Engine,
    per_agent: bool,
    draws_of: Scenario,
) -> list[CellFloor]:
    """One sweep cell as a task, every mode: the serial sweep's numbers, bit for bit.

    Args:
        cell: the cell's scenario (its attack setting).
        modes: the compensation modes.
        runs: Monte Carlo runs.
        frame: "absolute" or "leader".
        engine: "batched" or "exact".
        per_agent: the per-agent loop (a controller of its own, deception, the detector).
        draws_of: the scenario whose reference draws the serial sweep shares (the first live
            cell's): drawn here again from the same streams.
    """
    if engine == "exact":
        return [_exact_cell(dataclasses.replace(cell, compensation=m)) for m in modes]
    draws = None if per_agent else shared_draws(draws_of, runs)
    return [_cell_floor(dataclasses.replace(cell, compensation=m), runs, frame, per_agent, draws)
            for m in modes]  # fmt: skip


# The reference draws this process drew last, keyed by the pickle of (scenario, runs): a
# worker keeps one study's common random numbers for its next cells, whatever the executor.
_DRAWN: dict[bytes, Draws] = {}


def shared_draws(sc: Scenario, runs: int) -> Draws:
    """reference_draws(sc, range(runs)), drawn once per process for a run of equal calls.

    A sweep's cells all take the same draws; a worker that runs several of its cells draws them
    for the first and reuses them (read-only) for the others. Only the last set is kept, so a
    worker holds at most one study's draws. The draws depend only on the scenario and the run
    count, so the numbers are those drawn afresh, bit for bit.

    Args:
        sc: the scenario whose reference streams the sweep shares.
        runs: runs 0..runs-1.
    """
    key = pickle.dumps((sc, runs), protocol=pickle.HIGHEST_PROTOCOL)
    draws = _DRAWN.get(key)
    if draws is None:
        draws = reference_draws(sc, range(runs))
        for a in (draws.normals, draws.uniforms, *draws.models):
            a.flags.writeable = False  # shared by the cells: no cell may change them
        _DRAWN.clear()
        _DRAWN[key] = draws
    return draws


def _sweep_split(
    out: dict,
    modes: list[str],
    runs: int,
    live: dict[tuple[int, int], Scenario],
    shape: tuple[int, int],
    frame: Frame,
    engine: Engine,
    per_agent: bool,
    mapper: Mapper,
) -> dict:
    """The sweep with one task per cell (cell_floors), run by `mapper`."""
    if engine == "exact":
        out["runs"] = None
    first = next(iter(live.values()), None)
    rk, ck = out["rows"], out["cols"]
    jobs = [(f"cell {rk}={out[rk][i]:g}, {ck}={out[ck][j]:g}",
             (cell, modes, runs, frame, engine, per_agent, first))
            for (i, j), cell in live.items()]  # fmt: skip
    results = dict(zip(live, mapper(cell_floors, jobs), strict=True))
    for k, mode in enumerate(modes):
        floor = np.full(shape, np.nan)
        grew = np.zeros(shape, dtype=bool)
        lost = np.full(shape, None, dtype=object)
        for (i, j), per_mode in results.items():
            floor[i, j], grew[i, j], lost[i, j] = per_mode[k]
        out["modes"][mode] = {
            "noise_floor": [[finite_or_none(v) for v in row] for row in floor],
            "diverged": grew.tolist(),
            "precision_lost_from": lost.tolist(),
        }
    return out


def _reference_ms(sc: Scenario, runs: int) -> np.ndarray:
    """The mean-square formation error per step over `runs` runs of the per-agent loop."""
    offsets = offsets_of(sc)
    return np.mean([consensus_error(run_once(sc, run=r).z, offsets) for r in range(runs)], axis=0)


def horizon_of(sc: Scenario) -> int | None:
    """The precision horizon K of a cell, or None when it lies past the cell's steps (cheap:
    the floor is only measured when the 2 tr(Q) lower bound would put K inside the run)."""
    bound = precision_horizon(sc, floor=2 * float(np.trace(sc.dynamics.Q))).step
    if bound is None or bound >= sc.run.steps:
        return None
    return precision_horizon(sc).step


def _sweep_exact(
    out: dict,
    modes: list[str],
    live: dict[tuple[int, int], Scenario],
    shape: tuple[int, int],
    on_cell: Callable[[], None] | None,
) -> dict:
    """Every cell's exact stationary floor (agents/exact_floor.py): null and diverged where the
    loop is not mean-square stable; a cell the exact method does not cover is refused."""
    out["runs"] = None
    for mode in modes:
        floor = np.full(shape, np.nan)
        grew = np.zeros(shape, dtype=bool)
        for (i, j), base_cell in live.items():
            floor[i, j], grew[i, j], _ = _exact_cell(
                dataclasses.replace(base_cell, compensation=mode)
            )
            if on_cell is not None:
                on_cell()
        out["modes"][mode] = {
            "noise_floor": [[finite_or_none(v) for v in row] for row in floor],
            "diverged": grew.tolist(),
            "precision_lost_from": [[None] * shape[1] for _ in range(shape[0])],
        }
    return out


def _exact_cell(cell: Scenario) -> CellFloor:
    """One cell's exact stationary floor (NaN and diverged where there is none)."""
    res = exact_floor(cell, settle=False)
    if res.method != "exact":
        raise CoverageError(f"engine='exact': {res.reason}")
    return (np.nan if res.floor is None else res.floor), res.floor is None, None
