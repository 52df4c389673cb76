"""Shipped plug-in attackers (docs/attackers.md), written against testudo.Attacker.

- :class:`BernoulliAgain`: the paper's DoS, alpha_i(k) ~ Bernoulli(probability), drawn from the
  very streams of the built-in chains; the framework's burst bound d does the rest, so it equals
  ``[attack] probability`` bit for bit.
- :class:`InnovationJammer` (sees packets): drops a receiver's packets when some sender's
  estimate moved by more than `threshold` since the last packet the receiver was given.
- :class:`LeaderCut`: asks to drop the leader's out-links at every step; the budget it declares
  decides how much of that it gets.
- :class:`ScheduleAttacker`: replays an explicit schedule, e.g. a worst-case witness.
"""

from __future__ import annotations

import numpy as np

from testudo import AttackAction, Attacker, AttackerContext, AttackView


class BernoulliAgain(Attacker):
    """The paper's Bernoulli DoS as a plug-in: one uniform per unit and step from the unit's
    built-in chain stream, drop below `probability` (the burst bound is the framework's)."""

    def __init__(self, ctx: AttackerContext, *, probability: float = 0.3) -> None:
        super().__init__(ctx)
        self.probability = probability

    def decide(self, view: AttackView) -> AttackAction:
        """Drop each unit whose uniform of this step is below `probability`."""
        u = np.array([g.random() for g in self.ctx.bernoulli])
        return AttackAction(u < self.probability)


class InnovationJammer(Attacker):
    """Drops receiver i's packets at step k when some in-neighbour j's estimate moved,
    ||x^_j(k) - x^_j(last given to i)||, by more than `threshold` (sees = "packets")."""

    def __init__(self, ctx: AttackerContext, *, threshold: float = 0.3) -> None:
        super().__init__(ctx)
        self.threshold = threshold
        self.into = {u: [s for s, r in ctx.links if r == u] for u in ctx.units}
        self.given: dict[tuple[int, int], np.ndarray] = {}  # (j, i) -> x^_j last given to i
        self.before: dict[int, np.ndarray] = {}  # j -> x^_j of the previous step

    def decide(self, view: AttackView) -> AttackAction:
        """Drop a receiver's packets of this step when some in-neighbour's x^ moved by more
        than `threshold` since the last packet of it the receiver was given."""
        if view.step > 0:  # last step's packets reached the receivers that were not dropped
            for i, u in enumerate(self.ctx.units):
                if not view.done[-1, i]:
                    for s in self.into[u]:
                        if s in self.before:
                            self.given[(s, u)] = self.before[s]
        packets = view.packets or {}
        drop = np.zeros(len(self.ctx.units), dtype=bool)
        for i, u in enumerate(self.ctx.units):
            for s in self.into[u]:
                last = self.given.get((s, u))
                moved = s in packets and last is not None
                if moved and np.linalg.norm(packets[s].x_hat - last) > self.threshold:
                    drop[i] = True
        self.before = {s: p.x_hat for s, p in packets.items()}
        return AttackAction(drop)


class LeaderCut(Attacker):
    """Asks, at every step, to drop every unit that carries the leader's packets: its
    out-links (scope = "link"), or the receivers that hear it. The framework's max_burst and
    budget say how much of that is done: the attack spends its whole budget there."""

    def __init__(self, ctx: AttackerContext) -> None:
        super().__init__(ctx)
        hears = {r for s, r in ctx.links if s == 0}
        self.want = np.array(
            [(u in hears) if isinstance(u, int) else u[0] == 0 for u in ctx.units], dtype=bool
        )

    def decide(self, view: AttackView) -> AttackAction:
        """Ask to drop every unit that carries the leader's packets."""
        return AttackAction(self.want.copy())

    @staticmethod
    def decide_batch(attackers: list[LeaderCut], views: list[AttackView]) -> list[AttackAction]:
        """Every run's action at once (the batched engine): the same ask in every run."""
        want = np.array([a.want for a in attackers])
        return [AttackAction(row) for row in want]


class ScheduleAttacker(Attacker):
    """Replays an explicit schedule: `schedule` lists [step, unit...] to drop, a unit as
    ctx.units names it (a receiver id, or sender and receiver)."""

    def __init__(self, ctx: AttackerContext, *, schedule: list) -> None:
        super().__init__(ctx)
        index = {(u,) if isinstance(u, int) else tuple(u): i for i, u in enumerate(ctx.units)}
        self.at: dict[int, list[int]] = {}
        for row in schedule:
            step, unit = int(row[0]), tuple(int(v) for v in row[1:])
            if unit not in index:
                raise ValueError(f"schedule: {list(row)}: {list(unit)} is not a unit of the attack")
            self.at.setdefault(step, []).append(index[unit])

    def decide(self, view: AttackView) -> AttackAction:
        """Drop the units the schedule lists for this step."""
        drop = np.zeros(len(self.ctx.units), dtype=bool)
        drop[self.at.get(view.step, [])] = True
        return AttackAction(drop)

    @staticmethod
    def decide_batch(
        attackers: list[ScheduleAttacker], views: list[AttackView]
    ) -> list[AttackAction]:
        """Every run's action at once (the batched engine): one [run, unit] array."""
        drop = np.zeros((len(attackers), len(attackers[0].ctx.units)), dtype=bool)
        for r, (a, v) in enumerate(zip(attackers, views, strict=True)):
            drop[r, a.at.get(v.step, [])] = True
        return [AttackAction(row) for row in drop]
