"""Plain consensus over the delivered neighbours only: no compensation, weights renormalised.

The baseline that ignores the paper's predictor (7): at step k follower i uses only the
neighbours whose packet arrived fresh at k (age 0), and rescales their weights so that they
sum to the full in-degree d_i = sum_j w_ij (the gain keeps its meaning when links drop out):

    u_i(k) = G_i (d_i / sum_{j delivered} w_ij) sum_{j delivered} w_ij ((x^_j - f_j) - (x^_i - f_i))
             + u_0

With nobody delivered it applies u_0 alone (the feed-forward).
"""

from __future__ import annotations

import numpy as np

from testudo import Controller, ControllerContext, Observation


class DeliveredConsensus(Controller):
    """Consensus over the fresh packets of step k, weights renormalised to d_i."""

    def __init__(self, ctx: ControllerContext, *, gain_scale: float = 1.0) -> None:
        if ctx.gain is None:
            raise ValueError("delivered consensus needs a gain G_i in the scenario")
        super().__init__(ctx)
        self.gain = gain_scale * ctx.gain
        self.offset = ctx.offset
        self.degree = sum(w for _j, w in ctx.neighbours)

    def control(self, obs: Observation) -> np.ndarray:
        """The follower's input u_i(k).

        Args:
            obs: what the follower knows at step k (its estimate x^_i(k|k), its neighbours' as
                delivered or compensated, the leader's input).

        Returns:
            [m] the input.
        """
        fresh = [nb for nb in obs.neighbours if nb.delivered and nb.age == 0]
        if not fresh:
            return np.array(obs.leader_input, dtype=float)
        scale = self.degree / sum(nb.weight for nb in fresh)
        me = obs.x_hat - self.offset
        drive = np.zeros_like(me)
        for nb in fresh:
            drive = drive + (scale * nb.weight) * ((nb.x_hat - nb.offset) - me)
        return self.gain @ drive + obs.leader_input
