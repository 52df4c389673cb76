"""A recorded run as the reader gives it: :class:`RunData`, its arrays and its tables.

testudo.analysis.reader builds it from run.mcap (and re-exports it); everything that analyses
or replays a record takes one. A real-time record's fates and agent steps are columns
(testudo.agents.fate_table), so that a long run holds no Python object per message.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any

import numpy as np

from testudo.agents.fate_table import FateTable, StepTable
from testudo.agents.trajectory import Trajectory
from testudo.model.scenario import Scenario


@dataclasses.dataclass(frozen=True, eq=False, kw_only=True)
class RunData(Trajectory):
    """One recorded run, trimmed to its `steps` complete steps (arrays read-only).

    The states x, z, x_hat, u [step, agent, component], attacked, dropped and sent are its
    :class:`testudo.agents.trajectory.Trajectory`; `attacked[k, i]` is the proxy's alpha_i(k);
    `fate[k, e]` is the fate of the packet of step k on `scenario.edges[e]`: 1 delivered (at
    step k + delay[k, e]), 0 dropped (`drops` has by which models), 2 still in flight when the
    run ended (delay models), -1 no record of it; `in_flight[k]` the packets on their way
    after step k (so that sent = dropped + delivered + in flight over steps 0..k);
    `packet_x_hat` / `packet_u_prev`
    are what each sender put on the wire (NaN where not recorded); `step_log_ns[k]` is when
    the recorder received the proxy's record of step k (its log time, ns). A real-time
    record's fates (its agent/<i>/fate channels) and agent steps (agent/<i>/timing) are the
    tables `fates` and `agent_steps` (testudo.agents.fate_table), in record order; they are
    not in `other`.
    """

    paths: tuple[str, ...]
    run_id: str
    scenario: Scenario
    run_info: dict[str, object]
    steps: int
    sent: np.ndarray  # the proxy's record: never None
    delivered: np.ndarray
    fate: np.ndarray
    delay: np.ndarray
    drops: tuple[tuple[int, int, int, tuple[str, ...]], ...]  # (step sent, edge, step, by)
    in_flight: np.ndarray
    model_hits: dict[str, list[tuple[int, tuple[int, ...]]]]  # model -> (step, unit) attacked
    packet_x_hat: np.ndarray
    packet_u_prev: np.ndarray
    packets_sent: np.ndarray
    step_log_ns: np.ndarray
    messages: int
    complete: bool
    warnings: tuple[str, ...]
    other: dict[str, list[Any]]
    # (receiver, sender, packet step, attacks, replay source step or None) per changed packet
    deceived: tuple[tuple[int, int, int, tuple[str, ...], int | None], ...] = ()
    # (receiver, sender, packet step, age, statistic or None, accepted) per detector verdict
    verdicts: tuple[tuple[int, int, int, int, float | None, bool], ...] = ()
    # plug-in attacker -> (step, unit) it asked to drop and the budget spared (proxy/step)
    model_clipped: dict[str, list[tuple[int, tuple[int, ...]]]] = dataclasses.field(
        default_factory=dict
    )
    fates: FateTable = dataclasses.field(default_factory=FateTable.empty)
    agent_steps: StepTable = dataclasses.field(default_factory=StepTable.empty)
    first_step: int = 0  # the step of row 0: a window's first step (read_run(steps=...))

    @property
    def t(self) -> np.ndarray:
        """Time of each step in seconds (k * dt)."""
        return (self.first_step + np.arange(self.steps)) * self.scenario.run.dt

    def to_pandas(self) -> Any:
        """One row per step and agent: step, t, agent, attacked, x0.., z0.., x_hat0.., u0..
        (the columns of `analyze --export`'s states.csv, numbered by component)."""
        steps, agents = self.x.shape[:2]
        cols: dict[str, np.ndarray] = {
            "step": np.repeat(np.arange(steps), agents),
            "t": np.repeat(self.t, agents),
            "agent": np.tile(np.arange(agents), steps),
            "attacked": self.attacked[:steps].reshape(-1).astype(int),
        }
        for prefix, arr in (("x", self.x), ("z", self.z), ("x_hat", self.x_hat), ("u", self.u)):
            flat = arr.reshape(steps * agents, -1)
            cols.update({f"{prefix}{c}": flat[:, c] for c in range(flat.shape[1])})
        return pandas_module().DataFrame(cols)


def pandas_module() -> Any:
    """pandas, an optional extra: imported only when a frame is asked for."""
    try:
        return importlib.import_module("pandas")
    except ModuleNotFoundError:
        raise ModuleNotFoundError(
            "to_pandas() needs pandas, an optional extra: pip install 'testudo[pandas]'"
        ) from None
