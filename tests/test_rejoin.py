"""Rejoining a run that went on without you (the restart of a killed agent, made race-free): the
restarted agent's first step (network/agent_host.py) and the proxy's wait for a sender that
catches up (network/proxy.py). Both races were seen under load: an agent that waited until the
run's end for an inbox sent before its subscription reached the hub, and one whose packets all
came a step late. The agent and the proxy are driven here by hand from a second session."""

from __future__ import annotations

import contextlib
import queue
import threading

import pytest

from testudo.logformat import names
from testudo.model.messages import (
    Inbox,
    InboxBatch,
    Packet,
    PacketBatch,
    ProxyStep,
    Rejected,
    State,
    StateBatch,
    Tick,
    decode,
    encode,
)
from testudo.model.scenario import load_scenario
from testudo.network.agent_host import AgentHost
from testudo.network.handoff import Handoff
from testudo.network.proxy import Proxy
from testudo.network.role import AliveWatch, Lifetime, declare_alive
from testudo.network.session import reliable_publisher

pytestmark = pytest.mark.zenoh  # every test drives roles over its own hub's sessions

RUN = "rejoin"


def collect(session, key: str, kind) -> Handoff:
    got: Handoff = Handoff()
    session.declare_subscriber(key, lambda s: got.put(decode(s.payload.to_bytes(), kind)))
    return got


def await_roles(session, roles: set[str]) -> None:
    watch = AliveWatch(session, RUN)
    try:
        assert watch.wait(roles, 30.0) == set(), f"not up within 30 s: {roles}"
    finally:
        watch.undeclare()


def test_a_restarted_agent_starts_at_its_first_inbox_not_at_an_earlier_tick(
    hub_clients, scenario_dir
) -> None:
    sc = load_scenario(scenario_dir / "paper-example-1.toml").with_overrides(steps=50)
    i = next(r for r in sc.agent_ids if sc.in_neighbours(r))
    n, m = sc.dynamics.n, sc.dynamics.m
    agent_session, me = hub_clients
    packets = collect(me, names.packets(RUN, str(i)), PacketBatch)
    states = collect(me, names.states(RUN, str(i)), StateBatch)
    life = Lifetime(watch_parent=False)
    resume = {i: State(3, i, [0.5] * n, [0.5] * n, [0.5] * n, [0.0] * m)}
    host = AgentHost(agent_session, RUN, sc, (i,), life, resume=resume)
    ran = threading.Thread(target=host.run, daemon=True)
    ran.start()
    try:
        await_roles(me, {f"agent/{i}"})
        tick = reliable_publisher(me, names.clock_tick(RUN))
        inbox = reliable_publisher(me, names.inboxes(RUN, str(i)))
        # The clock allows step 5, but the inboxes of steps 5 and 6 went out before the hub
        # knew the agent's subscription (the agent's token does not prove it knows: under
        # load the first inboxes after it were lost too), so they go on, one a step, like
        # the proxy's to a down agent. The step of the first that came is done or nearly by
        # then (a packet of it would come late): the agent starts at the next.
        tick.put(encode(Tick(5)))
        first = None
        for k in range(7, 200):
            heard = [Packet(k, j, [0.1] * n, [0.0] * m) for j, _ in sc.in_neighbours(i)]
            inbox.put(encode(InboxBatch(k, [Inbox(k, i, heard, [])])))
            tick.put(encode(Tick(k)))
            with contextlib.suppress(queue.Empty):
                first = packets.get(0.5)  # a step's pace, bounded by the loop
                break
        assert first is not None, "no packet"
        assert first.step >= 8, f"it ran step {first.step} first, not one after an inbox"
        assert states.get(30.0).step == first.step  # and it finished the step
    finally:
        life.stop.set()
        ran.join(timeout=30.0)
        host.close()
    assert not ran.is_alive()


class ProxyDriver:
    """A Proxy on its own session, fed packets by hand; `j` is made down by its token's loss."""

    def __init__(self, sessions, sc, j: int, step_timeout: float) -> None:
        proxy_session, self.me = sessions
        self.sc, self.j = sc, j
        self.steps = collect(self.me, names.proxy_step(RUN), ProxyStep)
        self.rejected = collect(self.me, names.rejected(RUN), Rejected)
        self.pubs = {
            a: reliable_publisher(self.me, names.packets(RUN, str(a))) for a in sc.agent_ids
        }
        token = declare_alive(self.me, RUN, f"agent/{j}")
        self.life = Lifetime(watch_parent=False)
        self.proxy = Proxy(proxy_session, RUN, sc, self.life, step_timeout=step_timeout)
        self.ran = threading.Thread(target=self.proxy.run, daemon=True)
        self.ran.start()
        await_roles(self.me, {"proxy"})
        token.undeclare()  # j is gone: down GONE_GRACE_S later

    def send(self, k: int, senders) -> None:
        n, m = self.sc.dynamics.n, self.sc.dynamics.m
        for a in senders:
            self.pubs[a].put(encode(PacketBatch(k, [Packet(k, a, [0.01 * k] * n, [0.0] * m)])))

    def others(self) -> list[int]:
        return [a for a in self.sc.agent_ids if a != self.j]

    def step(self) -> ProxyStep:
        return self.steps.get(30.0)

    def close(self) -> None:
        self.life.stop.set()
        self.ran.join(timeout=30.0)
        self.proxy.close()


@pytest.fixture
def driven(hub_clients, scenario_dir, request):
    sc = load_scenario(scenario_dir / "paper-example-1.toml").with_overrides(steps=6)
    j = next(s for r in sc.agent_ids for s, _ in sc.in_neighbours(r))  # someone hears j
    d = ProxyDriver(hub_clients, sc, j, request.param)
    try:
        for k in (0, 1):  # j is down for steps 0 and 1
            d.send(k, d.others())
            rec = d.step()
            assert (rec.step, rec.missing) == (k, [j])
        yield d
    finally:
        d.close()


@pytest.mark.parametrize("driven", [60.0], indirect=True)
def test_a_down_sender_catching_up_is_awaited_again_from_the_step_in_progress(driven) -> None:
    d, j = driven, driven.j
    d.send(1, [j])  # a step done, newer than the first it missed (0): it is alive
    d.send(2, d.others())  # without the wait, step 2 would be over now, without j
    d.send(2, [j])
    rec = d.step()
    assert (rec.step, rec.missing) == (2, [])
    late = d.rejected.get(30.0)
    assert (late.code, late.key, late.step) == ("past", names.packets(RUN, str(j)), 2)


@pytest.mark.parametrize("driven", [60.0], indirect=True)
def test_a_dead_senders_late_packet_does_not_make_the_proxy_wait(driven) -> None:
    d, j = driven, driven.j
    d.send(0, [j])  # its packet of the first step it missed, come late: no sign of life
    d.send(2, d.others())
    rec = d.step()  # at once: step_timeout is 60 s, the step's deadline is 30 s
    assert (rec.step, rec.missing) == (2, [j])
    assert d.rejected.get(30.0).code == "past"


@pytest.mark.parametrize("driven", [0.5], indirect=True)
def test_a_sender_awaited_again_that_does_not_come_is_waited_for_once(driven) -> None:
    d, j = driven, driven.j
    d.send(1, [j])
    d.send(2, d.others())
    rec = d.step()  # after step_timeout, without it
    assert (rec.step, rec.missing) == (2, [j])
    assert j not in d.proxy._rejoin, "it would be awaited again, step after step"
    d.send(3, d.others())
    assert (d.step().step, j not in d.proxy._rejoin) == (3, True)
    assert d.rejected.get(30.0).code == "past"
    with pytest.raises(queue.Empty):
        d.rejected.get(0.0)  # one rejection, the late packet's
