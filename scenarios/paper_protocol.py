"""The paper's protocol (9), written against testudo's public controller API.

    u_i(k) = G_i sum_j w_ij ((x*_j - f_j) - (x^_i(k|k) - f_i)) + u_0(k)

It is the built-in controller (testudo.agents.protocol.PaperProtocol) in a user's own file:
a scenario that names it reproduces the built-in run bit for bit, in `testudo simulate` and in
`testudo run` (tests/test_controller.py). Copy it as the start of a controller of your own.
"""

from __future__ import annotations

import numpy as np

from testudo import Controller, ControllerContext, Observation


class PaperProtocol(Controller):
    """Eq. (9) with the scenario's gain G_i over every neighbour that has an estimate."""

    def __init__(self, ctx: ControllerContext) -> None:
        if ctx.gain is None:
            raise ValueError("the protocol (9) needs a gain G_i in the scenario")
        super().__init__(ctx)
        self.gain, self.offset = ctx.gain, ctx.offset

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
        for nb in obs.neighbours:  # delivered, or compensated by the scenario's mode
            if nb.x_hat is not None:  # never heard from, or lost: left out
                drive = drive + nb.weight * ((nb.x_hat - nb.offset) - me)
        return self.gain @ drive + obs.leader_input
