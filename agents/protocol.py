"""The predictive consensus protocol, eq. (9), with formation offsets.

    u_i(k) = G_i sum_j w_ij ((x*_j - f_j) - (x^_i(k|k) - f_i)) + u_0(k)

over the in-neighbours j of i (the leader included, with weight b_i and f_0 = 0). x*_j is the
delivered x^_j(k|k), or the prediction (7) when agent i is attacked. The leader input enters
as a feed-forward for every follower, as (18) shows; the bracket in the printed (9) is a typo.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np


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
