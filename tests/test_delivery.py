"""agents/delivery.inbox, edge by edge in Python, against the vectorised fates() of the batched
engine: the same delivered, dropped and missing senders, drops and counts for every receiver."""

from __future__ import annotations

import dataclasses

import numpy as np

from testudo.agents.delivery import DELIVERED, DROPPED, MISSING, Links, fates, inbox
from testudo.model.scenario import load_scenario, shipped_dir


@dataclasses.dataclass
class _Decision:
    step: int
    drop: np.ndarray
    tau: None = None
    deception: None = None

    def droppers(self, edge: int) -> list[str]:
        return [f"edge{edge}"]


def test_inbox_equals_the_fates_of_its_edges():
    sc = load_scenario(shipped_dir() / "formation-wedge.toml")  # receivers of 1 and 2 senders
    links = Links.of(sc)
    rng = np.random.default_rng(11)
    seen = set()
    for k in range(200):
        drop = rng.random(len(links)) < 0.4
        present = rng.random(links.agents) < 0.8
        packets = {j: f"p{j}@{k}" for j in range(links.agents) if present[j]}
        fate = fates(links, present, drop)
        for r in range(1, links.agents):
            d = inbox(links, r, packets, _Decision(k, drop))
            edges = range(links.into(r).start, links.into(r).stop)
            by = {f: [int(links.sender[e]) for e in edges if fate[e] == f]
                  for f in (DELIVERED, DROPPED, MISSING)}  # fmt: skip
            assert d.delivered == tuple(packets[s] for s in by[DELIVERED])
            assert (d.dropped, d.missing) == (tuple(by[DROPPED]), tuple(by[MISSING]))
            want = tuple((int(links.sender[e]), k, (f"edge{e}",)) for e in edges
                         if fate[e] == DROPPED)  # fmt: skip
            assert d.drops == want
            assert d.sent == len(by[DELIVERED]) + len(by[DROPPED]) and d.receiver == r
            seen |= {f for f in fate[links.into(r)].tolist()}
    assert seen == {DELIVERED, DROPPED, MISSING}  # every fate was met
