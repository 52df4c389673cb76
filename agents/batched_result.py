"""What the batched engine (agents/batched.py) returns: :class:`BatchResult`, R runs' errors,
attack shares and drops, and their trajectories if asked for, read-only; and the join of the
results of the chunks it simulates them in.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from testudo.agents.trajectory import Trajectory, freeze_arrays

Frame = Literal["absolute", "leader"]


@dataclasses.dataclass(frozen=True, eq=False)
class BatchResult:
    """R runs of one scenario (arrays read-only).

    Attributes:
        ms: [run, step] mean over followers of ||z_i(k) - z_0(k) - f_i||^2 (Definition 1).
        attack_share: [run] share of (step, follower) pairs attacked.
        dropped: [run, step] number of directed edges whose packet was lost.
        trajectory: the runs' states (testudo.agents.trajectory.Trajectory with a leading run
            axis: x, z, x_hat, u [run, step, agent, component], attacked [run, step, agent]),
            only with ``trajectories=True``, else None.
        frame: "absolute" or "leader" (then x, z, x_hat are relative to z_0 and u to u_0).
    """

    ms: np.ndarray
    attack_share: np.ndarray
    dropped: np.ndarray
    trajectory: Trajectory | None = None
    frame: Frame = "absolute"

    def __post_init__(self) -> None:
        freeze_arrays(self)

    @property
    def x(self) -> np.ndarray | None:
        """trajectory.x, or None without trajectories."""
        return None if self.trajectory is None else self.trajectory.x

    @property
    def z(self) -> np.ndarray | None:
        """trajectory.z, or None without trajectories."""
        return None if self.trajectory is None else self.trajectory.z

    @property
    def x_hat(self) -> np.ndarray | None:
        """trajectory.x_hat, or None without trajectories."""
        return None if self.trajectory is None else self.trajectory.x_hat

    @property
    def u(self) -> np.ndarray | None:
        """trajectory.u, or None without trajectories."""
        return None if self.trajectory is None else self.trajectory.u

    @property
    def attacked(self) -> np.ndarray | None:
        """trajectory.attacked, or None without trajectories."""
        return None if self.trajectory is None else self.trajectory.attacked

    @classmethod
    def joined(cls, parts: list[BatchResult]) -> BatchResult:
        """The chunks' results as one, their runs in order.

        Args:
            parts: the results of consecutive chunks of runs, in the same frame.
        """
        ms, share, dropped = (np.concatenate([getattr(p, k) for p in parts])
                              for k in ("ms", "attack_share", "dropped"))  # fmt: skip
        trajectory = None
        if parts[0].trajectory is not None:
            keys = ("x", "z", "x_hat", "u", "attacked")
            trajectory = Trajectory(
                **{k: np.concatenate([getattr(p.trajectory, k) for p in parts]) for k in keys},
                dropped=dropped,
            )
        return cls(ms, share, dropped, trajectory, frame=parts[0].frame)
