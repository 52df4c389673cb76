"""The closed loop's states over a run: the one trajectory type of every driver.

The in-process loop (testudo.agents.simulate.run_once and the real-time loop), the batched
engine (testudo.agents.batched_result.BatchResult.trajectory, with a leading run axis) and a
recorded run read back (testudo.analysis.reader.RunData, which extends it with the record's
own arrays) all hand their states over as a :class:`Trajectory`. Its arrays are read-only views:
a result cannot be changed behind the back of whoever computed it.
"""

from __future__ import annotations

import dataclasses

import numpy as np


def read_only(a: np.ndarray) -> np.ndarray:
    """A read-only view of `a` (no copy; `a` itself stays writable for its owner).

    Args:
        a: any numpy array.

    Returns:
        A view of `a` with its WRITEABLE flag cleared.
    """
    view = a.view()
    view.setflags(write=False)
    return view


def freeze_arrays(obj: object) -> None:
    """Replace every numpy array field of the frozen dataclass `obj` by a read-only view.

    Args:
        obj: a dataclass instance, called from its ``__post_init__``.
    """
    for f in dataclasses.fields(obj):  # type: ignore[arg-type]
        value = getattr(obj, f.name)
        if isinstance(value, np.ndarray):
            object.__setattr__(obj, f.name, read_only(value))


@dataclasses.dataclass(frozen=True, eq=False)
class Trajectory:
    """A run's states, arrays indexed [..., step, agent, component] (read-only).

    The leading axes are empty for one run and [run] for a batch of runs.

    Attributes:
        x: (..., steps, agents, n) the true states x_i(k) (or x_i(k) - x_0(k) in the leader
            frame).
        z: (..., steps, agents, n) the agents' outputs z_i(k) of (1).
        x_hat: (..., steps, agents, n) the Kalman estimates x^_i(k|k) of (6).
        u: (..., steps, agents, m) the inputs u_i(k) of (9).
        attacked: (..., steps, agents) bool, alpha_i(k): the receiver's inbound links were
            attacked at step k (column 0, the leader, is never attacked).
        dropped: (..., steps) int, the packets lost at step k (directed edges).
        sent: (..., steps) int, the packets that came for a receiver at step k; None from the
            batched engine, which counts losses only.
    """

    x: np.ndarray
    z: np.ndarray
    x_hat: np.ndarray
    u: np.ndarray
    attacked: np.ndarray
    dropped: np.ndarray
    sent: np.ndarray | None = None

    def __post_init__(self) -> None:
        freeze_arrays(self)
