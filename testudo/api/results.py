"""The library's result objects: frozen dataclasses of typed fields that the commands print.

Their fields are the truth: numpy arrays of documented shapes (read-only views) and the
maths' own records. `figures`, the dictionary that the command's `--json` prints, is derived
from the fields on first use, and `to_dict()` returns a copy of it. `to_pandas()` returns
tidy frames (one row per observation) when pandas is installed (`pip install 'testudo[pandas]'`).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import types
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from testudo.agents.design import Design as CommonGain
from testudo.agents.detector_theory import DetectorSummary
from testudo.agents.dos import effective_attack_rate
from testudo.agents.estimation import EstimationGap
from testudo.agents.measures import judge, noise_floor
from testudo.agents.precision import FloorSummary, PrecisionHorizon, precision_horizon
from testudo.agents.robust_design import RobustDesign
from testudo.agents.theory import TheoremCheck
from testudo.agents.trajectory import Trajectory as Trajectory
from testudo.agents.trajectory import freeze_arrays
from testudo.agents.worst_case import WorstCase as WorstCase
from testudo.analysis.metrics import formation_errors
from testudo.analysis.reader import RunData as RunData
from testudo.analysis.reader import pandas_module as _pandas
from testudo.analysis.timing import MeasuredNetwork
from testudo.model.attacker import PluginSummary
from testudo.model.scenario import Scenario

Run = RunData
"""Deprecated alias of RunData (testudo.read_run's result), kept for code written against it."""

Figures = Mapping[str, Any]
"""A read-only view of what a command prints with --json (plain JSON values)."""


def _frozen_mapping(d: Mapping[str, Any]) -> Figures:
    """A read-only view of a record of plain JSON values."""
    return types.MappingProxyType(copy.deepcopy(dict(d)))


@dataclasses.dataclass(frozen=True, eq=False)
class _Result:
    """The shared behaviour: arrays frozen, figures derived once, to_dict a copy."""

    def __post_init__(self) -> None:
        freeze_arrays(self)

    def _figures(self) -> dict[str, Any]:
        raise NotImplementedError

    @functools.cached_property
    def _cached(self) -> dict[str, Any]:
        return self._figures()

    @property
    def figures(self) -> Figures:
        """What the command prints with --json, derived from the fields (read-only)."""
        return types.MappingProxyType(self._cached)

    def to_dict(self) -> dict[str, Any]:
        """The command's --json output, as a plain dictionary (a copy)."""
        return copy.deepcopy(self._cached)

    def _scalars(self) -> Any:
        flat = {k: v for k, v in self._cached.items() if isinstance(v, bool | int | float | str)}
        return _pandas().DataFrame([flat])


@dataclasses.dataclass(frozen=True, eq=False)
class CheckReport(_Result):
    """Theorem 1 for a scenario (testudo.check) and what lies beyond it.

    Attributes:
        scenario: the scenario checked.
        theorem: rho(A_x), rho(A - K C_bar A), B_bar (n, m), C_bar (l, n), K (n, l) or None.
        growth: the RMS consensus error's factor per step under the attack (None: no attack).
        exact_growth: the same from the Markov jump linear system (None when not computed).
        greedy_growth: budget models attacking greedily (None without budget models).
        estimation: the observer's steady-state error as believed, actual and optimal (None
            when the observer is not Schur).
        horizon: the float64 precision horizon of absolute coordinates.
        detector: the [protocol] detector's threshold and false-alarm rates
            (testudo.agents.detector_theory.detector_summary), None without a detector.
        floors: the noise floor under the attack, exact beside measured
            (testudo.agents.precision.floor_summary); its fields are top-level figures.
        covers: what every figure is about (the built-in protocol (9), not a user's controller).
        attack_models: each fault model's closed forms (testudo.agents.attack_theory.model_rates),
            None without fault models. Open-ended: a row's keys depend on its model's kind
            ("markov", "budget" or "delay"), so each row is a read-only mapping of plain JSON
            values, not a typed record.
        attackers: each plug-in attacker as check reports it
            (testudo.model.attacker.plugin_figures), None without plug-in attackers.
        network: with `run`, Theorem 1 and the attack rates with the losses that run's
            network really gave (testudo.analysis.timing.measured_network), else None.
        worst_case: with `worst_case=True`, the worst admissible attack (testudo.worst_case).
    """

    scenario: Scenario
    theorem: TheoremCheck
    growth: float | None
    exact_growth: float | None
    greedy_growth: float | None
    estimation: EstimationGap | None
    horizon: PrecisionHorizon
    detector: DetectorSummary | None
    floors: FloorSummary
    covers: str
    attack_models: tuple[Figures, ...] | None = None
    attackers: tuple[PluginSummary, ...] | None = None
    network: MeasuredNetwork | None = None
    worst_case: WorstCase | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.attack_models is not None:
            object.__setattr__(
                self, "attack_models", tuple(_frozen_mapping(r) for r in self.attack_models)
            )
        if self.attackers is not None:
            object.__setattr__(self, "attackers", tuple(self.attackers))

    @property
    def schur(self) -> bool:
        """Both conditions of Theorem 1 hold."""
        return bool(self.theorem.schur)

    def _figures(self) -> dict[str, Any]:
        out = self.theorem.to_json()
        out["attack_ms_growth"] = self.growth
        if self.attack_models is not None:
            out["attack_models"] = [dict(r) for r in self.attack_models]
            out["attack_ms_growth_exact"] = self.exact_growth
            out["budget_greedy_growth"] = self.greedy_growth
        out["estimation"] = None if self.estimation is None else self.estimation.to_json()
        out["precision_horizon"] = self.horizon.step
        out["precision"] = self.horizon.to_json()
        out["covers"] = self.covers
        out["detector"] = None if self.detector is None else self.detector.to_json()
        out["network"] = None if self.network is None else self.network.to_json()
        if self.attackers is not None:
            out["attackers"] = [r.to_json() for r in self.attackers]
        out.update(self.floors.to_json())
        if self.worst_case is not None:
            out["worst_case"] = self.worst_case.to_dict()
        return copy.deepcopy(out)

    def to_pandas(self) -> Any:
        """One row: every scalar figure."""
        return self._scalars()


@dataclasses.dataclass(frozen=True)
class SimulatedCheck:
    """An attack-aware design's gains in a Monte Carlo of the DoS network (fast draws): the
    floor they leave and the verdict (`design --attacks --json`'s `simulated`).

    Attributes:
        frame: "absolute" or "leader", the frame of the runs.
        runs: the Monte Carlo's runs (testudo.api.check.CHECK_RUNS).
        steps: each run's steps, max(the scenario's steps, 1000).
        noise_floor: the mean of the last quarter of the valid steps (None: not finite).
        precision_horizon: the float64 horizon of the absolute frame (None: leader frame, or
            rho(A) <= 1).
        precision_lost_from: the first step past that horizon within the run (None: none).
        valid_steps: the steps the verdict and the floor look at.
        diverged: the mean error grows, by its growth rate over the valid steps.
        growth_per_step: that growth rate (None: not finite).
    """

    frame: str
    runs: int
    steps: int
    noise_floor: float | None
    precision_horizon: int | None
    precision_lost_from: int | None
    valid_steps: int
    diverged: bool
    growth_per_step: float | None

    def to_json(self) -> dict[str, str | int | float | bool | None]:
        """The check as plain JSON values, keys in field order."""
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True, eq=False)
class Design(_Result):
    """Designed gains (testudo.design).

    Attributes:
        scenario: the scenario designed for (its gains unchanged).
        gains: (followers, m, n), one gain per follower (all equal for the common gain).
        ok: a common gain was found (attacks=False) or the result is mean-square stable.
        result: the design's own record: a common gain (testudo.agents.design.Design) or an
            attack-aware design (testudo.agents.robust_design.RobustDesign).
        simulated: an attack-aware stable design's Monte Carlo check (floor and verdict,
            testudo.api.check.simulated_check); None otherwise.
        written: the scenario file the gains were saved to, None when not written.
        written_name: that file's scenario name, None when not written.
    """

    scenario: Scenario
    gains: np.ndarray
    ok: bool
    result: CommonGain | RobustDesign
    simulated: SimulatedCheck | None = None
    written: Path | None = None
    written_name: str | None = None

    def _figures(self) -> dict[str, Any]:
        out = self.result.to_json()
        if isinstance(self.result, RobustDesign):
            out["simulated"] = None if self.simulated is None else self.simulated.to_json()
        if self.written is not None:
            out["written"] = str(self.written)
            out["written_name"] = self.written_name
        return out

    def to_pandas(self) -> Any:
        """One row per gain entry: follower, row, col, gain."""
        f, r, c = np.indices(self.gains.shape).reshape(3, -1)
        return _pandas().DataFrame(
            {"follower": f + 1, "row": r, "col": c, "gain": self.gains.reshape(-1)}
        )


def simulation_summary(
    sc: Scenario, ms_runs: np.ndarray, attack_rate: float, *, frame: str
) -> dict[str, Any]:
    """The figures of `simulate --json` from [run, step] errors (the floor: last quarter).

    Args:
        sc: the scenario run (its steps and seed overrides applied).
        ms_runs: (runs, steps) each run's mean-square consensus error.
        attack_rate: the measured share of attacked (step, follower) pairs.
        frame: "absolute" or "leader", the frame the runs were simulated in.

    Returns:
        The figures, plain JSON values.
    """
    runs = ms_runs.shape[0]
    verdict = judge(ms_runs.mean(axis=0), precision_horizon(sc).step, frame)
    valid = ms_runs[:, : verdict["valid_steps"]]
    with np.errstate(over="ignore", invalid="ignore"):
        ms = ms_runs.mean(axis=0)
        tail = max(1, valid.shape[1] // 4)
        floors = valid[:, -tail:].mean(axis=1)
        if runs > 1:
            se = ms_runs.std(axis=0, ddof=1) / np.sqrt(runs)
            floor_se = float(floors.std(ddof=1) / np.sqrt(runs))
    return {
        "scenario": sc.name,
        "runs": runs,
        "steps": sc.run.steps,
        "seed": sc.run.seed,
        "compensation": sc.compensation,
        "controller": None if sc.controller is None else sc.controller.ref,
        "controller_params": None if sc.controller is None else sc.controller.plain_params,
        "frame": frame,
        "ms_consensus_error": [float(v) for v in ms],
        "ms_std_error": [float(v) for v in se] if runs > 1 else None,
        "noise_floor": noise_floor(ms[: verdict["valid_steps"]]),
        "noise_floor_std_error": floor_se if runs > 1 else None,
        "final": float(ms[-1]),
        **verdict,
        "attack_rate_nominal": sc.attack.probability,
        "attack_rate_effective": effective_attack_rate(sc.attack.probability, sc.attack.max_burst),
        "attack_rate_measured": attack_rate,
    }


@dataclasses.dataclass(frozen=True, eq=False)
class Simulation(_Result):
    """An in-process Monte Carlo of the closed loop (testudo.simulate).

    Attributes:
        scenario: the scenario run (with its steps and seed overrides).
        ms: (runs, steps), each run's mean over followers of ||z_i - z_0 - f_i||^2.
        attack_share: (runs,), each run's share of attacked (step, follower) pairs.
        frame: "absolute" or "leader", the coordinates the runs were simulated in.
        engine: "batched", "reference" or "realtime", the loop that ran.
        draws: "reference", "fast" or "fates" (a real-time record's fates replayed).
        elapsed_s: the wall time of the runs, seconds.
        fates_replay: with fates, where the replay differs from the record (or that it
            gives the record's states bit for bit); None otherwise.
    """

    scenario: Scenario
    ms: np.ndarray
    attack_share: np.ndarray
    frame: str
    engine: str
    draws: str
    elapsed_s: float
    fates_replay: str | None = None

    def _figures(self) -> dict[str, Any]:
        sc, runs = self.scenario, self.ms.shape[0]
        out = simulation_summary(sc, self.ms, float(self.attack_share.mean()), frame=self.frame)
        out.update(
            engine=self.engine,
            draws=self.draws,
            elapsed_s=self.elapsed_s,
            agent_steps_per_s=runs * sc.run.steps * len(sc.agents) / max(self.elapsed_s, 1e-9),
        )
        if self.engine == "realtime":
            out.update(mode="realtime", deadline=sc.run.deadline, late=sc.run.late)
        if self.fates_replay is not None:
            out["fates_replay"] = self.fates_replay
        return out

    @property
    def noise_floor(self) -> float | None:
        """The mean of the last quarter of the valid steps: a floor, not zero."""
        return self._cached["noise_floor"]

    @property
    def diverged(self) -> bool:
        """The verdict: the mean error grows (over the valid steps)."""
        return bool(self._cached["diverged"])

    def to_pandas(self) -> Any:
        """One row per run and step: run, step, ms_consensus_error."""
        runs, steps = self.ms.shape
        return _pandas().DataFrame(
            {
                "run": np.repeat(np.arange(runs), steps),
                "step": np.tile(np.arange(steps), runs),
                "ms_consensus_error": self.ms.reshape(-1),
            }
        )


@dataclasses.dataclass(frozen=True, eq=False)
class Sweep(_Result):
    """The noise floor over a grid of attack settings, per compensation mode (testudo.sweep).

    Attributes:
        scenario: the scenario swept.
        rows, cols: the grid's axes ("alpha" and "max_burst", or "mean_loss" and "mean_burst").
        noise_floor: mode -> (len(rows), len(cols)) floors, NaN where not finite.
        diverged: mode -> (len(rows), len(cols)) bool.
        grid: the sweep's own record (testudo.agents.sweep: the header, each mode's cells,
            the precision horizons, the infeasible cells), plain JSON values.
        plots: the heat maps written (one per mode), empty without `plots`.
    """

    scenario: Scenario
    rows: tuple[str, np.ndarray]
    cols: tuple[str, np.ndarray]
    noise_floor: Mapping[str, np.ndarray]
    diverged: Mapping[str, np.ndarray]
    grid: Figures
    plots: tuple[Path, ...] | None = None

    def __post_init__(self) -> None:
        (rk, rv), (ck, cv) = self.rows, self.cols
        object.__setattr__(self, "rows", (rk, _read_only(rv)))
        object.__setattr__(self, "cols", (ck, _read_only(cv)))
        for name in ("noise_floor", "diverged"):
            arrays = {m: _read_only(a) for m, a in getattr(self, name).items()}
            object.__setattr__(self, name, types.MappingProxyType(arrays))
        object.__setattr__(self, "grid", types.MappingProxyType(copy.deepcopy(dict(self.grid))))

    def _figures(self) -> dict[str, Any]:
        out = copy.deepcopy(dict(self.grid))
        if self.plots is not None:
            out["plots"] = [str(p) for p in self.plots]
        return out

    def to_pandas(self) -> Any:
        """One row per cell: mode, the two axes, noise_floor, diverged."""
        (rk, rv), (ck, cv) = self.rows, self.cols
        parts = []
        for mode, floor in self.noise_floor.items():
            i, j = np.indices(floor.shape).reshape(2, -1)
            parts.append(
                {
                    "mode": [mode] * i.size,
                    rk: rv[i],
                    ck: cv[j],
                    "noise_floor": floor.reshape(-1),
                    "diverged": self.diverged[mode].reshape(-1),
                }
            )
        pd = _pandas()
        return pd.concat([pd.DataFrame(p) for p in parts], ignore_index=True)


def _read_only(a: np.ndarray) -> np.ndarray:
    view = np.asarray(a).view()
    view.setflags(write=False)
    return view


@dataclasses.dataclass(frozen=True, eq=False)
class Analysis(_Result):
    """A recorded run explained (testudo.analyze).

    Attributes:
        run: the run read back (a RunData: a Trajectory [step, agent, component] and the
            record's own arrays).
        metrics: the analysis's figures (testudo.analysis.metrics.analyse), plain JSON values.
        blackout: per receiver, the squared error of its belief x*_j against z_j(k) on the
            steps its packets were dropped, with their ages and steps
            (testudo.analysis.metrics.blackout_errors: {receiver: {"sq", "age", "steps"}});
            the figures' blackout plots are drawn from it.
    """

    run: RunData
    metrics: Figures
    blackout: Mapping[int, Mapping[str, list]]

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "metrics", types.MappingProxyType(dict(self.metrics)))
        object.__setattr__(self, "blackout", types.MappingProxyType(dict(self.blackout)))

    def _figures(self) -> dict[str, Any]:
        return copy.deepcopy(dict(self.metrics))

    @functools.cached_property
    def ms(self) -> np.ndarray:
        """(steps,) the mean over followers of ||z_i - z_0 - f_i||^2 per step, from the run's
        states (NaN where not finite, as the figures' null)."""
        with np.errstate(invalid="ignore"):
            ms = formation_errors(self.run).mean(axis=1)
        ms[~np.isfinite(ms)] = np.nan
        return _read_only(ms)

    def to_pandas(self) -> Any:
        """One row per step: step, ms_consensus_error."""
        return _pandas().DataFrame({"step": np.arange(self.ms.size), "ms_consensus_error": self.ms})
