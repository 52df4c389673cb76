"""Event-triggered and saturated (9): the input is recomputed every step but only applied
(a "trigger") when it moved by more than `threshold` from the input held; each component is
clipped to [-u_max, u_max].

    u*_i(k) = (9);   trigger when ||u*_i(k) - u_i(k-1)||_inf > threshold (always at the first
    step);  u_i(k) = clip(u*_i(k)) on a trigger, u_i(k-1) otherwise.

`triggers` counts the triggers (a real implementation would transmit only then). threshold 0
and u_max inf give (9) itself.
"""

from __future__ import annotations

import math

import numpy as np

from testudo import Controller, ControllerContext, Observation


class EventTriggered(Controller):
    """(9), held between triggers, saturated at u_max."""

    def __init__(
        self, ctx: ControllerContext, *, threshold: float = 0.05, u_max: float = math.inf
    ) -> None:
        if ctx.gain is None:
            raise ValueError("the event-triggered protocol needs a gain G_i in the scenario")
        if threshold < 0 or not u_max > 0:
            raise ValueError(f"threshold must be >= 0 and u_max > 0, got {threshold}, {u_max}")
        super().__init__(ctx)
        self.gain, self.offset = ctx.gain, ctx.offset
        self.threshold, self.u_max = threshold, u_max
        self.held: np.ndarray | None = None
        self.triggers = 0

    def control(self, obs: Observation) -> np.ndarray:
        """The follower's input u_i(k).

        Args:
            obs: what the follower knows at step k (its estimate x^_i(k|k), its neighbours' as
                delivered or compensated, the leader's input).

        Returns:
            [m] the input.
        """
        me = obs.x_hat - self.offset
        drive = np.zeros_like(me)
        for nb in obs.neighbours:
            if nb.x_hat is not None:
                drive = drive + nb.weight * ((nb.x_hat - nb.offset) - me)
        wanted = self.gain @ drive + obs.leader_input
        if self.held is None or float(np.max(np.abs(wanted - self.held))) > self.threshold:
            self.held = np.clip(wanted, -self.u_max, self.u_max)
            self.triggers += 1
        return self.held
