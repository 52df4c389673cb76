"""The recorder's copies: what is written once, and what is written as often as it comes."""

from __future__ import annotations

import time

import pytest
from conftest import wait_for
from mcap.reader import make_reader

from testudo.logformat import names
from testudo.model.messages import ProxyStep, Rejected, State, encode
from testudo.model.scenario import load_scenario
from testudo.network.reconnect import RESEND
from testudo.network.recorder import Recorder
from testudo.network.role import LINGER_S, AliveWatch, linger_for_the_record
from testudo.network.session import reliable_publisher

pytestmark = pytest.mark.zenoh
RUN = "rec1"


def test_the_same_step_twice_is_written_once_other_streams_as_often_as_they_come(
    hub_clients, scenario_dir, tmp_path
) -> None:
    sc = load_scenario(scenario_dir / "paper-example-1.toml")
    rec_session, me = hub_clients
    rec = Recorder(rec_session, RUN, sc, tmp_path / "run.mcap")
    state_key, rejected_key = names.state(RUN, 1), names.rejected(RUN)
    pubs = {k: reliable_publisher(me, k) for k in (state_key, rejected_key)}
    assert wait_for(lambda: all(p.matching_status.matching for p in pubs.values()), 10), "recorder"
    x = [0.5] * sc.dynamics.n
    step0 = encode(State(step=0, agent=1, x=x, z=x, x_hat=x, u=[0.0] * sc.dynamics.m))
    step1 = encode(State(step=1, agent=1, x=x, z=x, x_hat=x, u=[0.0] * sc.dynamics.m))
    bad = encode(Rejected(3, "schema", names.packet(RUN, 2), "x_hat: expected a list of 4"))
    pubs[state_key].put(step0)
    pubs[state_key].put(step0)  # a restarted proxy's step again: not marked, still a copy
    pubs[state_key].put(step0, attachment=RESEND)
    pubs[state_key].put(step1)
    pubs[rejected_key].put(bad)
    pubs[rejected_key].put(bad)  # the same refusal twice is two refusals
    pubs[rejected_key].put(bad, attachment=RESEND)  # put again after a hub's return: a copy
    assert wait_for(lambda: rec.log.count + rec.copies >= 7, 10), "7 messages"
    assert rec.finish(drain=5.0) == 4
    assert rec.copies == 3
    with open(tmp_path / "run.mcap", "rb") as f:
        got = [(c.topic, m.data) for _, c, m in make_reader(f).iter_messages()]
    assert [d for t, d in got if t == state_key] == [step0, step1]
    assert [d for t, d in got if t == rejected_key] == [bad, bad]


def test_the_recorder_says_when_the_last_step_is_in_and_a_finished_role_waits_for_it(
    hub_clients, scenario_dir, tmp_path
) -> None:
    """The proxy and the agents close their sessions only once the record holds the last
    step (a closing session drops what it still queues): the recorder's RECORD_COMPLETE token
    comes with the last step's states, proxy step record and summary, not before."""
    sc = load_scenario(scenario_dir / "paper-example-1.toml").with_overrides(steps=2)
    rec_session, me = hub_clients
    rec = Recorder(rec_session, RUN, sc, tmp_path / "run.mcap")
    watch = AliveWatch(me, RUN)
    keys = [names.state(RUN, a.id) for a in sc.agents]
    pubs = {k: reliable_publisher(me, k) for k in [*keys, names.proxy_summary(RUN)]}
    assert wait_for(lambda: all(p.matching_status.matching for p in pubs.values()), 10), "recorder"
    x, u = [0.5] * sc.dynamics.n, [0.0] * sc.dynamics.m
    for a in sc.agents:  # every state of the last step, not yet the proxy's records
        state = State(step=1, agent=a.id, x=x, z=x, x_hat=x, u=u)
        pubs[names.state(RUN, a.id)].put(encode(state))
    assert wait_for(lambda: rec.log.count >= len(sc.agents), 10), "the states"
    t0 = time.monotonic()
    linger_for_the_record(me, RUN, None)  # no word yet: the role waits its deadline
    assert time.monotonic() - t0 >= LINGER_S * 0.9
    assert names.RECORD_COMPLETE not in watch.up
    step_pub = reliable_publisher(me, names.proxy_step(RUN))
    assert wait_for(lambda: step_pub.matching_status.matching, 10), "recorder"
    step_pub.put(encode(ProxyStep(step=1, attacked=[], sent=0, dropped=0, delivered=0)))
    pubs[names.proxy_summary(RUN)].put(b"{}")
    assert not watch.wait({names.RECORD_COMPLETE}, 10), "the word that the record is complete"
    t0 = time.monotonic()
    linger_for_the_record(me, RUN, None)
    assert time.monotonic() - t0 < LINGER_S / 2
    rec.finish(drain=5.0)
    watch.undeclare()
