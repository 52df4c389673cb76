"""Plug-in attackers in the batched engine (testudo.agents.batched): those that declare a
vectorised ``decide_batch``.

A class may declare ``decide_batch(attackers, views)`` (a classmethod or staticmethod): given
the instances of R runs (each built as the per-agent loop builds it, with its own context, rng
and state) and their views of step k, it returns their R actions at once, which must equal
``[a.decide(v) for a, v in zip(attackers, views)]`` bit for bit. The batched engine then hosts
the scenario's plug-ins itself: per step it builds each run's view from its arrays (the packets
are x^_j(k|k) and u_j(k-1) of the step, the truth x(k), as testudo.agents.simulate shows
them), asks each plug-in once for every run, and holds each run's asks to the budget by the
same code as the per-agent loop (testudo.agents.plugin_attack). A scenario with a plug-in
without decide_batch, or one with deception, runs on the per-agent loop instead, and the
drivers say so in one line (testudo.api.simulate.controller_note).
"""

from __future__ import annotations

import numpy as np

from testudo.agents.delivery import Links
from testudo.agents.plugin_attack import PluginHost
from testudo.model.attacker import checked_decide_batch, vectorised
from testudo.model.messages import Packet
from testudo.model.scenario import Scenario


def batch_ready(sc: Scenario) -> bool:
    """Every plug-in attacker of `sc` declares decide_batch (True when there is none)."""
    return all(vectorised(p.spec.cls) for p in sc.attack.plugin)


class BatchedPlugins:
    """The plug-in attackers of runs first_run .. first_run + runs - 1, for the batched engine.

    Args:
        sc: the scenario (every plug-in vectorised: :func:`batch_ready`).
        links: its edges.
        runs: R.
        first_run: the Monte Carlo index of the first run.
    """

    def __init__(self, sc: Scenario, links: Links, runs: int, first_run: int) -> None:
        self.hosts = [PluginHost(sc, links, run=first_run + r) for r in range(runs)]
        self.sees = [p.sees for p in sc.attack.plugin]

    def step(
        self,
        k: int,
        x_hat: np.ndarray,
        u_prev: np.ndarray,
        x: np.ndarray,
        exempt: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Step k of every plug-in and run.

        Args:
            k: the step.
            x_hat: [run, agent, n] x^(k|k), what each agent sends.
            u_prev: [run, agent, m] u(k-1), sent with it.
            x: [run, agent, n] the true states x(k).
            exempt: [follower] bool, receivers no attack may touch.

        Returns:
            ([run, edge] drops, [run, follower] receivers attacked), Links order.
        """
        R = len(self.hosts)
        drop = np.zeros((R, len(self.hosts[0].hosted[0].pairs)), dtype=bool)
        hit = np.zeros((R, len(exempt)), dtype=bool)
        packets = [None] * R
        if any(s != "nothing" for s in self.sees):
            packets = [{j: Packet(k, j, x_hat[r, j].tolist(), u_prev[r, j].tolist())
                        for j in range(x_hat.shape[1])} for r in range(R)]  # fmt: skip
        for p in range(len(self.sees)):
            hosted = [h.hosted[p] for h in self.hosts]
            views = [h.view(k, packets[r], x[r]) for r, h in enumerate(hosted)]
            asks = checked_decide_batch([h.attacker for h in hosted], views,
                                        [h.ctx for h in hosted])  # fmt: skip
            for r, (h, (asked, _)) in enumerate(zip(hosted, asks, strict=True)):
                done = h.clip(k, asked, None, exempt)
                drop[r] |= done.drop
                hit[r] |= done.hit
        return drop, hit

    def merge(self, k, x_hat, u_prev, x, attack, attacked, drop) -> tuple[np.ndarray, np.ndarray]:
        """The built-in attack's ([run, follower] attacked, [run, edge] drop) of step k with
        every plug-in's step added (arguments as :meth:`step`; `attack`: the engine's
        testudo.agents.dos.AttackProcess, whose modes and switch say who is exempt)."""
        _, _, off = attack._masks
        pdrop, phit = self.step(k, x_hat, u_prev, x, off | (not attack.enabled))
        return attacked | phit, drop | pdrop
