"""The predictive consensus protocol, eq. (9), with formation offsets.

    u_i(k) = G_i sum_j w_ij ((x*_j - f_j) - (x^_i(k|k) - f_i)) + u_0(k)

over the in-neighbours j of i (the leader included, with weight b_i and f_0 = 0). x*_j is the
delivered x^_j(k|k), or the prediction (7) when agent i is attacked. The leader input enters
as a feed-forward for every follower, as (18) shows; the bracket in the printed (9) is a typo.

:class:`PaperProtocol` is (9) as a controller of the public interface (testudo.model.controller):
the default of every scenario without a [protocol] controller.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from testudo.model.controller import Controller, ControllerContext, Observation


def consensus_input(
    gain: np.ndarray,
    own_estimate: np.ndarray,
    own_offset: np.ndarray,
    neighbours: Iterable[tuple[float, np.ndarray, np.ndarray]],
    leader_input: np.ndarray,
) -> np.ndarray:
    """Eq. (9). `neighbours` yields (weight, x*_j, f_j); neighbours never heard are left out."""
    me = own_estimate - own_offset
    drive = np.zeros_like(me)
    for weight, estimate, offset in neighbours:
        drive = drive + weight * ((estimate - offset) - me)
    return gain @ drive + leader_input


class PaperProtocol(Controller):
    """Eq. (9) with the scenario's gain G_i: every neighbour with an estimate (delivered or
    compensated), lost and never-heard ones left out."""

    def __init__(self, ctx: ControllerContext) -> None:
        if ctx.gain is None:
            raise ValueError(f"agent {ctx.agent}: the protocol (9) needs a gain G_i")
        super().__init__(ctx)
        self._gain = ctx.gain
        self._offset = ctx.offset

    def control(self, obs: Observation) -> np.ndarray:
        """Protocol (9): u_i(k) = G_i sum_j a_ij ((x^_j - f_j) - (x^_i - f_i)) + the leader's input.

        Args:
            obs: what the follower knows at step k.

        Returns:
            [m] the input.
        """
        terms = [(nb.weight, nb.x_hat, nb.offset) for nb in obs.neighbours if nb.x_hat is not None]
        return consensus_input(self._gain, obs.x_hat, self._offset, terms, obs.leader_input)
