"""The library's result objects: frozen dataclasses that the commands print.

Each holds `figures`, the dictionary that the command's `--json` prints (`to_dict()` returns a
copy of it), and numpy arrays of documented shapes. `to_pandas()` returns tidy frames (one
row per observation) when pandas is installed (`pip install 'testudo[pandas]'`).
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import numpy as np

from testudo.agents.precision import PrecisionHorizon
from testudo.agents.theory import TheoremCheck
from testudo.agents.worst_case import WorstCase as WorstCase
from testudo.analysis.reader import RunData
from testudo.analysis.reader import pandas_module as _pandas
from testudo.model.scenario import Scenario

Run = RunData
"""A recorded run read back (testudo.read_run): arrays [step, agent, component]."""


@dataclasses.dataclass(frozen=True, eq=False)
class _Result:
    figures: dict[str, Any]
    """What the command prints with --json."""

    def to_dict(self) -> dict[str, Any]:
        """The command's --json output, as a plain dictionary (a copy)."""
        return copy.deepcopy(self.figures)

    def _scalars(self) -> Any:
        flat = {k: v for k, v in self.figures.items() if isinstance(v, bool | int | float | str)}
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
        horizon: the float64 precision horizon of absolute coordinates.
        network: with `run`, Theorem 1 and the attack rates with the losses that run's
            network really gave (analysis.timing.measured_network), else None.
        worst_case: with `worst_case=True`, the worst admissible attack (testudo.worst_case).
    """

    scenario: Scenario
    theorem: TheoremCheck
    growth: float | None
    exact_growth: float | None
    greedy_growth: float | None
    estimation: Any
    horizon: PrecisionHorizon
    detector: dict[str, Any] | None
    network: dict[str, Any] | None = None
    worst_case: WorstCase | None = None

    @property
    def schur(self) -> bool:
        """Both conditions of Theorem 1 hold."""
        return bool(self.theorem.schur)

    def to_pandas(self) -> Any:
        """One row: every scalar figure."""
        return self._scalars()


@dataclasses.dataclass(frozen=True, eq=False)
class Design(_Result):
    """Designed gains (testudo.design).

    Attributes:
        scenario: the scenario designed for (its gains unchanged).
        gains: (followers, m, n), one gain per follower (all equal for the common gain).
        ok: a common gain was found (attacks=False) or the result is mean-square stable.
        result: the design's own record (agents.design or agents.robust_design).
    """

    scenario: Scenario
    gains: np.ndarray
    ok: bool
    result: Any

    def to_pandas(self) -> Any:
        """One row per gain entry: follower, row, col, gain."""
        f, r, c = np.indices(self.gains.shape).reshape(3, -1)
        return _pandas().DataFrame(
            {"follower": f + 1, "row": r, "col": c, "gain": self.gains.reshape(-1)}
        )


@dataclasses.dataclass(frozen=True, eq=False)
class Simulation(_Result):
    """An in-process Monte Carlo of the closed loop (testudo.simulate).

    Attributes:
        scenario: the scenario run (with its steps and seed overrides).
        ms: (runs, steps), each run's mean over followers of ||z_i - z_0 - f_i||^2.
        attack_share: (runs,), each run's share of attacked (step, follower) pairs.
    """

    scenario: Scenario
    ms: np.ndarray
    attack_share: np.ndarray

    @property
    def noise_floor(self) -> float | None:
        """The mean of the last quarter of the valid steps: a floor, not zero."""
        return self.figures["noise_floor"]

    @property
    def diverged(self) -> bool:
        return bool(self.figures["diverged"])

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
    """

    scenario: Scenario
    rows: tuple[str, np.ndarray]
    cols: tuple[str, np.ndarray]
    noise_floor: dict[str, np.ndarray]
    diverged: dict[str, np.ndarray]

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


@dataclasses.dataclass(frozen=True, eq=False)
class Analysis(_Result):
    """A recorded run explained (testudo.analyze).

    Attributes:
        run: the run read back (arrays [step, agent, component]).
        ms: (steps,), the mean over followers of ||z_i - z_0 - f_i||^2 per step.
    """

    run: RunData
    blackout: Any

    @property
    def ms(self) -> np.ndarray:
        return np.array(self.figures["ms_consensus_error"], dtype=float)

    def to_pandas(self) -> Any:
        """One row per step: step, ms_consensus_error."""
        return _pandas().DataFrame({"step": np.arange(self.ms.size), "ms_consensus_error": self.ms})
