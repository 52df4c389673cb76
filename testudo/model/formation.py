"""The formation error of Definition 1, the one definition every layer uses.

Definition 1 of the paper asks lim E||z_i(k) - z_0(k)||^2 = 0; with formation offsets f_i the
error of follower i is e_i(k) = ||z_i(k) - z_0(k) - f_i||^2 on the delay-free states (3), and
the consensus error is their mean over the followers. The maths (testudo.agents.measures), the
record's Foxglove channel (testudo/logformat/foxglove.py) and the dashboard compute them here,
so that every tool gives the same number to the last bit. numpy only.
"""

from __future__ import annotations

import numpy as np


def formation_errors(z: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Each follower's formation error e_i(k) = ||z_i(k) - z_0(k) - f_i||^2.

    Args:
        z: [..., agent, n] delay-free states, agent 0 the leader.
        offsets: [agent, n] formation offsets f_i, row 0 (the leader) zero.

    Returns:
        [..., follower] the errors (NaN or infinity where the states are not finite).
    """
    with np.errstate(over="ignore", invalid="ignore"):
        err = z[..., 1:, :] - z[..., :1, :] - offsets[1:]
        return np.einsum("...i,...i->...", err, err)


def consensus_error(z: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """The mean over followers of e_i(k) (Definition 1 with offsets).

    Args:
        z: [..., agent, n] delay-free states, agent 0 the leader.
        offsets: [agent, n] formation offsets f_i, row 0 (the leader) zero.

    Returns:
        [...] the consensus error.
    """
    with np.errstate(over="ignore", invalid="ignore"):
        err = z[..., 1:, :] - z[..., :1, :] - offsets[1:]
        return np.einsum("...ai,...ai->...", err, err) / err.shape[-2]
