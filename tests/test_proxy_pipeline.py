"""The proxy sends an agent process its inbox batch as soon as the in-neighbours of every
follower it hosts are in: no barrier on the slowest agent of the step
(testudo.network.proxy), with the same content, one batch per destination process."""

from __future__ import annotations

import queue
import threading
import time
import types

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from testudo.agents.dos import AttackModel
from testudo.logformat import names
from testudo.model.messages import InboxBatch, Packet, PacketBatch, ProxyStep, decode, encode
from testudo.model.scenario import load_scenario
from testudo.network.handoff import Handoff
from testudo.network.proxy import Proxy
from testudo.network.role import Lifetime
from testudo.network.session import reliable_publisher

pytestmark = pytest.mark.zenoh
RUN = "pipe1"


def _packet(sc, k: int, j: int) -> Packet:
    rng = np.random.default_rng([k, j])  # any numbers: the proxy forwards them as they are
    n, m = sc.dynamics.n, sc.dynamics.m
    return Packet(k, j, rng.standard_normal(n).tolist(), rng.standard_normal(m).tolist())


@pytest.mark.parametrize("processes", [None, [[0], [1, 2, 3], [4, 5], [6]]])
def test_inbox_batches_go_out_before_the_slowest_sender(hub_clients, scenario_dir, processes):
    sc = load_scenario(scenario_dir / "paper-example-1.toml").with_overrides(steps=1)
    quiet = 6  # agent 6 sends to nobody: every inbox of a step can go out without it
    assert all(j != quiet for r in sc.agent_ids for j, _ in sc.in_neighbours(r))
    groups = processes or [[i] for i in sc.agent_ids]
    assert [quiet] in groups
    proxy_session, me = hub_clients
    got: Handoff = Handoff()
    subs = [
        me.declare_subscriber(names.inboxes(RUN, "*"), lambda s: got.put(s)),
        me.declare_subscriber(names.proxy_step(RUN), lambda s: got.put(s)),
    ]
    life = Lifetime(watch_parent=False)
    proxy = Proxy(proxy_session, RUN, sc, life, step_timeout=120.0,  # no timeout in this test
                  processes=processes)  # fmt: skip
    ran = threading.Thread(target=proxy.run, daemon=True)
    ran.start()
    try:
        pubs = {
            names.process_name(g): reliable_publisher(me, names.packets(RUN, names.process_name(g)))
            for g in groups
        }
        raw = {
            names.process_name(g): encode(PacketBatch(0, [_packet(sc, 0, j) for j in g]))
            for g in groups
        }
        followers = [r for r in sc.agent_ids if sc.in_neighbours(r)]
        homes = {names.process_name(g): [r for r in g if r in followers] for g in groups}
        homes = {p: rs for p, rs in homes.items() if rs}
        # The subscription may not reach the proxy at once: the batches are re-sent until
        # every inbox batch came (the guard refuses the copies as duplicates). Re-sent only
        # until the first came, a batch put before the subscription arrived stayed lost.
        batches: dict[str, InboxBatch] = {}

        def take(s) -> None:
            key = str(s.key_expr)
            assert key.endswith("/inboxes"), "a step record before the last packet"
            process = key.split("/")[-2]
            assert process not in batches, "two inbox batches of one step to one process"
            batches[process] = decode(s.payload.to_bytes(), InboxBatch)

        deadline = time.monotonic() + 30.0
        while len(batches) < len(homes):
            assert time.monotonic() < deadline, "no inbox without the slowest sender's packet"
            for p in raw:
                if p != str(quiet):
                    pubs[p].put(raw[p])
            try:
                take(got.get(timeout=1.0))
            except queue.Empty:
                continue
        # one batch per destination process, with exactly its followers' inboxes, in id order
        assert {p: [b.receiver for b in batch.inboxes] for p, batch in batches.items()} == homes
        inboxes = {b.receiver: b for batch in batches.values() for b in batch.inboxes}
        # every follower has its inbox of step 0 and agent 6 has not sent anything yet
        lost = set(AttackModel(sc).decide(0).dropped_edges)
        for r in followers:
            senders = [j for j, _ in sc.in_neighbours(r)]
            want = [_packet(sc, 0, j) for j in senders if (j, r) not in lost]
            assert inboxes[r].packets == want  # the senders' numbers, bit for bit
            assert inboxes[r].dropped == [j for j in senders if (j, r) in lost]
            assert inboxes[r].missing == []
        pubs[str(quiet)].put(raw[str(quiet)])
        s = got.get(timeout=30.0)
        assert str(s.key_expr) == names.proxy_step(RUN)
        step = decode(s.payload.to_bytes(), ProxyStep)
        edges = sum(len(sc.in_neighbours(r)) for r in followers)
        assert (step.step, step.sent, step.missing) == (0, edges, [])
        assert step.delivered == edges - len(lost) and step.dropped == len(lost)
        ran.join(timeout=30.0)
        assert not ran.is_alive()
    finally:
        life.stop.set()
        proxy.close()
        for sub in subs:
            sub.undeclare()


@settings(max_examples=300, deadline=None, derandomize=True)
@given(agents=st.integers(1, 12), data=st.data())
def test_a_step_awaits_exactly_the_senders_up_or_rejoined_by_then(agents, data):
    # against the definition: a sender not in, and not down unless it rejoins by step k
    everyone = frozenset(range(agents))
    k = data.draw(st.integers(0, 5))
    have = {j: None for j in data.draw(st.sets(st.sampled_from(sorted(everyone))))}
    down = data.draw(st.sets(st.sampled_from(sorted(everyone))))
    rejoining = data.draw(st.sets(st.sampled_from(sorted(down)))) if down else set()
    rejoin = {j: data.draw(st.integers(0, 7)) for j in rejoining}
    proxy = types.SimpleNamespace(_pending={k: have}, _everyone=everyone, down=down, _rejoin=rejoin)
    want = any(j not in have and (j not in down or rejoin.get(j, k + 1) <= k) for j in everyone)
    assert Proxy._awaited(proxy, k) is want
