"""Attack chains and the follower graph's strongly connected groups (numpy only).

A receiver's (or a link's) attack that is a Markov chain is a :class:`Chain`: the Bernoulli
run length of the paper's DoS (at most d attacked steps in a row), a Gilbert-Elliott chain, or
several at once. The Markov jump linear systems of agents/jump_growth.py (noise-free growth)
and agents/exact_floor.py (the noise floor) jump with them. Both split the loop over
:func:`follower_groups`. No SciPy here: the launcher's precision horizon uses the exact floor.
"""

from __future__ import annotations

import dataclasses

import numpy as np


def follower_groups(adjacency: np.ndarray) -> list[list[int]]:
    """Strongly connected components of the follower graph (0-based), senders before receivers."""
    N = adjacency.shape[0]
    reach = (adjacency.T != 0) | np.eye(N, dtype=bool)  # reach[j, i]: j's packets reach i
    while True:  # transitive closure by squaring: log2(N) products, not N Python steps
        wider = (reach.astype(np.int64) @ reach) > 0
        if np.array_equal(wider, reach):
            break
        reach = wider
    mutual = reach & reach.T
    first = mutual.argmax(axis=1)  # each node's group, named by its lowest member
    groups = [np.flatnonzero(mutual[i]).tolist() for i in range(N) if first[i] == i]
    # An upstream group reaches a downstream one: sort by how many followers reach each group.
    return sorted(groups, key=lambda g: int(reach[:, g[0]].sum()))


@dataclasses.dataclass(frozen=True)
class Chain:
    """One receiver's attack as a Markov chain: P[s, s'] (rows: from) and whether the
    receiver is attacked in each state. The run length of the Bernoulli attack is one such
    chain; a Gilbert-Elliott chain (with its loss draw folded into the state) is another."""

    P: np.ndarray
    hit: np.ndarray

    @classmethod
    def none(cls) -> Chain:
        """The chain of an unattacked unit: one mode, never a hit."""
        return cls(np.ones((1, 1)), np.zeros(1, dtype=bool))

    @classmethod
    def bernoulli(cls, alpha: float, d: int) -> Chain:
        """Run length r = 0..d: r -> r+1 with alpha while r < d, else -> 0; attacked iff r > 0."""
        if alpha <= 0 or d <= 0:
            return cls.none()
        P = np.zeros((d + 1, d + 1))
        for r in range(d + 1):
            up = alpha if r < d else 0.0
            if up:
                P[r, r + 1] = up
            P[r, 0] = 1.0 - up
        return cls(P, np.arange(d + 1) > 0)

    @classmethod
    def gilbert_elliott(cls, p: float, r: float, loss_good: float, loss_bad: float) -> Chain:
        """States (good|bad, lost?): P((s, h) -> (s', h')) = P(s -> s') L(s', h')."""
        T = np.array([[1 - p, p], [r, 1 - r]])
        if loss_good == 0.0 and loss_bad == 1.0:
            return cls(T, np.array([False, True]))
        L = np.array([[1 - loss_good, loss_good], [1 - loss_bad, loss_bad]])
        P = np.einsum("ab,bh->abh", T, L)  # from state a to (b, h)
        P = np.repeat(P.reshape(2, 4), 2, axis=0)  # the same from (a, 0) and (a, 1)
        return cls(P, np.array([False, True, False, True]))

    def combined(self, other: Chain) -> Chain:
        """Both chains at once (independent): attacked when either attacks."""
        return Chain(np.kron(self.P, other.P), np.logical_or.outer(self.hit, other.hit).ravel())
