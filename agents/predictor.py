"""The neighbour predictor, eqs. (7)-(8): fill in a neighbour's estimate during DoS.

When no packet from sender j arrives at step k, receiver i propagates j's last received
estimate:  x^_j(k|k-t) = A x^_j(k-1|k-t) + B_bar u^_j, one step at a time, which is (13).
The sender's input plan u^_j depends on the compensation mode:

- "predict": the leader input u_0 (every follower applies it at consensus);
- "hold":    the sender's last applied input, as carried in its last packet;
- "none":    no propagation: the stale estimate is used as is (the naive baseline).

In the leader frame (testudo.agents.frame) a copy also loses the leader's step at each step s
it is carried to: `shift(s)`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from testudo.model.scenario import COMPENSATION_MODES


@dataclasses.dataclass
class _Track:
    received_step: int
    last_input: np.ndarray
    estimate: np.ndarray  # propagated up to `step`
    step: int


class NeighbourPredictor:
    """What receiver i believes of each in-neighbour at the current step."""

    def __init__(
        self,
        A: np.ndarray,
        B_bar: np.ndarray,
        leader_input: np.ndarray,
        mode: str,
        *,
        shift: Callable[[int], np.ndarray] | None = None,
    ) -> None:
        if mode not in COMPENSATION_MODES:
            raise ValueError(f"unknown compensation mode {mode!r}")
        self._A, self._B_bar, self._u0, self._mode = A, B_bar, leader_input, mode
        self._shift = shift
        self._tracks: dict[int, _Track] = {}

    def newer(self, sender: int, step: int) -> bool:
        """A packet of `step` from `sender` is newer than the one last used."""
        t = self._tracks.get(sender)
        return t is None or step > t.received_step

    def receive(self, sender: int, step: int, x_hat: np.ndarray, last_input: np.ndarray) -> None:
        """A packet x^_j(s|s) from `sender`, sent at step s = `step`, was delivered (at s, or
        later with a delay: :meth:`estimate` then predicts it forward by its age)."""
        self._tracks[sender] = _Track(
            step, np.asarray(last_input, float), np.asarray(x_hat, float), step
        )

    def estimate(self, sender: int, step: int) -> np.ndarray | None:
        """x*_j at `step`: the delivered estimate or its prediction (7); None if never heard."""
        t = self._tracks.get(sender)
        if t is None:
            return None
        if t.step < step:
            if self._mode != "none":
                u = self._u0 if self._mode == "predict" else t.last_input
                drive = self._B_bar @ u
                for s in range(t.step + 1, step + 1):
                    t.estimate = self._A @ t.estimate + drive
                    if self._shift is not None:
                        t.estimate = t.estimate - self._shift(s)
            elif self._shift is not None:
                for s in range(t.step + 1, step + 1):
                    t.estimate = t.estimate - self._shift(s)
            t.step = step
        return t.estimate

    def staleness(self, sender: int, step: int) -> int | None:
        """How many steps ago the last packet of `sender` arrived (None: never)."""
        t = self._tracks.get(sender)
        return None if t is None else step - t.received_step
